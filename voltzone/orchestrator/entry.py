"""The ``voltzone`` console script: Ctrl-C while the heavy libraries load ends as quietly as later."""

from __future__ import annotations

import sys
from collections.abc import Sequence


def main(argv: Sequence[str] | None = None) -> int:
    from voltzone import interrupts

    interrupts.install()
    try:
        from voltzone.orchestrator.cli import main as cli_main
    except KeyboardInterrupt:
        print("voltzone: interrupted", file=sys.stderr)
        return 130
    return cli_main(argv)


if __name__ == "__main__":
    sys.exit(main())
