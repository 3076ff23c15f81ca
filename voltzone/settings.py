"""One settings object for every process of a run: objective weights, solver and agent constants.

The orchestrator builds one :class:`Settings` and every zone agent receives it whole: in process
as the object, over Zenoh as its JSON (a file for agents the orchestrator launches, and inside
every step message for all of them; an agent holding other settings adopts the step's and
rebuilds its model).  Decisions carry the :meth:`Settings.digest` they were made with, and the
orchestrator refuses one made with other settings.  Every field checks itself when built and a
bad value is a one-line :class:`~voltzone.errors.InputError` naming it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import types
import typing
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from voltzone.agents.coordination import Coordination
from voltzone.agents.settings import AgentSettings
from voltzone.control.formulation import DEFAULT_STABILITY_LIMIT
from voltzone.control.options import SolverOptions, Weights
from voltzone.errors import InputError

FORMAT = 1


@dataclass(frozen=True)
class Settings:
    weights: Weights = field(default_factory=Weights)
    solver: SolverOptions = field(default_factory=SolverOptions)
    agent: AgentSettings = field(default_factory=AgentSettings)
    stability_limit: float | None = DEFAULT_STABILITY_LIMIT
    """the formulation's voltage-stability constraint (largest dV/dQ, pu/pu); None: off"""

    def __post_init__(self) -> None:
        lim = self.stability_limit
        if lim is not None and (isinstance(lim, bool) or not isinstance(lim, int | float) or not 0 < lim < 1e300):
            raise InputError("settings", "stability_limit", lim, "must be positive (or null: off)")

    def to_json(self) -> dict:
        return {"format": FORMAT, **dataclasses.asdict(self)}

    @classmethod
    def from_json(cls, doc: Any, source: str = "settings") -> Settings:
        """The inverse of :meth:`to_json`; unknown or bad fields are refused by name."""
        if not isinstance(doc, dict):
            raise InputError(source, "settings", type(doc).__name__, "expected an object")
        doc = dict(doc)
        if doc.pop("format", FORMAT) != FORMAT:
            raise InputError(source, "format", doc.get("format"), f"this voltzone reads format {FORMAT}")
        return _build(cls, doc, source, "")

    @classmethod
    def load(cls, path: str | Path) -> Settings:
        try:
            doc = json.loads(Path(path).read_text())
        except (OSError, ValueError) as exc:
            raise InputError(str(path), "settings", "?", f"cannot read: {exc}") from None
        return cls.from_json(doc, str(path))

    def write(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_json(), indent=1))

    def digest(self) -> str:
        """A short fingerprint of every value (equal settings, equal digest)."""
        text = json.dumps(self.to_json(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def _build(cls: type, doc: dict, source: str, prefix: str) -> Any:
    hints = typing.get_type_hints(cls)
    known = {f.name for f in fields(cls)}
    for k in doc:
        if k not in known:
            raise InputError(source, prefix + k, doc[k], f"unknown field (known: {', '.join(sorted(known))})")
    kwargs = {k: _value(hints[k], v, source, prefix + k) for k, v in doc.items()}
    try:
        return cls(**kwargs)
    except InputError as exc:
        raise InputError(source, prefix + exc.field, exc.value, exc.reason) from None
    except TypeError as exc:
        raise InputError(source, prefix.rstrip(".") or "settings", "?", str(exc)) from None


def _value(hint: Any, v: Any, source: str, name: str) -> Any:
    """JSON value -> the field's type: nested records built, lists back to tuples."""
    if dataclasses.is_dataclass(hint):
        if not isinstance(v, dict):
            raise InputError(source, name, v, "expected an object")
        return _build(hint, v, source, name + ".")
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        return None if v is None else _value(args[0], v, source, name)
    if origin is tuple:
        if not isinstance(v, list | tuple):
            raise InputError(source, name, v, "expected a list")
        args = typing.get_args(hint)
        inner = args[0] if len(args) == 2 and args[1] is Ellipsis else None
        return tuple(_value(inner, x, source, name) if inner is not None else _plain(x) for x in v)
    return v


def _plain(x: Any) -> Any:
    return tuple(_plain(y) for y in x) if isinstance(x, list) else x


__all__ = ["Settings", "AgentSettings", "Coordination", "SolverOptions", "Weights"]
