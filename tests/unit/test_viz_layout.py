"""The viewer layout of each kind of run, read back from the saved recordings (issue 14):
which entities each kind writes, that every panel of its blueprint has data, colours, fixed
ranges, the arm view, and one event per safety transition. No viewer is ever started."""

from __future__ import annotations

import collections
import dataclasses
import itertools
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rerun.chunk import RrdReader

from common.metrics import channel_energy
from master_site.core import MASTER_COLUMNS
from slave_site.core import SLAVE_COLUMNS
from telerehab.engine import RunResult, run_inproc
from telerehab.reproduce import save_inproc_recording
from telerehab.viz.logger import (
    COUPLING_ENTITIES,
    ChannelEnergyMeter,
    RerunLogger,
    RunKind,
    blueprint_tabs,
    channel_energy_columns,
    entity_paths,
    infer_run_kind,
    latency_range_for,
    make_blueprint,
    merge_role_files,
    network_series,
    parse_rerun_spec,
    save_blueprint,
    series_for,
)
from telerehab_runtime.files import load_config

# --------------------------------------------------------------------------- reading back


def chunks(path: Path, store: Any = None) -> list[Any]:
    return list(RrdReader(path).stream(store=store))


def temporal_rows(path: Path) -> collections.Counter[str]:
    counts: collections.Counter[str] = collections.Counter()
    for c in chunks(path):
        if not c.is_static:
            counts[c.entity_path.lstrip("/")] += c.num_rows
    return counts


def all_entities(path: Path) -> set[str]:
    return {c.entity_path.lstrip("/") for c in chunks(path)}


def column(path: Path, entity: str, component: str) -> list[Any]:
    """Every value of one component of one entity, in time order (static rows first)."""
    rows: list[tuple[int, Any]] = []
    for c in chunks(path):
        if c.entity_path.lstrip("/") != entity:
            continue
        batch = c.to_record_batch()
        if component not in batch.schema.names:
            continue
        times = (
            batch.column("sim_time").cast("int64").to_pylist()
            if "sim_time" in batch.schema.names
            else [-1] * batch.num_rows
        )
        rows += zip(times, batch.column(component).to_pylist(), strict=True)
    return [v for _, v in sorted(rows, key=lambda r: r[0])]


def timed(path: Path, entity: str, component: str) -> list[tuple[float, Any]]:
    out: list[tuple[float, Any]] = []
    for c in chunks(path):
        if c.entity_path.lstrip("/") != entity or c.is_static:
            continue
        batch = c.to_record_batch()
        times = batch.column("sim_time").cast("int64").to_pylist()
        out += [(t * 1e-9, v) for t, v in zip(times, batch.column(component).to_pylist(),
                                                 strict=True)]  # fmt: skip
    return sorted(out, key=lambda r: r[0])


@dataclasses.dataclass
class View:
    name: str
    kind: str
    origin: str
    queries: list[str]
    props: dict[str, Any]


def blueprint_of(path: Path) -> tuple[dict[str, View], dict[str, str]]:
    """The views (name, class, origin, content queries, properties) and the container names
    of the one blueprint in an .rrd or .rbl file."""
    reader = RrdReader(path)
    [store] = reader.blueprints()
    fields: dict[str, dict[str, Any]] = collections.defaultdict(dict)
    for c in reader.stream(store=store):
        batch = c.to_record_batch()
        for name in batch.schema.names:
            if name.startswith("rerun.controls") or name in c.timeline_names:
                continue
            fields[c.entity_path][name] = batch.column(name).to_pylist()[-1]
    views: dict[str, View] = {}
    containers: dict[str, str] = {}
    for ent, f in fields.items():
        parts = ent.strip("/").split("/")
        if parts[0] == "view" and len(parts) == 2:
            views[parts[1]] = View(
                name=(f.get("ViewBlueprint:display_name") or [""])[0],
                kind=f["ViewBlueprint:class_identifier"][0],
                origin=f["ViewBlueprint:space_origin"][0],
                queries=[],
                props={},
            )
        elif parts[0] == "container" and len(parts) == 2:
            containers[parts[1]] = (f.get("ContainerBlueprint:display_name") or [""])[0]
    for ent, f in fields.items():
        parts = ent.strip("/").split("/")
        if parts[0] == "view" and len(parts) >= 3 and parts[1] in views:
            view = views[parts[1]]
            if parts[2] == "ViewContents" and len(parts) == 3:
                view.queries = f.get("ViewContents:query") or []
            else:
                view.props.update(f)
    return views, containers


