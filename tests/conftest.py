"""Shared fixtures."""

from __future__ import annotations

from pathlib import Path

import pytest

DATA = Path(__file__).parent / "data"


@pytest.fixture
def case3_m() -> Path:
    return DATA / "matpower" / "case3.m"


INDEPENDENT_FILES = {"test_docs_commands.py"}
"""files whose tests share no fixture: spread over the workers one test at a time"""
LONG_FIRST = ("test_docs_commands.py", "test_stability_block.py", "test_golden.py", "test_failsafe.py")
"""the files with the longest tests, handed out first so that no worker starts one at the end"""


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """With ``-n 2 --dist loadgroup`` (``make test``): the tests of a file run on one worker, which
    builds the file's shared fixtures once, except the files of :data:`INDEPENDENT_FILES`, whose long
    tests (the README's commands) would otherwise all queue on one worker, and the tests that name
    their own ``xdist_group`` (tests of several files that read one run); :data:`LONG_FIRST` first."""
    rank = {name: k for k, name in enumerate(LONG_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: the files' own order kept
    for item in items:
        if item.get_closest_marker("xdist_group") is not None:  # a group of its own (tests sharing a run)
            continue
        name = item.path.name
        group = item.nodeid if name in INDEPENDENT_FILES else name
        item.add_marker(pytest.mark.xdist_group(group))
