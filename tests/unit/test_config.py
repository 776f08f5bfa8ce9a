"""Configuration: SPEC defaults, TOML loading, overrides and the errors a user sees."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from common.config import Config, config_to_toml, parse_overrides
from common.errors import ConfigError
from common.netem_spec import parse_netem
from telerehab_runtime.files import load_config


def test_defaults_are_the_spec_values() -> None:
    cfg = Config()
    assert (cfg.arm.m1_kg, cfg.arm.m2_kg, cfg.arm.r1_m, cfg.arm.r2_m) == (1.5, 1.5, 1.0, 0.8)
    assert cfg.arm.g0_mps2 == 9.81 and cfg.arm.q0_rad == (0.0, 0.0)
    assert (cfg.disturbance.viscous_Nms_per_rad, cfg.disturbance.coulomb_Nm) == (10.0, 30.0)
    assert cfg.disturbance.coulomb_sign_of == "velocity"
    assert (cfg.master.gamma, cfg.master.alpha, cfg.master.eta) == (0.05, 20.0, 1500.0)
    assert cfg.master.rbf_centres == (-1.5, -1.0, -0.5, 0.0, 0.5, 1.0, 1.5)
    assert cfg.master.rbf_width == 10.0
    s = cfg.slave
    assert (s.lambda1, s.lambda2, s.k_f, s.lambda_, s.gamma_H) == (10.0, 25.0, 1.0, 6.0, 5.0)
    assert s.H_true_kg == (2.0, 2.0) and s.H_hat0_kg == (0.0, 0.0)
    assert (cfg.patient.K_e_N_per_m, cfg.patient.B_e_Ns_per_m) == (30.0, 3.0)
    assert (cfg.run.dt_s, cfg.run.duration_s, cfg.run.n_ticks) == (0.001, 20.0, 20_000)
    assert cfg.trajectory.kind == "sinusoid" and cfg.trajectory.amplitude_rad == (1.0, 1.0)


def test_toml_file_and_overrides(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text('[master]\ngamma = 0.1\n[patient]\nkind = "spastic"\n')
    cfg = load_config(path, ["master.alpha=15", "run.duration_s=2", "network.m2s=delay 5ms"])
    assert cfg.master.gamma == 0.1 and cfg.master.alpha == 15.0
    assert cfg.patient.kind == "spastic" and cfg.run.duration_s == 2.0
    assert cfg.network.m2s == parse_netem("delay 5ms")


def test_resolved_config_round_trips_through_toml(tmp_path: Path) -> None:
    cfg = load_config(
        None, ["slave.lambda2=36", "arm.q0_rad=[0.1, -0.2]", "patient.rest_m=[1.0, 0.5]"]
    )
    path = tmp_path / "resolved.toml"
    path.write_text(config_to_toml(cfg))
    assert load_config(path) == cfg


def test_csv_path_resolves_against_the_config_file(tmp_path: Path) -> None:
    (tmp_path / "c.toml").write_text('[trajectory]\nkind = "csv"\ncsv_path = "traj.csv"\n')
    cfg = load_config(tmp_path / "c.toml")
    assert cfg.trajectory.csv_path == str((tmp_path / "traj.csv").resolve())


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        (["master.gama=0.1"], r"unknown config key 'master.gama' \(did you mean 'gamma'\?\)"),
        (["mastr.gamma=0.1"], r"unknown config key 'mastr'"),
        (["master.gamma=abc"], r"master.gamma: expected a number, got 'abc'"),
        (["master.gamma=-1"], r"master.gamma must be a finite number > 0, got -1.0"),
        (["master.rbf_enabled=1"], r"master.rbf_enabled: expected a boolean"),
        (["arm.q0_rad=[1, 2, 3]"], r"arm.q0_rad: expected a list of 2 numbers"),
        (["patient.kind=grumpy"], r"patient.kind: expected one of 'spring_damper'"),
        (["run.dt_s=0"], r"run.dt_s must be a finite number > 0, got 0.0"),
        (["run.seed=1.5"], r"run.seed: expected an integer, got 1.5"),
        (["master=3"], r"master: expected a table of settings"),
        (["gamma"], r"--set expects key=value"),
        (["trajectory.kind=csv"], r"trajectory.csv_path must name a file"),
    ],
    ids=[
        "typo-key", "typo-section", "bad-type", "bad-value", "bool-type", "pair-length",
        "bad-literal", "zero-dt", "int-type", "section-as-value", "no-equals", "csv-without-path",
    ],
)  # fmt: skip
def test_bad_config_names_the_key_and_value(overrides: list[str], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        load_config(None, overrides)


def test_bad_toml_file_is_reported(tmp_path: Path) -> None:
    path = tmp_path / "broken.toml"
    path.write_text("[master\ngamma = 1\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(path)
    with pytest.raises(ConfigError, match="cannot read config file"):
        load_config(tmp_path / "missing.toml")


def test_override_values_parse_as_toml() -> None:
    assert parse_overrides(["a.b=1", "a.c=[1, 2]", "a.d=word", 'a.e="q"', "a.f=true"]) == {
        "a": {"b": 1, "c": [1, 2], "d": "word", "e": "q", "f": True}
    }


def test_cli_config_show_prints_resolved_toml() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "telerehab.cli", "config", "show", "--set", "master.gamma=0.2"],
        capture_output=True, text=True, check=True,
    )  # fmt: skip
    assert "[master]\ngamma = 0.2\n" in out.stdout
    assert "[slave]" in out.stdout and "lambda_ = 6.0" in out.stdout


def test_cli_bad_config_is_one_line_without_traceback() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "telerehab.cli", "config", "show", "--set", "slave.lambda=3"],
        capture_output=True, text=True,
    )  # fmt: skip
    assert out.returncode == 2
    assert "Traceback" not in out.stderr
    assert out.stderr.strip().startswith("telerehab: error: unknown config key 'slave.lambda'")


def test_a_config_file_error_names_the_file_an_override_error_does_not(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[master]\ngama = 1\n", encoding="utf-8")
    with pytest.raises(
        ConfigError, match=r"^config file '.*bad\.toml': unknown config key 'master\.gama'"
    ):
        load_config(bad)
    good = tmp_path / "good.toml"
    good.write_text("[master]\ngamma = 0.5\n", encoding="utf-8")
    with pytest.raises(ConfigError, match=r"^unknown config key 'master\.gama'") as caught:
        load_config(good, ["master.gama=1"])
    assert "good.toml" not in str(caught.value)