def view_entities(view: View) -> list[tuple[str, bool]]:
    """(entity path, with its children) of each `+` query; the origin when there is none."""
    out = []
    for q in view.queries:
        if not q.startswith("+ "):
            continue
        path = q[2:].strip()
        path = path.replace("$origin", view.origin.rstrip("/"))
        out.append((path.removesuffix("/**").lstrip("/"), path.endswith("/**")))
    return out or [(view.origin.lstrip("/"), True)]


def assert_every_view_has_data(rrd: Path) -> dict[str, View]:
    views, _ = blueprint_of(rrd)
    have = all_entities(rrd)
    for view in views.values():
        for path, subtree in view_entities(view):
            found = path in have or (subtree and any(e.startswith(path + "/") for e in have))
            assert found, f"view {view.name!r} shows {path!r}, which the recording lacks"
    return views


# --------------------------------------------------------------------------- runs


def inproc(tmp: Path, *overrides: str) -> tuple[RunResult, Path]:
    cfg = load_config(None, ["run.duration_s=1.0", *overrides])
    result = run_inproc(cfg)
    path = save_inproc_recording(result, tmp, "save")
    assert path is not None
    return result, path


@pytest.fixture(scope="module")
def one_way(tmp_path_factory: pytest.TempPathFactory) -> tuple[RunResult, Path]:
    return inproc(tmp_path_factory.mktemp("one_way"))


@pytest.fixture(scope="module")
def bilateral(tmp_path_factory: pytest.TempPathFactory) -> tuple[RunResult, Path]:
    return inproc(
        tmp_path_factory.mktemp("wave"),
        "bilateral.mode=wave", "network.m2s=delay 20ms", "network.s2m=delay 20ms",
    )  # fmt: skip


def test_one_way_in_process_has_no_coupling_and_no_network(one_way) -> None:
    result, rrd = one_way
    counts = temporal_rows(rrd)
    n = result.cfg.run.n_ticks
    for source in ("master", "slave"):
        for p in entity_paths(source):
            assert counts[p] == n, p
    have = all_entities(rrd)
    assert not have & set(COUPLING_ENTITIES)
    assert not any(e.startswith("network/") for e in have)  # in process: no relay, no netem
    views = assert_every_view_has_data(rrd)
    names = " ".join(v.name for v in views.values())
    assert "Network" not in names and "latency" not in names
    _, containers = blueprint_of(rrd)
    assert "Network" not in containers.values()
    assert not any(c.startswith("Coupling") for c in containers.values())
    # the .rbl next to it is the same layout
    rbl_views, _ = blueprint_of(rrd.with_suffix(".rbl"))
    assert sorted(v.name for v in rbl_views.values()) == sorted(v.name for v in views.values())
    assert infer_run_kind([rrd]) == RunKind.from_config(result.cfg, network=False, live=False)


