"""Append-only decision log: one JSON line per completed step, flushed and fsynced per step.

A restarted orchestrator reads it back and resumes after the last complete step.  The first line,
:data:`HEADER`, says that the file is a voltzone decision log: any other existing file is refused
untouched.  A torn last line (the process died while writing it) is cut off on opening; a damaged
line anywhere else, or steps that are not 0, 1, 2, ... exactly once, are an error, never silently
repaired.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from voltzone.errors import InputError
from voltzone.outputs import claim_file, first_line

HEADER = '{"voltzone":"decision-log","format":1}'
"""the first line of every decision log"""


def is_decision_log(path: Path) -> bool:
    """Whether ``path`` starts as a voltzone decision log (a torn header of a new log counts)."""
    line = first_line(path)
    return line == HEADER or (0 < path.stat().st_size < len(HEADER) + 1 and HEADER.startswith(line))


def claim_log(option: str, path: str | Path) -> Path:
    """Check before any work that ``path`` is absent, empty or a voltzone decision log, and writable."""
    return claim_file(option, path, is_decision_log, "a voltzone decision log")


class DecisionLog:
    def __init__(self, path: str | Path, repair: bool = True) -> None:
        """``repair``: cut a torn last line off the file (the writer's side, resuming); a reader of a
        log that is being written (``voltzone console``, ``explain``) only leaves it out."""
        self.path = Path(path)
        self.repair = repair
        self.entries: list[dict] = self._load()

    def _load(self) -> list[dict]:
        if not self.path.exists() or not self.path.stat().st_size:
            return []
        if not is_decision_log(self.path):
            raise InputError(str(self.path), "line 1", first_line(self.path)[:40],
                             "not a voltzone decision log; the file is left untouched")
        raw = self.path.read_bytes()
        if b"\n" not in raw:  # torn header: no step was logged
            if self.repair:
                self.path.write_bytes(b"")
            return []
        lines = raw.split(b"\n")[1:]
        complete, tail = lines[:-1], lines[-1]
        entries = []
        for k, line in enumerate(complete, start=1):
            try:
                entries.append(json.loads(line))
            except json.JSONDecodeError as exc:
                raise InputError(str(self.path), f"line {k + 1}", line[:40].decode(errors="replace"),
                                 f"not JSON ({exc.msg})") from None
        if tail and self.repair:  # torn write of the last step: that step did not complete
            with open(self.path, "r+b") as fh:
                fh.truncate(len(raw) - len(tail))
        for k, e in enumerate(entries):
            if not isinstance(e, dict) or e.get("step") != k:
                raise InputError(str(self.path), f"line {k + 2}", e.get("step") if isinstance(e, dict) else e,
                                 f"expected step {k}: every step exactly once, in order")
        return entries

    @property
    def next_step(self) -> int:
        return len(self.entries)

    def append(self, entry: dict) -> None:
        if entry.get("step") != self.next_step:
            raise ValueError(f"step {entry.get('step')} logged, expected {self.next_step}")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path, "a", encoding="utf-8") as fh:
            if fh.tell() == 0:
                fh.write(HEADER + "\n")
            fh.write(json.dumps(entry, separators=(",", ":")) + "\n")
            fh.flush()
            os.fsync(fh.fileno())
        self.entries.append(entry)


__all__ = ["DecisionLog", "HEADER", "claim_log", "is_decision_log"]
