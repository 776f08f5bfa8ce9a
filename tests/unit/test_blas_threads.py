"""Every program asks numpy's OpenBLAS for one thread before numpy is imported
(telerehab_runtime.realtime.one_blas_thread): the thread per CPU it would start spins during
the import, on the CPUs that bring tick 0."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest

from telerehab.check import usable_cpus
from telerehab_runtime.realtime import BLAS_THREADS_VAR

PROGRAMS = ["telerehab.cli", "master_site.__main__", "slave_site.__main__", "netem.__main__"]

# import the program's entry module, run its `main --help`, then say whether numpy came in
# before main ran and what the variable says after it
ENTRY = textwrap.dedent(
    """
    import importlib, os, sys
    module = importlib.import_module(sys.argv[1])
    before = "numpy" in sys.modules
    try:
        module.main(["--help"])
    except SystemExit:
        pass
    print(before, os.environ.get("OPENBLAS_NUM_THREADS"))
    """
)

# threads of this process once numpy is imported, with or without the call first
THREADS = textwrap.dedent(
    """
    import os, sys
    if sys.argv[1] == "one":
        from telerehab_runtime.realtime import one_blas_thread
        one_blas_thread()
    import numpy
    print(len(os.listdir("/proc/self/task")))
    """
)


def _run(code: str, arg: str, env: dict[str, str]) -> str:
    done = subprocess.run([sys.executable, "-c", code, arg], capture_output=True, text=True,
                          timeout=60, env=env)  # fmt: skip
    assert done.returncode == 0, done.stderr
    return done.stdout.strip().splitlines()[-1]


# what OpenBLAS reads for its thread count, in its order
THREAD_VARS = (BLAS_THREADS_VAR, "GOTO_NUM_THREADS", "OMP_NUM_THREADS")


def _env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in THREAD_VARS}
    return {**env, **extra}


@pytest.mark.parametrize("module", PROGRAMS)
def test_each_program_asks_for_one_thread_before_numpy_comes_in(module: str) -> None:
    assert _run(ENTRY, module, _env()) == "False 1"


def test_a_users_choice_stands() -> None:
    assert _run(ENTRY, "slave_site.__main__", _env(OPENBLAS_NUM_THREADS="2")) == "False 2"


@pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="counts threads in /proc")
# (OpenBLAS counts the CPUs this process may run on, as usable_cpus does)
@pytest.mark.skipif(usable_cpus()[0] < 2, reason="OpenBLAS starts no thread on 1 CPU")
def test_numpy_then_starts_no_thread_beside_the_main_one() -> None:
    assert int(_run(THREADS, "default", _env())) > 1  # what the call avoids
    assert int(_run(THREADS, "one", _env())) == 1
