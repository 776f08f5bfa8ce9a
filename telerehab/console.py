"""The console the command line prints its tables to (rich only: cheap to import, so that a
quick command such as `telerehab netem stats` does not pay for the engine and numpy)."""

from __future__ import annotations

import os

from rich.console import Console

# console width for tables written to a pipe or a log [characters]: rich would use 80 and cut
# cells ("directi…"); a table is only as wide as its content, so a wide limit costs nothing
PIPE_WIDTH = 200


def make_console(pipe_width: int = PIPE_WIDTH) -> Console:
    """A terminal's own width; anything else (a pipe, a log file) `pipe_width`, unless
    $COLUMNS says otherwise."""
    term = Console()
    if term.is_terminal or "COLUMNS" in os.environ:
        return term
    return Console(width=pipe_width)
