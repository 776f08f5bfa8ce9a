"""The `telerehab` command with keys: keygen makes both keys, and `telerehab run` says what is
wrong with an endpoint or a key file in one line before it starts any process."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from telerehab.cli import main
from telerehab_runtime.auth import derive_relay_key, key_id, read_key_file, read_relay_key_file


def one_error_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("telerehab: error: ")
    return err[0]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["-l", "foo"], "-l/--listen 'foo' is not PROTOCOL/ADDRESS"),
        (["-l", "tcp/127.0.0.1"], "expected tcp/HOST:PORT"),
        (["-l", "tcp/127.0.0.1:99999"], "expected tcp/HOST:PORT"),
        (["-l", "carrier-pigeon/1.2.3.4:5"], "unknown protocol 'carrier-pigeon'"),
        (["--key-file", "missing.key"], "key file 'missing.key' does not exist"),
        (["--key-file", "."], "key file '.' cannot be read"),
    ],
    ids=["no-protocol", "no-port", "bad-port", "bad-protocol", "missing-key", "unreadable-key"],
)
def test_run_refuses_bad_input_before_any_process_starts(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys, args: list[str], message: str
) -> None:
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "out"
    code = main(["run", *args, "--out", str(out), "--duration", "0.1", "--quiet", "--rerun", "off"])
    assert code == 2
    assert message in one_error_line(capsys)
    assert not out.exists()  # nothing was started, nothing written


def test_run_refuses_a_relay_key_as_the_session_key(tmp_path: Path, capsys) -> None:
    assert main(["keygen", "--out", str(tmp_path / "session.key")]) == 0
    capsys.readouterr()
    code = main(["run", "--key-file", str(tmp_path / "relay.key"), "--out", str(tmp_path / "o")])
    assert code == 2 and "holds a relay key" in one_error_line(capsys)


def test_keygen_writes_the_session_key_and_its_relay_key(tmp_path: Path, capsys) -> None:
    session = tmp_path / "keys" / "session.key"
    session.parent.mkdir()
    assert main(["keygen", "--out", str(session)]) == 0
    err = capsys.readouterr().err
    key = read_key_file(str(session))
    relay = read_relay_key_file(str(session.parent / "relay.key"))
    assert relay == derive_relay_key(key)
    assert key_id(key) in err and key_id(relay) in err and key.hex() not in err
    for path in (session, session.parent / "relay.key"):
        assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
    # never overwritten
    assert main(["keygen", "--out", str(session)]) == 2
    assert "already exists" in one_error_line(capsys)
    # the relay key of an existing session key, printed or written
    assert main(["keygen", "--relay-of", str(session)]) == 0
    assert capsys.readouterr().out.strip() == "relay:" + relay.hex()
    other = tmp_path / "relay2.key"
    assert main(["keygen", "--relay-of", str(session), "--relay-out", str(other)]) == 0
    assert read_relay_key_file(str(other)) == relay


def test_keygen_makes_the_folder_of_its_keys_private(tmp_path: Path, capsys) -> None:
    # the README's `telerehab keygen --out keys/session.key` in a fresh checkout
    session = tmp_path / "keys" / "session.key"
    assert main(["keygen", "--out", str(session)]) == 0
    assert (session.parent / "relay.key").is_file()
    assert stat.S_IMODE(os.stat(session.parent).st_mode) == 0o700
    assert stat.S_IMODE(os.stat(session).st_mode) == 0o600


def test_netem_commands_check_the_endpoint_and_the_key_file(tmp_path: Path, capsys) -> None:
    assert main(["netem", "set", "-e", "nowhere", "--m2s", "delay 1ms"]) == 2
    assert "is not PROTOCOL/ADDRESS" in one_error_line(capsys)
    code = main(["netem", "stats", "-e", "tcp/127.0.0.1:1", "--key-file", str(tmp_path / "no")])
    assert code == 2 and "does not exist" in one_error_line(capsys)
