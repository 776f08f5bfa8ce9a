"""The programs cap glibc's malloc arenas (telerehab_runtime.realtime.limit_malloc_arenas):
threads that allocate at once without the GIL (Zenoh's) then share two, as measured."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import textwrap

import pytest

from telerehab_runtime import options
from telerehab_runtime.realtime import MALLOC_ARENAS

# eight threads malloc and free at once (ctypes lets go of the GIL), then glibc counts its
# arenas on stderr
CONTENDED = textwrap.dedent(
    """
    import ctypes, sys, threading
    from telerehab_runtime.realtime import limit_malloc_arenas
    print(limit_malloc_arenas(), flush=True) if sys.argv[1] == "capped" else None
    libc = ctypes.CDLL(None)
    libc.malloc.restype = ctypes.c_void_p
    libc.free.argtypes = [ctypes.c_void_p]
    def work():
        for _ in range(20000):
            libc.free(libc.malloc(5000))
    threads = [threading.Thread(target=work) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    libc.malloc_stats()
    """
)


def _arenas(mode: str, env: dict[str, str] | None = None) -> tuple[int, str]:
    done = subprocess.run([sys.executable, "-c", CONTENDED, mode], capture_output=True,
                          text=True, timeout=60, env=env)  # fmt: skip
    assert done.returncode == 0, done.stderr
    return done.stderr.count("Arena "), done.stdout.strip()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc")
def test_capped_threads_share_two_arenas_where_uncapped_ones_make_more() -> None:
    uncapped, _ = _arenas("uncapped")
    capped, said = _arenas("capped")
    assert said == "True"
    assert capped == MALLOC_ARENAS < uncapped


def test_a_users_malloc_arena_max_stands() -> None:
    capped, said = _arenas("capped", env={**os.environ, "MALLOC_ARENA_MAX": "4"})
    assert said == "False"  # left to glibc, which reads the variable itself
    assert capped == 4


def test_every_program_caps_them_before_it_builds_anything(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    calls: list[str] = []
    monkeypatch.setattr(options, "limit_malloc_arenas", lambda: calls.append("arenas"))
    parser = argparse.ArgumentParser()
    parser.add_argument("--log-level", default="INFO")

    def build(_args: argparse.Namespace) -> object:
        calls.append("build")
        return lambda: None

    assert options.run_process_main("prog", [], parser, build) == 0
    assert calls == ["arenas", "build"]
