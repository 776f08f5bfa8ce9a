"""Unit tests for the Rerun module: --rerun parsing, recording ids, .rrd contents, merging."""

from __future__ import annotations

import collections
import os
import signal
import subprocess
import sys
import textwrap
import uuid
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from common.errors import ConfigError
from master_site.core import MASTER_COLUMNS
from slave_site.core import SLAVE_COLUMNS
from telerehab.viz.logger import (
    APP_ID,
    DEFAULT_URL,
    RerunLogger,
    RerunSpec,
    entity_paths,
    make_blueprint,
    merge_recordings,
    merge_role_files,
    parse_rerun_spec,
    recording_id_for,
    rerun_cli,
    role_path,
    save_blueprint,
)

REPO = Path(__file__).resolve().parents[2]
CLI_TIMEOUT_S = 60.0


# --------------------------------------------------------------------------- helpers


def synthetic(columns: tuple[str, ...], n: int, t0: float = 0.0) -> dict[str, np.ndarray]:
    """n rows of 1 ms ticks for every column; safety goes RUN → HOLD → RUN."""
    t = t0 + np.arange(n) * 1e-3
    cols = {name: np.sin(t + i) for i, name in enumerate(columns)}
    cols["t_s"] = t
    if "safety" in cols:
        cols["safety"] = np.where((t >= 0.25) & (t < 0.35), 2.0, 0.0)
    return cols


def batches(cols: dict[str, np.ndarray], size: int) -> list[dict[str, np.ndarray]]:
    n = len(cols["t_s"])
    return [{k: v[i : i + size] for k, v in cols.items()} for i in range(0, n, size)]


def temporal_rows(path: Path) -> collections.Counter[str]:
    """Rows per entity on a timeline (static style rows left out), read back with RrdReader."""
    counts: collections.Counter[str] = collections.Counter()
    for chunk in RrdReader(path).stream():
        if not chunk.is_static:
            counts[chunk.entity_path] += chunk.num_rows
    return counts


def static_entities(path: Path) -> set[str]:
    return {c.entity_path for c in RrdReader(path).stream() if c.is_static}


def timelines(path: Path) -> set[str]:
    return {t for c in RrdReader(path).stream() for t in c.timeline_names}


def save_spec(path: Path) -> RerunSpec:
    return parse_rerun_spec(f"save={path}")


# --------------------------------------------------------------------------- parsing


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("off", RerunSpec(mode="off")),
        (" OFF ", RerunSpec(mode="off")),
        ("spawn", RerunSpec(mode="spawn")),
        ("connect", RerunSpec(mode="connect", url=DEFAULT_URL)),
        (
            "connect=rerun+http://10.0.0.5:9877/proxy",
            RerunSpec(mode="connect", url="rerun+http://10.0.0.5:9877/proxy"),
        ),
        ("connect=rerun://host:1/proxy", RerunSpec(mode="connect", url="rerun://host:1/proxy")),
        ("serve", RerunSpec(mode="serve")),
        ("serve=9999", RerunSpec(mode="serve", port=9999)),
        ("save=out/run.rrd", RerunSpec(mode="save", path=Path("out/run.rrd"))),
    ],
    ids=["off", "off-spaces-case", "spawn", "connect-default", "connect-url", "connect-rerun",
         "serve", "serve-port", "save"],
)  # fmt: skip
def test_parse_valid(text: str, expected: RerunSpec) -> None:
    spec = parse_rerun_spec(text)
    assert spec == expected
    assert parse_rerun_spec(str(spec)) == spec  # str() gives back a valid form


