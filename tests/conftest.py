"""Shared pytest fixtures: a default config; Ctrl-C reaches the children the tests start."""

from __future__ import annotations

import signal

import pytest

from common.config import Config


def pytest_configure(config: pytest.Config) -> None:
    """A shell without job control starts a background command (`pytest &`) with SIGINT
    ignored, and every child it starts inherits that: the tests that end a process with
    Ctrl-C then see it run on. With a handler here, exec gives the children SIGINT's default
    back (Python's KeyboardInterrupt)."""
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture
def default_config() -> Config:
    return Config()