def test_bilateral_with_delay_writes_the_coupling(bilateral) -> None:
    result, rrd = bilateral
    n = result.cfg.run.n_ticks
    counts = temporal_rows(rrd)
    for p in COUPLING_ENTITIES:
        assert counts[p] == n, p
    kind = infer_run_kind([rrd])
    assert kind.bilateral == "wave" and kind.impaired and not kind.network
    # E(t) is the number the metrics compute from the two traces
    m, s = result.master.trace.columns_dict(), result.slave.trace.columns_dict()
    energy = np.array(column(rrd, "link/channel_energy", "Scalars:scalars")).ravel()
    np.testing.assert_allclose(energy, channel_energy(m, s, result.cfg.run.dt_s))
    # q_d is q_d + q_a here, and the legend says so
    [names] = column(rrd, "master/position/joint1", "SeriesLines:names")
    assert "q_a" in names[0]
    views = assert_every_view_has_data(rrd)
    _, containers = blueprint_of(rrd)
    assert "Coupling (wave)" in containers.values() and "Network" in containers.values()
    names = {v.name for v in views.values()}
    assert not any("(relay)" in name for name in names)  # in process: no relay panels
    assert any("energy" in name.lower() for name in names)
    settings = column(rrd, "network/settings", "TextDocument:text")
    assert "delay 20ms" in settings[-1][0]


@pytest.mark.parametrize("run", ["one_way", "bilateral"])
def test_one_event_per_safety_transition_and_a_final_stopped(run, request) -> None:
    result, rrd = request.getfixturevalue(run)
    transitions = result.slave.supervisor.transitions
    assert transitions[-1].after == "STOPPED"
    events = timed(rrd, "events/slave", "TextLog:text")
    assert len(events) == len(transitions)
    for (t, text), tr in zip(events, transitions, strict=True):
        assert t == pytest.approx(tr.t_s)
        assert f"{tr.before} → {tr.after}" in text[0]
    lane = timed(rrd, "slave/safety/state", "StateChange:state")
    assert lane[-1][1] == ["STOPPED"]
    # held a while after the end of the run, so that the lane shows it
    assert lane[-1][0] > result.cfg.run.duration_s
    assert lane[0][1] == ["RUN"] or lane[0][1] == ["DEGRADED"]


def test_a_merged_distributed_run_gets_the_layout_of_its_kind(tmp_path: Path) -> None:
    kind = RunKind(bilateral="direct", network=True, live=False, latency_range_ms=100.0)
    spec = parse_rerun_spec(f"save={tmp_path / 'run.rrd'}")
    n = 200
    t = np.arange(n) * 1e-3
    for role, names in (("master", MASTER_COLUMNS), ("slave", SLAVE_COLUMNS)):
        with RerunLogger(spec, role=role, session="lab", run_id="7", wall_clock=False,
                         kind=kind) as lg:  # fmt: skip
            cols = {c: np.sin(t + i) for i, c in enumerate(names)}
            cols["t_s"] = t
            if role == "slave":
                cols["safety"] = np.zeros(n)
                lg.log_safety_transition(0.2, "RUN", "STOPPED", "end of run", gap_s=0.0)
            lg.log_rows(role, cols)
    with RerunLogger(spec, role="netem", session="lab", run_id="7", wall_clock=False) as lg:
        lg.log_network("m2s", t[::100], np.full(2, 50.0), np.arange(2), np.zeros(2), np.ones(2))
        lg.log_network("s2m", t[::100], np.full(2, 50.0), np.arange(2), np.zeros(2), np.ones(2))
        for d in ("m2s", "s2m"):
            lg.log_netem_settings(d, "delay 50ms", sim_time_s=0.0)
    with RerunLogger(spec, role="bridge", session="lab", run_id="7", wall_clock=False,
                     kind=kind) as lg:  # fmt: skip
        lg.log_rows("link", {"t_s": t, "channel_energy_J": np.linspace(0, 1, n)})
    out = merge_role_files(tmp_path / "run.rrd", ["master", "slave", "netem", "bridge"],
                           remove_parts=True)  # fmt: skip
    assert infer_run_kind([out]) == kind
    views = assert_every_view_has_data(out)
    names = {v.name for v in views.values()}
    assert any("(relay)" in name for name in names)
    _, containers = blueprint_of(out)
    assert {"Coupling (direct)", "Network", "Overview"} <= set(containers.values())