@pytest.mark.parametrize(
    "text",
    ["", "on", "save", "save=", "save=run.txt", "connect=http://127.0.0.1:9876/proxy",
     "connect=rerun+http://127.0.0.1:9876", "serve=port", "serve=70000", "spawn=1", "off=x"],
    ids=["empty", "unknown", "save-no-path", "save-empty", "save-not-rrd", "connect-bad-scheme",
         "connect-no-proxy", "serve-not-int", "serve-out-of-range", "spawn-value", "off-value"],
)  # fmt: skip
def test_parse_invalid_names_value_and_forms(text: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_rerun_spec(text)
    message = str(info.value)
    assert repr(text) in message
    assert "connect=URL" in message and "save=PATH" in message


def test_spec_checks_itself() -> None:
    with pytest.raises(ConfigError, match="path"):
        RerunSpec(mode="save")
    with pytest.raises(ConfigError, match="mode"):
        RerunSpec(mode="record")  # type: ignore[arg-type]
    assert not RerunSpec().enabled and RerunSpec(mode="spawn").enabled


def test_for_child_joins_the_parents_viewer_or_server() -> None:
    assert parse_rerun_spec("spawn").for_child() == RerunSpec(mode="connect", url=DEFAULT_URL)
    assert parse_rerun_spec("serve=9999").for_child() == RerunSpec(
        mode="connect", url="rerun+http://127.0.0.1:9999/proxy"
    )
    for text in ("off", "connect", "save=a/run.rrd"):
        assert parse_rerun_spec(text).for_child() == parse_rerun_spec(text)


def test_recording_id_is_deterministic_per_session_and_run() -> None:
    a = recording_id_for("lab1", "run-7")
    assert a == recording_id_for("lab1", "run-7")
    assert uuid.UUID(a).version == 5
    assert a != recording_id_for("lab1", "run-8")
    assert a != recording_id_for("lab2", "run-7")
    with pytest.raises(ConfigError):
        recording_id_for("", "run-7")


def test_role_path_inserts_the_role() -> None:
    assert role_path(Path("out/run.rrd"), "master") == Path("out/run.master.rrd")


def test_bad_role_is_rejected(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="role"):
        RerunLogger(save_spec(tmp_path / "x.rrd"), role="a/b", session="s", run_id="r",
                    wall_clock=False)  # fmt: skip


# --------------------------------------------------------------------------- saved contents


def test_off_writes_nothing_and_every_call_is_a_no_op(tmp_path: Path) -> None:
    with RerunLogger(RerunSpec(), role="master", session="s", run_id="r", wall_clock=False) as lg:
        assert not lg.enabled
        lg.log_rows("master", synthetic(MASTER_COLUMNS, 10))
        lg.log_network("m2s", 0.0, 1.0, 1, 0, 0)
        lg.log_event("nothing")
        assert lg.pump() == 0
    assert list(tmp_path.iterdir()) == []


def test_master_and_slave_rows_are_saved_with_matching_counts(tmp_path: Path) -> None:
    n, size = 1000, 100
    master, slave = synthetic(MASTER_COLUMNS, n), synthetic(SLAVE_COLUMNS, n)
    spec = save_spec(tmp_path / "x.rrd")
    with RerunLogger(spec, role="engine", session="s", run_id="r", wall_clock=False,
                     H_true_kg=(2.0, 2.0)) as lg:  # fmt: skip
        for bm, bs in zip(batches(master, size), batches(slave, size), strict=True):
            lg.log_rows("master", bm)
            lg.log_rows("slave", bs)
        lg.log_network("m2s", np.arange(10) * 0.1, np.full(10, 0.4), np.arange(10), np.zeros(10),
                       np.ones(10))  # fmt: skip
        lg.log_netem_settings("m2s", "delay 20ms loss 1%")
        lg.log_event("reconfigured", "warn")
        path = lg.path
    assert path == tmp_path / "x.engine.rrd"
    counts = temporal_rows(path)
    for p in (*entity_paths("master"), *entity_paths("slave")):
        assert counts[f"/{p}"] == n, p
    # arms at one pose per 1/30 s: slots 0..29 in 1 s
    for p in ("arm/master/links", "arm/slave/links", "arm/slave/force", "arm/slave/targets",
              "arm/slave/give"):  # fmt: skip
        assert counts[f"/{p}"] == 30, p
    assert "/arm/slave/patient_rest" in static_entities(path)
    # RUN at the start, HOLD at 0.25 s, RUN at 0.35 s: three states in the lane; the events
    # come from log_safety_transition (test_viz_layout), not from the rows
    assert counts["/slave/safety/state"] == 3
    assert "/events/slave" not in counts
    assert counts["/events/engine"] == 2  # the netem line and the event
    for p in ("latency_ms", "packets", "queue_depth"):
        assert counts[f"/network/m2s/{p}"] == 10
    assert counts["/network/m2s/netem"] == 1
    # style (names, colours) is logged once, statically, per scalar entity
    assert f"/{entity_paths('master')[0]}" in static_entities(path)
    assert timelines(path) == {"sim_time"}
    [entry] = RrdReader(path).recordings()
    assert entry.application_id == APP_ID
    assert entry.recording_id == recording_id_for("s", "r")


def test_a_recording_saved_without_footer_holds_every_row(tmp_path: Path) -> None:
    """The viewer bridge's file (footer=False): the rows are all there, but no index of its
    chunks (which the file sink would hold in memory until the end)."""
    n = 1000
    for footer in (True, False):
        spec = save_spec(tmp_path / f"f{footer}.rrd")
        with RerunLogger(spec, role="viz", session="s", run_id="r", wall_clock=False,
                         split_files=False, footer=footer) as lg:  # fmt: skip
            for b in batches(synthetic(SLAVE_COLUMNS, n), 100):
                lg.log_rows("slave", b)
        counts = temporal_rows(spec.path)
        assert all(counts[f"/{p}"] == n for p in entity_paths("slave"))
        done = subprocess.run(
            [*rerun_cli(), "rrd", "verify", str(spec.path)],
            capture_output=True,
            text=True,
            timeout=CLI_TIMEOUT_S,
        )
        assert (done.returncode == 0) == footer, done.stderr
        assert footer or "footer" in done.stderr.lower() + done.stdout.lower()


def test_prefixed_columns_and_missing_columns(tmp_path: Path) -> None:
    cols = synthetic(MASTER_COLUMNS, 50)
    prefixed = {("t_s" if k == "t_s" else f"master.{k}"): v for k, v in cols.items()}
    del prefixed["master.tau1_Nm"]
    with RerunLogger(save_spec(tmp_path / "p.rrd"), role="m", session="s", run_id="r",
                     wall_clock=False) as lg:  # fmt: skip
        lg.log_rows("master", prefixed)
        path = lg.path
        with pytest.raises(ValueError, match="t_s"):
            lg.log_rows("master", {"q1_rad": np.zeros(3)})
        with pytest.raises(ValueError, match="source"):
            lg.log_rows("patient", cols)
    counts = temporal_rows(path)
    assert counts["/master/position/joint1"] == 50
    assert "/master/torque/joint1" not in counts  # its column was missing: skipped
    assert counts["/master/torque/joint2"] == 50


def test_wall_clock_adds_the_wall_time_timeline(tmp_path: Path) -> None:
    cols = synthetic(MASTER_COLUMNS, 20)
    cols["wall_ns"] = 1.7e18 + np.arange(20) * 1e6
    with RerunLogger(save_spec(tmp_path / "w.rrd"), role="m", session="s", run_id="r",
                     wall_clock=True) as lg:  # fmt: skip
        lg.log_rows("master", cols)
        lg.log_event("tick")
        path = lg.path
    assert timelines(path) == {"sim_time", "wall_time"}


def test_deferred_sends_wait_for_pump_and_close_drains_them(tmp_path: Path) -> None:
    cols = synthetic(SLAVE_COLUMNS, 100)
    lg = RerunLogger(save_spec(tmp_path / "d.rrd"), role="slave", session="s", run_id="r",
                     wall_clock=False)  # fmt: skip
    lg.log_rows("slave", cols, defer=True)
    assert lg.pending == 1  # the batch's plan: logging it cost this tick nothing
    assert lg.pump(1) > len(entity_paths("slave"))  # planned: one send per entity + arms …
    queued = lg.pending
    assert lg.pump(3) == queued - 3
    lg.close()
    lg.close()  # idempotent
    lg.log_rows("slave", cols)  # after close: a no-op
    assert lg.pending == 0
    counts = temporal_rows(tmp_path / "d.slave.rrd")
    for p in entity_paths("slave"):
        assert counts[f"/{p}"] == 100, p


def test_fast_columns_equal_what_the_archetypes_build(tmp_path: Path) -> None:
    """viz builds Arrow columns itself (3x cheaper): same types, metadata and values as rerun's."""
    import rerun as rr

    from telerehab.viz import logger as viz

    rng = np.random.default_rng(1)
    n = 3
    o, v, pts = rng.random((n, 2)), rng.random((n, 2)), rng.random((2 * n, 2))
    strips, scalars = rng.random((2 * n, 3, 2)), rng.random((n, 3))
    pairs = {
        "arrows": (rr.Arrows2D.columns(origins=o, vectors=v),
                   [viz._column(viz.D_ORIGINS, viz._vec2(o), n),
                    viz._column(viz.D_VECTORS, viz._vec2(v), n)]),
        "points": (rr.Points2D.columns(positions=pts).partition(np.full(n, 2)),
                   [viz._column(viz.D_POSITIONS, viz._vec2(pts), n, 2)]),
        "strips": (rr.LineStrips2D.columns(strips=strips).partition(np.full(n, 2)),
                   [viz._column(viz.D_STRIPS, viz._strips(strips), n, 2)]),
        "scalars": (rr.Scalars.columns(scalars=scalars), [viz._scalar_column(scalars)]),
    }  # fmt: skip
    path = tmp_path / "cmp.rrd"
    rec = rr.RecordingStream("viz-test", recording_id="cmp")
    rec.save(path)
    index = [rr.TimeColumn("sim_time", duration=np.arange(n) * 0.1)]
    for name, (reference, fast) in pairs.items():
        rec.send_columns(f"ref/{name}", indexes=index, columns=reference)
        rec.send_columns(f"new/{name}", indexes=index, columns=fast)
    rec.flush()
    rec.disconnect()
    got = {c.entity_path: c.to_record_batch() for c in RrdReader(path).stream()}
    for name in pairs:
        ref, new = got[f"/ref/{name}"], got[f"/new/{name}"]
        for field in ref.schema:
            if field.name.startswith("rerun.controls"):
                continue
            other = new.schema.field(field.name)
            assert other.type == field.type, (name, field.name)
            assert dict(other.metadata or {}) == dict(field.metadata or {}), (name, field.name)
            assert new.column(field.name).to_pylist() == ref.column(field.name).to_pylist()


# --------------------------------------------------------------------------- several processes


def test_two_processes_share_one_recording_and_merge(tmp_path: Path) -> None:
    spec = save_spec(tmp_path / "run.rrd")
    n = 300
    paths = []
    ids = set()
    for role, columns in (("master", MASTER_COLUMNS), ("slave", SLAVE_COLUMNS)):
        with RerunLogger(spec, role=role, session="lab", run_id="42", wall_clock=False) as lg:
            for b in batches(synthetic(columns, n), 100):
                lg.log_rows(role, b)
            lg.log_event(f"{role} done")
            ids.add(lg.recording_id)
            paths.append(lg.path)
    assert len(ids) == 1
    assert paths == [tmp_path / "run.master.rrd", tmp_path / "run.slave.rrd"]
    # a part left over from another run is not merged in
    with RerunLogger(spec, role="netem", session="lab", run_id="41", wall_clock=False) as lg:
        lg.log_network("m2s", 0.0, 1.0, 1, 0, 0)
    roles = ["master", "slave", "netem", "launcher"]  # netem: stale, launcher: no file
    rid = recording_id_for("lab", "42")
    out = merge_role_files(tmp_path / "run.rrd", roles, recording_id=rid, remove_parts=True)
    assert not any(p.exists() for p in paths)
    assert (tmp_path / "run.netem.rrd").exists()  # not this run's: neither merged nor removed
    reader = RrdReader(out)
    [entry] = reader.recordings()
    assert entry.recording_id == recording_id_for("lab", "42")
    assert len(reader.blueprints()) == 1  # added by the merge, not per part
    counts = temporal_rows(out)
    assert "/network/m2s/latency_ms" not in counts
    for source in ("master", "slave"):
        for p in entity_paths(source):
            assert counts[f"/{p}"] == n, p
    assert counts["/events/master"] == 1
    assert counts["/events/slave"] == 1  # "slave done" (the rows make no safety events)


def test_merge_without_inputs_fails(tmp_path: Path) -> None:
    from common.errors import TelerehabError

    with pytest.raises(TelerehabError, match="none of"):
        merge_recordings([tmp_path / "a.rrd"], tmp_path / "out.rrd")


def test_columns_from_rows() -> None:
    from common.traces import TraceBuffer
    from telerehab.viz.logger import columns_from_rows

    buf = TraceBuffer(("t_s", "q1_rad"))
    buf.append((0.0, 1.0))
    buf.append((0.001, 2.0))
    cols = columns_from_rows(buf.take_new(), buf.columns)
    assert cols["q1_rad"].tolist() == [1.0, 2.0]
    assert columns_from_rows([], buf.columns)["t_s"].size == 0


def test_blueprint_is_saved_as_rbl(tmp_path: Path) -> None:
    bp = make_blueprint()
    assert bp is not None
    path = save_blueprint(tmp_path / "telerehab.rbl")
    [entry] = RrdReader(path).blueprints()
    assert entry.application_id == APP_ID


# --------------------------------------------------------------------------- signals

CHILD = textwrap.dedent(
    """
    import signal, sys, numpy as np
    from pathlib import Path
    from telerehab.viz.logger import RerunLogger, parse_rerun_spec
    from master_site.core import MASTER_COLUMNS

    rows = 0
    lg = RerunLogger(parse_rerun_spec(sys.argv[1]), role="master", session="s", run_id="sig",
                     wall_clock=False)

    def on_term(signum, frame):
        lg.close()
        print("closed", rows, flush=True)
        sys.exit(0)

    if sys.argv[2] == "term":
        signal.signal(signal.SIGTERM, on_term)
    with lg:
        try:
            k = 0
            while True:
                t = (k * 100 + np.arange(100)) * 1e-3
                cols = {c: np.sin(t) for c in MASTER_COLUMNS}
                cols["t_s"] = t
                lg.log_rows("master", cols)
                rows += 100
                k += 1
                if k == 5:
                    lg.flush()
                    print("ready", flush=True)
        except KeyboardInterrupt:
            print("closed", rows, flush=True)
    """
)


@pytest.mark.parametrize("how", ["term", "int"], ids=["SIGTERM-handler-closes", "ctrl-c"])
def test_signal_leaves_a_complete_readable_file(tmp_path: Path, how: str) -> None:
    target = tmp_path / "sig.rrd"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, f"save={target}", how],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        start_new_session=True,
    )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()  # readiness: the child has logged and flushed 500 rows
        assert line.strip() == "ready", proc.stderr.read() if proc.stderr else line
        proc.send_signal(signal.SIGTERM if how == "term" else signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 0, err
    rows = int(out.split()[-1])
    assert rows >= 500
    path = role_path(target, "master")
    # a footer/manifest is written only by a clean close: LazyStore needs it
    store = RrdReader(path).store()
    assert "/master/position/joint1" in store.summary()
    counts = temporal_rows(path)
    # the signal lands between bytecodes: maybe after a batch was logged, before it was counted
    # and it may interrupt one entity's send: that entity then misses the last batch
    for p in entity_paths("master"):
        assert counts[f"/{p}"] in (rows, rows + 100), p
    done = subprocess.run(
        [*rerun_cli(), "rrd", "verify", str(path)],
        capture_output=True,
        text=True,
        timeout=CLI_TIMEOUT_S,
    )
    assert done.returncode == 0, done.stderr


def test_no_display_reason_names_the_headless_case() -> None:
    from telerehab.viz.spec import no_display_reason

    assert "DISPLAY" in no_display_reason({}, "linux")
    assert no_display_reason({"DISPLAY": ":0"}, "linux") == ""
    assert no_display_reason({"WAYLAND_DISPLAY": "wayland-0"}, "linux") == ""
    assert no_display_reason({}, "darwin") == ""  # macOS and Windows need no $DISPLAY


def test_spawn_without_a_display_saves_the_run_instead(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    from telerehab.viz.spec import rerun_spec_for

    monkeypatch.setattr(sys, "platform", "linux")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    spec = rerun_spec_for("spawn", tmp_path)
    assert spec == RerunSpec(mode="save", path=tmp_path / "run.rrd")
    assert "no viewer can open" in caplog.text and str(tmp_path / "run.rrd") in caplog.text
    monkeypatch.setenv("DISPLAY", ":0")
    assert rerun_spec_for("spawn", tmp_path) == RerunSpec(mode="spawn")


def test_viz_refuses_spawn_without_a_display(monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    from telerehab import cli

    monkeypatch.setattr(sys, "platform", "linux")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert cli.main(["viz", "-e", "tcp/127.0.0.1:1", "--rerun", "spawn"]) == 2
    err = capsys.readouterr().err
    assert "no viewer can open" in err and "save=PATH.rrd" in err
