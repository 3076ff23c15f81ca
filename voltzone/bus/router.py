"""A site's Zenoh router (``voltzone router``): the processes of a site connect to it, it connects to
the routers of the other sites, and with a PKI it holds every link to mutual TLS and enforces the
deployment's access control (:mod:`voltzone.bus.access`).

It is the zenoh library's own router (``mode="router"``), opened in this process and kept until
SIGTERM or Ctrl-C.
"""

from __future__ import annotations

import signal
import sys
import threading
from dataclasses import dataclass

from voltzone.bus.access import access_control
from voltzone.bus.pki import Credentials
from voltzone.bus.transport import ZenohSettings, open_session


@dataclass(frozen=True)
class RouterConfig:
    listen: tuple[str, ...]
    connect: tuple[str, ...] = ()
    """the routers of other sites"""
    pki: str | None = None
    identity: str = "router"

    def settings(self) -> ZenohSettings:
        """The router's session: with a PKI, mutual TLS and access control for every identity issued."""
        creds = Credentials.load(self.pki, self.identity) if self.pki else None
        return ZenohSettings(mode="router", listen=self.listen, connect=self.connect,
                             tls=creds.tls() if creds else None,
                             access_control=access_control(creds.names()) if creds else None)


def serve(cfg: RouterConfig, stop: threading.Event | None = None) -> int:
    """Run the router until ``stop`` is set, SIGTERM or Ctrl-C."""
    settings = cfg.settings()
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
    session = open_session(settings)
    try:
        acl = settings.access_control
        rules = f", access control for {len(acl['subjects'])} identities" if acl else ""
        print(f"voltzone router {session.info.zid()} listening on {', '.join(cfg.listen)}{rules}", flush=True)
        while not stop.wait(0.5):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        closer = threading.Thread(target=session.close, daemon=True)
        closer.start()
        closer.join(5.0)
    print("voltzone router: stopped", file=sys.stderr, flush=True)
    return 0


__all__ = ["RouterConfig", "serve"]
