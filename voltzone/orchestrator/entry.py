"""The ``voltzone`` console script: Ctrl-C while the heavy libraries load ends as quietly as later."""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence


def main(argv: Sequence[str] | None = None) -> int:
    from voltzone import interrupts

    interrupts.install()
    try:
        from voltzone.orchestrator.cli import main as cli_main

        interrupts.check()  # a Ctrl-C the import system could only report, not raise
    except BaseException:
        if not interrupts.requested():
            raise
        # A Ctrl-C inside an extension's import may surface as another error (numpy's ImportError),
        # and one raised through the interpreter's own code runner marks the process for a
        # self-kill by SIGINT at exit even when caught: leave at once, nothing was written yet.
        print("voltzone: interrupted", file=sys.stderr, flush=True)
        os._exit(130)
    return cli_main(argv)


if __name__ == "__main__":
    sys.exit(main())