def test_a_merge_without_run_kind_infers_it_from_the_entities(tmp_path: Path) -> None:
    spec = parse_rerun_spec(f"save={tmp_path / 'run.rrd'}")
    with RerunLogger(spec, role="netem", session="s", run_id="r", wall_clock=True) as lg:
        lg.log_network("m2s", [0.0, 0.1], [1.0, 1.0], [1, 2], [0, 0], [0, 0], wall_ns=[1, 2])
    with RerunLogger(spec, role="slave", session="s", run_id="r", wall_clock=True) as lg:
        lg.log_rows("slave", {"t_s": np.arange(3) * 1e-3, "safety": np.zeros(3)})
    out = merge_role_files(tmp_path / "run.rrd", ["netem", "slave"])
    kind = infer_run_kind([out])
    assert kind.network and kind.live and not kind.coupled


# --------------------------------------------------------------------------- events


def slave_logger(tmp_path: Path, **kw: Any) -> RerunLogger:
    return RerunLogger(parse_rerun_spec(f"save={tmp_path / 'e.rrd'}"), role="slave",
                       session="s", run_id="r", wall_clock=False, **kw)  # fmt: skip


def safety_rows() -> dict[str, np.ndarray]:
    t = np.arange(500) * 1e-3
    return {"t_s": t, "safety": np.where((t >= 0.25) & (t < 0.35), 2.0, 0.0)}


def test_rows_draw_the_lane_and_the_transitions_make_the_events(tmp_path: Path) -> None:
    with slave_logger(tmp_path) as lg:
        lg.log_rows("slave", safety_rows(), defer=True)
        lg.log_safety_transition(0.25, "RUN", "HOLD", "watchdog", gap_s=0.023)
        lg.log_safety_transition(0.35, "HOLD", "RUN", "resume", gap_s=0.001)
        lg.log_safety_transition(0.5, "RUN", "STOPPED", "end of run", gap_s=0.0)
        path = lg.path
    events = timed(path, "events/slave", "TextLog:text")
    levels = [v for _, v in timed(path, "events/slave", "TextLog:level")]
    assert [t for t, _ in events] == pytest.approx([0.25, 0.35, 0.5])
    assert (
        "RUN → HOLD (link lost: no fresh data from the therapist's side for 23 ms)"
        in (events[0][1][0])
    )
    assert levels == [["WARN"], ["INFO"], ["INFO"]]
    lane = timed(path, "slave/safety/state", "StateChange:state")
    # from the rows: RUN at 0, HOLD, RUN; then STOPPED at the end, held a little longer
    assert [s for _, s in lane] == [["RUN"], ["HOLD"], ["RUN"], ["STOPPED"], ["STOPPED"]]
    assert lane[3][0] == pytest.approx(0.5) and lane[4][0] > 0.5


def test_events_from_rows_for_a_caller_without_the_transitions(tmp_path: Path) -> None:
    with slave_logger(tmp_path, safety_events_from_rows=True) as lg:
        rows = safety_rows()
        for i in range(0, 500, 100):  # in batches: the first state is not an event
            lg.log_rows("slave", {k: v[i : i + 100] for k, v in rows.items()})
        path = lg.path
    events = timed(path, "events/slave", "TextLog:text")
    assert [e[0] for e in events] == pytest.approx([0.25, 0.35])
    assert "RUN → HOLD" in events[0][1][0] and "HOLD → RUN" in events[1][1][0]


# --------------------------------------------------------------------------- what is drawn


def styles_of(path: str, kind: RunKind) -> list[tuple[tuple[int, int, int], float]]:
    for source in ("master", "slave", "link"):
        for s in series_for(source, kind):
            if s.path == path:
                return list(s.styles)
    for d in ("m2s", "s2m"):
        for s in network_series(d):
            if s.path == path:
                return list(s.styles)
    return []


