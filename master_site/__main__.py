"""`python -m master_site`: the master site as one process (see `--help`)."""

from __future__ import annotations

import sys

from telerehab_runtime.realtime import one_blas_thread

DESCRIPTION = (
    "The therapist's master site of a telerehab session, as one process. It prints one "
    "'telerehab-ready' line and declares a Zenoh liveliness token when ready."
)


def main(argv: list[str] | None = None) -> int:
    one_blas_thread()  # before numpy is imported, with the core
    from master_site.core import MasterCore
    from telerehab_runtime.site import site_main

    # the master announces tick 0 of a realtime run; the slave adopts it
    return site_main("master", MasterCore, DESCRIPTION, argv, announce_start=True)


if __name__ == "__main__":
    sys.exit(main())
