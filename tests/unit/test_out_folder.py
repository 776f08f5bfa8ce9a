"""A run into a used --out folder: what an earlier run wrote goes, nothing else does."""

from __future__ import annotations

from pathlib import Path

from telerehab.launcher import clear_outputs
from telerehab.reproduce import reproduce
from telerehab_runtime.files import load_config

# what an earlier distributed run, joint-space slave, leaves in its folder
EARLIER = [
    "master/master.parquet",
    "slave/slave.json",
    "netem/netem.json",
    "viz/viz.json",
    "master.log",
    "netem.log",
    "run.slave.rrd",
    "run.rbl",
    "figures/fig12_joint_slave_tracking.png",
]
MINE = ["notes.txt", "analysis/plot.py"]


def used_folder(root: Path) -> Path:
    for name in [*EARLIER, *MINE]:
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_text("old")
    return root


def test_clear_outputs_removes_only_what_a_run_writes(tmp_path: Path) -> None:
    out = used_folder(tmp_path / "out")
    clear_outputs(out)
    left = sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file())
    assert left == sorted(MINE)


def test_an_in_process_reproduce_leaves_no_earlier_run_beside_its_own(tmp_path: Path) -> None:
    out = used_folder(tmp_path / "out")
    cfg = load_config(None, ["run.duration_s=0.2"])
    reproduce(cfg, out, transport="inproc", figures=False, ablation=False, rerun="off")
    left = sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file())
    assert left == sorted([*MINE, "config.toml", "metrics.json", "traces.parquet"])