KINDS = [
    RunKind(),
    RunKind(bilateral="wave", impaired=True),
    RunKind(bilateral="direct", network=True, live=True),
]


@pytest.mark.parametrize("kind", KINDS, ids=["one-way", "wave-inproc", "direct-live-relay"])
def test_every_line_of_a_panel_can_be_told_apart(kind: RunKind, tmp_path: Path) -> None:
    """Within a plot, no two visible series share colour and width."""
    views, _ = blueprint_of(save_blueprint(tmp_path / "k.rbl", kind))
    entities = {s.path for src in ("master", "slave", "link") for s in series_for(src, kind)}
    entities |= {s.path for d in ("m2s", "s2m") for s in network_series(d)}
    for view in views.values():
        if view.kind != "TimeSeries":
            continue
        styles = []
        for path, subtree in view_entities(view):
            for e in sorted(entities):
                if e == path or (subtree and e.startswith(path + "/")):
                    styles += styles_of(e, kind)
        assert len(styles) == len(set(styles)), (view.name, styles)


def test_hues_are_per_joint_axis_and_direction_across_tabs() -> None:
    from telerehab.viz.logger import AXIS_COLORS, DIRECTION_COLORS, JOINT_COLORS, act, alt, ref

    kind = RunKind(bilateral="wave")
    family = {
        **{f"joint{j}": {ref(c)[0], act(c)[0], alt(c)[0]} for j, c in JOINT_COLORS.items()},
        **{f"/{a}": {ref(c)[0], act(c)[0], alt(c)[0]} for a, c in AXIS_COLORS.items()},
    }
    for source in ("master", "slave"):
        for s in series_for(source, kind):
            for key, colours in family.items():
                if s.path.endswith(key):
                    assert set(s.colors) <= colours, (s.path, s.colors)
    assert len({*JOINT_COLORS.values(), *AXIS_COLORS.values(), *DIRECTION_COLORS.values()}) == 6
    age = {s.path: s.colors[0] for s in series_for("slave") + series_for("master")}
    assert age["slave/master_age_ms"] == DIRECTION_COLORS["m2s"]
    assert age["master/feedback/age_ms"] == DIRECTION_COLORS["s2m"]


def test_fixed_ranges_and_views_past_the_start_up(tmp_path: Path) -> None:
    kind = RunKind(network=True, latency_range_ms=100.0, watchdog_ms=20.0)
    views, _ = blueprint_of(save_blueprint(tmp_path / "r.rbl", kind))

    def y_range(fragment: str) -> list[float]:
        """The y range of the views whose title has `fragment` (all the same)."""
        ranges = [v.props["ScalarAxis:range"][0] for v in views.values() if fragment in v.name]
        assert ranges and all(r == ranges[0] for r in ranges), (fragment, ranges)
        return ranges[0]

    assert y_range("safety level") == pytest.approx([-0.2, 3.2])
    # from 0 (a little below) to the watchdog's or the latency's bound (a little above)
    assert y_range("(watchdog 20 ms)") == pytest.approx([-3.0, 63.0])
    assert y_range("(relay): one-way latency") == pytest.approx([-5.0, 105.0])
    assert y_range("age of the data") == pytest.approx([-5.0, 105.0])
    steady = [v for v in views.values() if "after the start-up" in v.name]
    assert len(steady) == 6  # Fig 6: e and ė; Fig 7 and Fig 11: per joint
    steady += [v for v in views.values() if "tracking error" in v.name]  # the overview's
    assert len(steady) == 8
    for v in steady:
        [r] = v.props["VisibleTimeRanges:ranges"]
        assert r["range"]["start"] == 1_000_000_000
    live = RunKind(live=True)
    views, _ = blueprint_of(save_blueprint(tmp_path / "l.rbl", live))
    recent = [v for v in views.values() if v.props.get("VisibleTimeRanges:ranges")
              and "tracking error" in v.name]  # fmt: skip
    assert recent  # the live overview follows the newest 10 s


