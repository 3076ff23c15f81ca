"""Every bench run leaves a stamped record, and the results page is written from the records.

``with recorded("pf"):`` around a bench's ``main()`` copies what it prints into
``bench/results/pf.json`` together with the command, the commit (``+dirty`` when the work tree
differs), the machine (CPU, cores, memory, Python) and the date.  ``python bench/record.py``
writes ``docs/results.md`` from every record: the one page where measured figures live.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import hashlib
import io
import json
import os
import platform
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SOLVER_LOG = re.compile(r"^\s*((NLP|Cbc|Clp|Coin|Cgl)\d{4}[IWE]\b|Num\s+Status\s+Obj\b)")
"""lines the solvers print through casadi (BONMIN's NLP and CBC logs): not part of a bench's result"""
RESULTS = ROOT / "bench" / "results"
PAGE = ROOT / "docs" / "results.md"


def _commit() -> str:
    def git(*args: str) -> str:
        return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, check=False).stdout.strip()

    head = git("rev-parse", "--short=12", "HEAD") or "unknown"
    # the records and the page this module writes do not make the code dirty
    changed = git("status", "--porcelain", "--untracked-files=no", "--", ".", ":!bench/results", ":!docs/results.md")
    return head + ("+dirty" if changed else "")


def machine() -> dict:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
        mem = next(int(x.split()[1]) for x in Path("/proc/meminfo").read_text().splitlines()
                   if x.startswith("MemTotal"))
        memory = f"{mem / 2**20:.0f} GiB"
    except (OSError, StopIteration):
        memory = "unknown"
    return {"cpu": cpu, "cores": os.cpu_count(), "memory": memory, "python": platform.python_version(),
            "system": platform.platform(terse=True)}


class _Tee(io.TextIOBase):
    def __init__(self, *streams) -> None:
        self.streams = streams

    def write(self, text: str) -> int:
        for s in self.streams:
            s.write(text)
        return len(text)

    def flush(self) -> None:
        for s in self.streams:
            s.flush()


NAME_MAX = 120
"""longest record name (the file's is longer by its suffix); the command is in the record in full"""


@contextlib.contextmanager
def recorded(name: str) -> Iterator[None]:
    """Run the block with its output also captured; on success write ``bench/results/<name>.json`` (the
    arguments, if any, join the name: each variant of a bench keeps its own record)."""
    args = "_".join(a.lstrip("-").replace("/", "-") for a in sys.argv[1:])
    name = f"{name}_{args}" if args else name
    if len(name) > NAME_MAX:  # a file name has at most 255 bytes: cut, and keep the variants apart by a digest
        name = f"{name[:NAME_MAX - 9]}_{hashlib.sha1(name.encode()).hexdigest()[:8]}"
    buf = io.StringIO()
    started = dt.datetime.now(dt.UTC)
    with contextlib.redirect_stdout(_Tee(sys.stdout, buf)):
        yield
    RESULTS.mkdir(parents=True, exist_ok=True)
    doc = {"bench": name, "command": " ".join(["python", *sys.argv]), "commit": _commit(), "machine": machine(),
           "started": started.isoformat(timespec="seconds"),
           "seconds": round((dt.datetime.now(dt.UTC) - started).total_seconds(), 1),
           "output": "\n".join(x for x in buf.getvalue().splitlines() if not SOLVER_LOG.match(x)) + "\n"}
    tmp = RESULTS / f".{name}.json.tmp"
    tmp.write_text(json.dumps(doc, indent=1))
    tmp.replace(RESULTS / f"{name}.json")


ORDER = ("pf", "centralized", "zones", "decentralized", "scale")


def write_page() -> Path:
    """``docs/results.md`` from the records in ``bench/results`` (the benches of ``make bench``)."""
    records = {p.stem: json.loads(p.read_text()) for p in sorted(RESULTS.glob("*.json"))}
    names = sorted(records, key=lambda n: (ORDER.index(n.split("_")[0]) if n.split("_")[0] in ORDER else len(ORDER), n))
    lines = ["# Measured results", "",
             "Written by `python bench/record.py` from the records the benchmarks leave in `bench/results/`",
             "(`make bench` runs them all and then this page). Every figure of the project is here, with the",
             "commit and the machine it was measured on; ratios are measured side by side in one run.", ""]
    for n in names:
        r = records[n]
        m = r["machine"]
        lines += [f"## {n}", "", f"`{r['command']}` at commit `{r['commit']}`, {r['started']} ({r['seconds']} s), "
                  f"{m['cpu']}, {m['cores']} cores, {m['memory']}, Python {m['python']}.", "",
                  "```", r["output"].rstrip(), "```", ""]
    if not names:
        lines += ["No bench has been recorded yet: run `make bench`.", ""]
    PAGE.write_text("\n".join(lines))
    return PAGE


if __name__ == "__main__":
    print(f"written {write_page()}")
