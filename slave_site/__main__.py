"""`python -m slave_site`: the slave site as one process (see `--help`)."""

from __future__ import annotations

import sys

from telerehab_runtime.realtime import one_blas_thread

DESCRIPTION = (
    "The patient's slave site of a telerehab session, as one process. It prints one "
    "'telerehab-ready' line and declares a Zenoh liveliness token when ready."
)


def main(argv: list[str] | None = None) -> int:
    one_blas_thread()  # before numpy is imported, with the core
    from slave_site.core import SlaveCore
    from telerehab_runtime.site import site_main

    return site_main("slave", SlaveCore, DESCRIPTION, argv)


if __name__ == "__main__":
    sys.exit(main())