def test_ages_and_latencies_are_logged_without_float_noise(tmp_path: Path) -> None:
    spec = parse_rerun_spec(f"save={tmp_path / 'n.rrd'}")
    t = np.arange(4) * 1e-3
    noisy = np.array([49.9999999999998, 50.0000000000002, 50.0, 49.99999999999])
    with RerunLogger(spec, role="x", session="s", run_id="r", wall_clock=False) as lg:
        lg.log_rows("slave", {"t_s": t, "master_age_ms": noisy, "link_gap_ms": noisy})
        lg.log_rows("master", {"t_s": t, "fb_age_ms": noisy})
        lg.log_network("m2s", t, noisy, t, t, t)
        path = lg.path
    for entity in ("slave/master_age_ms", "slave/link_gap_ms", "master/feedback/age_ms",
                   "network/m2s/latency_ms"):  # fmt: skip
        values = np.array(column(path, entity, "Scalars:scalars")).ravel()
        assert np.all(values == 50.0), entity


def test_the_arm_view_says_what_is_what(bilateral) -> None:
    result, rrd = bilateral
    have = all_entities(rrd)
    for e in ("arm/master/title", "arm/slave/title", "arm/master/legend", "arm/slave/legend",
              "arm/scale", "arm/slave/patient_rest", "arm/master/felt_force",
              "arm/slave/give"):  # fmt: skip
        assert e in have, e
    # the patient's robot stands beside the therapist's, not on the same shoulder
    [[translation]] = column(rrd, "arm/slave", "Transform3D:translation")
    assert translation[0] > 2.0
    # the force arrow carries its value: "f_e 12.3 N", the magnitude at that pose
    fe = np.hypot(*(result.slave.trace.columns_dict()[c] for c in ("fe_x_N", "fe_y_N")))
    labels = timed(rrd, "arm/slave/force", "Arrows2D:labels")
    assert len(labels) == 30  # one pose per 1/30 s
    for t, [text] in labels[::7]:
        what, value, unit = text.split()
        assert (what, unit) == ("f_e", "N")
        assert float(value) == pytest.approx(fe[round(t / result.cfg.run.dt_s)], abs=0.051)
    felt = timed(rrd, "arm/master/felt_force", "Arrows2D:labels")
    assert len(felt) == 30 and felt[-1][1][0].startswith("f_r ")
    [legend] = column(rrd, "arm/slave/legend", "Points2D:labels")
    assert any("rest point" in text for text in legend)
    assert any("x_M" in text for text in legend) and any("x_m" in text for text in legend)
    [scale] = column(rrd, "arm/scale", "LineStrips2D:labels")
    assert "1 m" in scale[0]
    # everything (rest point, legend, titles) lies inside the view's bounds
    views, _ = blueprint_of(rrd)
    [arms] = [v for v in views.values() if v.kind == "2D"]
    [bounds] = arms.props["VisualBounds2D:range"]
    x0, x1 = bounds["x_range"]
    y0, y1 = bounds["y_range"]
    for e in ("arm/master/legend", "arm/slave/legend", "arm/master/title", "arm/slave/title",
              "arm/slave/patient_rest"):  # fmt: skip
        offset = translation[0] if e.startswith("arm/slave") else 0.0
        for x, y in column(rrd, e, "Points2D:positions")[-1]:
            assert x0 < x + offset < x1 and y0 < y < y1, (e, x, y)


# --------------------------------------------------------------------------- helpers


def _energy_rows(seed: int, n: int) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """n ticks of random master and slave columns, as ChannelEnergyMeter reads them."""
    rng = np.random.default_rng(seed)
    m = {c: rng.normal(size=n) for c in ("fr_x_N", "fr_y_N", "dx_mps", "dy_mps")}
    s = {c: rng.normal(size=n) for c in ("fe_x_N", "fe_y_N", "dxcmd_x_mps", "dxcmd_y_mps")}
    m["t_s"] = s["t_s"] = np.arange(n) * 1e-3
    return m, s


