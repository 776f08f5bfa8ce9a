"""`python -m netem`: the netem relay as one process (see `--help`)."""

from __future__ import annotations

import sys

from telerehab_runtime.realtime import one_blas_thread


def main(argv: list[str] | None = None) -> int:
    one_blas_thread()  # before numpy is imported, with the relay
    from netem.relay import relay_main

    return relay_main(argv)


if __name__ == "__main__":
    sys.exit(main())
