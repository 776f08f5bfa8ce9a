"""The zero-delay reproduction in-process: SPEC §5 magnitudes, ablation and determinism."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from common.config import Config
from telerehab.engine import RunResult, run_inproc
from telerehab_runtime.files import load_config


@pytest.fixture(scope="module")
def default_run() -> RunResult:
    return run_inproc(Config())


@pytest.fixture(scope="module")
def metrics(default_run: RunResult) -> dict:
    return default_run.metrics()


@pytest.mark.slow
def test_steady_tracking_rms_below_1e_3_rad(metrics: dict) -> None:
    assert max(metrics["master"]["tracking_rms_tail_rad"]) < 1e-3


def test_max_error_after_5_s_below_1e_2_rad(metrics: dict) -> None:
    assert max(metrics["master"]["max_abs_error_after_5s_rad"]) < 1e-2


def test_torque_spike_then_below_about_100_Nm(metrics: dict) -> None:
    assert 100 < max(metrics["master"]["peak_torque_Nm"]) < 1000
    assert max(metrics["master"]["peak_torque_after_1s_Nm"]) < 100


def test_H_hat_within_5_percent_by_10_s(default_run: RunResult, metrics: dict) -> None:
    assert max(metrics["slave"]["H_hat_rel_error_at_10s"]) < 0.05
    s = default_run.slave.trace.columns_dict()
    after = s["t_s"] >= 10.0
    for axis in ("Hhat_x_kg", "Hhat_y_kg"):
        assert np.max(np.abs(s[axis][after] - 2.0)) < 0.05 * 2.0


def test_contact_force_a_few_tens_of_newtons(metrics: dict) -> None:
    assert 10 < metrics["slave"]["peak_contact_force_norm_N"] < 100


@pytest.mark.slow
def test_rbf_off_makes_the_steady_error_at_least_5x_larger(metrics: dict) -> None:
    cfg = load_config(None, ["master.rbf_enabled=false"])
    off = run_inproc(cfg).metrics()["master"]["tracking_rms_tail_rad"]
    on = metrics["master"]["tracking_rms_tail_rad"]
    assert all(b >= 5 * a for a, b in zip(on, off, strict=True))


def test_perfect_link_delivers_everything_at_once(metrics: dict) -> None:
    for direction in ("m2s", "s2m"):
        link = metrics["network"][direction]
        assert link["sent"] == link["delivered"] == link["accepted"] == 20_000
        assert link["dropped"] == 0 and link["latency_ms"]["p99"] == 0.0


@pytest.mark.slow
def test_two_runs_same_config_give_identical_traces(default_run: RunResult) -> None:
    again = run_inproc(Config())
    assert default_run.master.trace.array().tobytes() == again.master.trace.array().tobytes()
    assert default_run.slave.trace.array().tobytes() == again.slave.trace.array().tobytes()


def test_seed_matters_only_where_randomness_is() -> None:
    short = load_config(None, ["run.duration_s=0.5", "network.m2s=delay 5ms 2ms loss 10%"])
    a = run_inproc(short).slave.trace.array()
    b = run_inproc(short).slave.trace.array()
    c = run_inproc(dataclasses.replace(short, run=dataclasses.replace(short.run, seed=7)))
    assert a.tobytes() == b.tobytes()
    assert a.tobytes() != c.slave.trace.array().tobytes()


def test_the_slave_meets_the_configured_delay_as_its_master_age(metrics: dict) -> None:
    # zero delay: the sample of the same tick; 20 ms one way: 20 ms old, every tick
    assert metrics["slave"]["master_age_ms"] == {"p50": 0.0, "p99": 0.0, "max": 0.0}
    delayed = load_config(None, ["run.duration_s=0.5", "network.m2s=delay 20ms"])
    age = run_inproc(delayed).metrics()["slave"]["master_age_ms"]
    assert age["p50"] == pytest.approx(20.0) and age["max"] == pytest.approx(20.0)