def test_channel_energy_meter_pairs_batches_of_either_side() -> None:
    m, s = _energy_rows(3, 1000)
    whole = channel_energy(m, s, 1e-3)
    np.testing.assert_allclose(channel_energy_columns(m, s, 1e-3)["channel_energy_J"], whole)
    meter = ChannelEnergyMeter(1e-3)
    got = []
    cuts_m, cuts_s = [0, 120, 500, 1000], [0, 333, 340, 1000]
    for (a, b), (c, d) in zip(itertools.pairwise(cuts_m), itertools.pairwise(cuts_s), strict=True):
        out = meter.update({k: v[a:b] for k, v in m.items()},
                           {f"slave.{k}": v[c:d] for k, v in s.items()})  # fmt: skip
        got.append(out["channel_energy_J"])
    np.testing.assert_allclose(np.concatenate(got), whole, rtol=1e-9, atol=1e-12)


def test_channel_energy_meter_stays_in_step_when_a_batch_is_lost() -> None:
    n = 300
    m, s = _energy_rows(4, n)
    meter = ChannelEnergyMeter(1e-3)
    lost_m, lost_s = range(100, 110), range(200, 210)  # one batch of each side never comes
    got = []
    for a in range(0, n, 10):
        rows = slice(a, a + 10)
        out = meter.update(
            None if a in lost_m else {k: v[rows] for k, v in m.items()},
            None if a in lost_s else {k: v[rows] for k, v in s.items()},
        )
        got.append(out)
    t = np.concatenate([o["t_s"] for o in got])
    keep = np.ones(n, dtype=bool)
    keep[100:110] = keep[200:210] = False
    np.testing.assert_array_equal(t, m["t_s"][keep])  # each tick once, in order
    want = channel_energy({k: v[keep] for k, v in m.items()}, {k: v[keep] for k, v in s.items()},
                          1e-3)  # fmt: skip
    np.testing.assert_allclose(np.concatenate([o["channel_energy_J"] for o in got]), want)
    assert meter.unpaired == 20
    # a side that runs ahead is held until the other side comes
    ahead = ChannelEnergyMeter(1e-3)
    assert not len(ahead.update({k: v[:50] for k, v in m.items()}, None)["t_s"])
    assert len(ahead.update(None, {k: v[:20] for k, v in s.items()})["t_s"]) == 20
    assert len(ahead.update(None, {k: v[20:60] for k, v in s.items()})["t_s"]) == 30
    assert ahead.unpaired == 0


def test_latency_range_is_a_round_number_above_the_delay() -> None:
    assert latency_range_for(0.0) == 10.0
    assert latency_range_for(30.0) == 50.0
    assert latency_range_for(50.0) == 100.0
    assert latency_range_for(150.0) == 500.0
    cfg = load_config(None, ["network.m2s=delay 50ms 10ms", "bilateral.mode=direct"])
    kind = RunKind.from_config(cfg, network=True, live=True)
    assert kind.latency_range_ms == 200.0 and kind.impaired and kind.bilateral == "direct"


def test_tabs_follow_the_kind_and_the_active_tab_can_be_chosen(tmp_path: Path) -> None:
    assert blueprint_tabs()[0] == "Overview"
    assert "Network" not in blueprint_tabs() and "Coupling (wave)" not in blueprint_tabs()
    assert "Coupling (wave)" in blueprint_tabs(RunKind(bilateral="wave"))
    assert "Network" in blueprint_tabs(RunKind(network=True))
    assert all(name.startswith(("Overview", "Fig", "Patient")) for name in blueprint_tabs())
    make_blueprint(RunKind(bilateral="wave"), active="Coupling")
    with pytest.raises(ValueError, match="no tab"):
        make_blueprint(RunKind(), active="Coupling")
    with pytest.raises(Exception, match="bilateral"):
        RunKind(bilateral="sideways")
