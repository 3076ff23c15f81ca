"""Output paths: checked before any work, written atomically, never replacing what voltzone did not write.

Every folder voltzone writes (``run``, ``compare``, ``zones``, ``demo``, ``faults``, ``study``) holds a
marker file, :data:`MARKER`, naming its kind.  An existing path may be replaced only when it is an
empty folder or a voltzone output folder of the same kind; a file option (``--csv``, a device file,
a decision log) may replace only a file that voltzone recognises as its own.  Anything else is
refused with an :class:`~voltzone.errors.InputError` before any computing starts.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from voltzone.errors import InputError

MARKER = ".voltzone-output"
"""file in every output folder voltzone writes: ``{"kind": ..., "format": 1}``"""

REPLACE_HELP = "an earlier voltzone output of the same kind there is replaced; any other existing path is refused"


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def output_kind(folder: Path) -> str | None:
    """The kind recorded in ``folder``'s marker, or None where there is no readable marker."""
    try:
        doc = json.loads((folder / MARKER).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return doc.get("kind") if isinstance(doc, dict) else None


def _field(option: str) -> str:
    return option.lstrip("-").replace("-", "_") or "path"


def check_writable(option: str, path: str | Path) -> None:
    """Raise unless a file or folder can be created at ``path`` (probed in its nearest existing folder)."""
    p = Path(path)
    parent = p.parent if str(p.parent) else Path(".")
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise InputError(option, _field(option), str(path), f"{parent} is not a folder")
    try:
        fd, probe = tempfile.mkstemp(dir=parent, prefix=".voltzone-probe-")
    except OSError as exc:
        raise InputError(option, _field(option), str(path), f"cannot write in {parent} ({exc.strerror})") from None
    os.close(fd)
    os.unlink(probe)


def claim_dir(option: str, path: str | Path, kind: str) -> Path:
    """Check, before any work, that the output folder ``path`` of ``kind`` may be written."""
    p = Path(path)
    field = _field(option)
    if p.is_symlink() or (p.exists() and not p.is_dir()):
        raise InputError(option, field, str(path), "exists and is not a folder; voltzone does not replace it")
    if p.exists():
        here = Path.cwd().resolve()
        if p.resolve() == here or p.resolve() in here.parents:
            raise InputError(option, field, str(path), "is the current folder or holds it; name a new folder")
        found = output_kind(p)
        if found is None and any(p.iterdir()):
            raise InputError(option, field, str(path), f"exists and is not a voltzone output folder; "
                             f"voltzone replaces only its own {kind} output: name a new folder")
        if found is not None and found != kind:
            raise InputError(option, field, str(path), f"holds a voltzone {found} output, not a {kind} one")
    check_writable(option, p)
    return p


def claim_file(option: str, path: str | Path, recognise: Callable[[Path], bool], what: str) -> Path:
    """Check, before any work, that the file ``path`` may be written: absent, or recognised as ``what``."""
    p = Path(path)
    field = _field(option)
    if p.is_symlink() or (p.exists() and not p.is_file()):
        raise InputError(option, field, str(path), "exists and is not a regular file; voltzone does not replace it")
    if p.exists() and p.stat().st_size and not recognise(p):
        raise InputError(option, field, str(path), f"exists and is not {what}; voltzone does not replace it")
    check_writable(option, p)
    return p


def first_line(path: Path, limit: int = 4096) -> str:
    """The first line of a file (without its newline), '' where it cannot be read as text."""
    try:
        with path.open("rb") as fh:
            return fh.readline(limit).decode("utf-8").rstrip("\r\n")
    except (OSError, UnicodeDecodeError):
        return ""


@contextmanager
def atomic_file(path: str | Path, mode: str = "w") -> Iterator:
    """Open a temporary file beside ``path``; it replaces ``path`` only if the block succeeds."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, mode, newline="" if "b" not in mode else None) as fh:
            yield fh
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


@contextmanager
def atomic_dir(path: str | Path, kind: str, option: str = "--out") -> Iterator[Path]:
    """Fill a temporary folder; it becomes ``path`` only if the block succeeds.  An existing ``path``
    is replaced only when :func:`claim_dir` allows it (empty, or voltzone's own output of ``kind``)."""
    target = claim_dir(option, path, kind)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp"))
    try:
        yield tmp
        (tmp / MARKER).write_text(json.dumps({"kind": kind, "format": 1}) + "\n", encoding="utf-8")
        _open_up(tmp)
        claim_dir(option, target, kind)  # nothing else appeared there meanwhile
        if target.exists():
            old = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}.", suffix=".old"))
            target.rename(old / "previous")
            tmp.rename(target)
            shutil.rmtree(old, ignore_errors=True)
        else:
            tmp.rename(target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def mark_dir(folder: Path, kind: str) -> None:
    """Write the marker of an output folder that is filled in place (a resumable study)."""
    folder.mkdir(parents=True, exist_ok=True)
    with atomic_file(folder / MARKER) as fh:
        fh.write(json.dumps({"kind": kind, "format": 1}) + "\n")


def _open_up(folder: Path) -> None:
    """Give a folder made by mkdtemp (0700) and its files the modes the user's umask asks for."""
    mask = _umask()
    for root, dirs, files in os.walk(folder):
        os.chmod(root, 0o777 & ~mask)
        for d in dirs:
            os.chmod(Path(root) / d, 0o777 & ~mask)
        for f in files:
            os.chmod(Path(root) / f, 0o666 & ~mask)


__all__ = ["MARKER", "REPLACE_HELP", "atomic_dir", "atomic_file", "check_writable", "claim_dir", "claim_file",
           "first_line", "mark_dir", "output_kind"]
