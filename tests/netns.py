"""Test hosts in Linux network namespaces on one bridge: real interfaces, no loopback between them.

``with Lan(["orch", "z0", "z1"]) as lan:`` makes a switch namespace holding a bridge and one
namespace per host, each with an ``eth0`` (10.77.0.N/24) whose veth peer is on the bridge; every
namespace, and every process still in one, is removed when the block ends, failed or not.  Needs
root (``ip netns``); :func:`unavailable` says why not where it is missing.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import time
import uuid

SUBNET = "10.77.0"


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check, timeout=30)


def unavailable() -> str | None:
    """Why these tests cannot run here (None: they can)."""
    if shutil.which("ip") is None:
        return "iproute2 (ip) is not installed"
    if os.geteuid() != 0:
        return "network namespaces need root"
    probe = f"vzprobe{uuid.uuid4().hex[:6]}"
    made = _ip("netns", "add", probe, check=False)
    if made.returncode != 0:
        return f"ip netns add failed: {made.stderr.strip()}"
    _ip("netns", "del", probe, check=False)
    return None


class Lan:
    def __init__(self, hosts: list[str]) -> None:
        tag = uuid.uuid4().hex[:5]
        self.switch = f"vzsw{tag}"
        self.ns = {h: f"vz{h}{tag}" for h in hosts}
        self.addr = {h: f"{SUBNET}.{i + 1}" for i, h in enumerate(hosts)}
        self._ports = {h: f"p{i}{tag}" for i, h in enumerate(hosts)}

    def __enter__(self) -> Lan:
        try:
            _ip("netns", "add", self.switch)
            _ip("-n", self.switch, "link", "add", "br0", "type", "bridge")
            _ip("-n", self.switch, "link", "set", "br0", "up")
            for h, ns in self.ns.items():
                _ip("netns", "add", ns)
                _ip("-n", ns, "link", "set", "lo", "up")
                _ip("-n", ns, "link", "add", "eth0", "type", "veth", "peer", "name", self._ports[h],
                    "netns", self.switch)
                _ip("-n", ns, "addr", "add", f"{self.addr[h]}/24", "dev", "eth0")
                _ip("-n", ns, "link", "set", "eth0", "up")
                _ip("-n", self.switch, "link", "set", self._ports[h], "master", "br0")
                _ip("-n", self.switch, "link", "set", self._ports[h], "up")
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def exec_prefix(self, host: str) -> list[str]:
        """Run a command on ``host``: ``ip netns exec`` execs it (the process id stays the command's)."""
        return ["ip", "netns", "exec", self.ns[host]]

    def run(self, host: str, *argv: str, timeout_s: float = 300) -> subprocess.CompletedProcess:
        return subprocess.run([*self.exec_prefix(host), *argv], capture_output=True, text=True, timeout=timeout_s)

    def link(self, host: str, up: bool) -> None:
        """Take ``host``'s interface down (a partition) or up again."""
        _ip("-n", self.ns[host], "link", "set", "eth0", "up" if up else "down")

    def cap(self, host: str, rate: str) -> None:
        """A bandwidth cap on ``host``'s interface (tc tbf: this kernel has no netem)."""
        subprocess.run(["tc", "-n", self.ns[host], "qdisc", "replace", "dev", "eth0", "root", "tbf", "rate", rate,
                        "burst", "32kbit", "latency", "400ms"], check=True, capture_output=True, timeout=30)

    def close(self) -> None:
        """End every process left in the namespaces (by its id), then remove them."""
        for ns in [*self.ns.values(), self.switch]:
            pids = _ip("netns", "pids", ns, check=False).stdout.split()
            for pid in pids:
                try:
                    os.kill(int(pid), signal.SIGKILL)
                except (ProcessLookupError, ValueError):
                    pass
            if pids:
                time.sleep(0.2)
            _ip("netns", "del", ns, check=False)
