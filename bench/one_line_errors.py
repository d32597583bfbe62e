"""A bench script's expected errors (a missing or damaged model or sequence) as edge-omen reports its own:
one line on stderr and edge-omen's exit code, no traceback."""

from __future__ import annotations

import sys
from typing import Callable


def run_main(name: str, main: Callable[[], None]) -> None:
    from edge_omen.errors import EdgeOmenError

    try:
        main()
    except EdgeOmenError as e:
        print(f"{name}: error: {e}", file=sys.stderr)
        sys.exit(e.exit_code)
