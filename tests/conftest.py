"""Shared pytest fixtures: free loopback ports and a default config."""

from __future__ import annotations

import socket

import pytest

from common.config import Config


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nobody listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def default_config() -> Config:
    return Config()
