"""voltzone: optimal voltage control of transmission grids, centralized and decentralized.

The names below are the public API (:mod:`voltzone.api`); they load on first use, so that
``import voltzone`` stays quick.  Everything else is internal and may change.
"""

from __future__ import annotations

from typing import Any

__version__ = "0.1.0"

_API = {"Problem", "problem", "partition", "controller", "decentralized", "simulate", "compare", "Comparison",
        "StepRecord", "METHODS"}
_SETTINGS = {"Settings", "AgentSettings"}

__all__ = sorted(_API | _SETTINGS)


def __getattr__(name: str) -> Any:
    if name in _API:
        from voltzone import api

        return getattr(api, name)
    if name in _SETTINGS:
        from voltzone import settings

        return getattr(settings, name)
    raise AttributeError(f"module 'voltzone' has no attribute {name!r}")
