"""`python -m netem`: the netem relay as one process (see `--help`)."""

from __future__ import annotations

import sys

from netem.relay import relay_main


def main(argv: list[str] | None = None) -> int:
    return relay_main(argv)


if __name__ == "__main__":
    sys.exit(main())
