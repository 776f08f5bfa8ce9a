"""`telerehab sweep --scheduler`: rows on a Dask cluster equal the local runner's, bit for bit.

The in-process LocalCluster tests are quick; the others start `dask scheduler` and
`dask worker` (`python -m dask ...`, Dask's own command line) on loopback or in two network
namespaces, wait for their readiness lines (never a fixed sleep) and end them by process group.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from common.errors import ConfigError, TransportError
from telerehab import sweep_cluster
from telerehab.sweep import parse_sweep, run_sweep
from telerehab.sweep_cluster import ClusterRunner
from tests.support import Process, free_port

# Dask clusters in subprocesses: seconds each (not in the fast subset)
pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[2]
WALL_COLUMNS = ("wall_s",)

SMALL = """
[sweep]
name = "dask"
base = { "run.duration_s" = 1.0, "safety.enabled" = false }
[sweep.grid]
"bilateral.mode" = ["direct", "wave"]
"network.delay_ms" = [0, 20]
[[sweep.runs]]
"bilateral.mode" = "off"
"network.delay_ms" = 20
"network.jitter_ms" = 5
"network.loss_percent" = 10
"""

# rows long enough (2 s simulated, ~0.15 s of work) to catch a worker or the client mid-sweep
LONGER = """
[sweep]
name = "dask-long"
base = { "run.duration_s" = 2.0, "safety.enabled" = false }
[sweep.grid]
"bilateral.mode" = ["direct", "wave"]
"network.delay_ms" = [0, 10, 20, 30, 40, 50]
"""


def _strip(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{k: v for k, v in r.items() if k not in WALL_COLUMNS} for r in rows]


def _csv_rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="", encoding="utf-8") as f:
        return [{k: v for k, v in r.items() if k not in WALL_COLUMNS} for r in csv.DictReader(f)]


def _jsonl_ids(path: Path) -> list[str]:
    return [json.loads(line)["id"] for line in path.read_text().splitlines() if line.strip()]


@pytest.fixture(scope="module")
def local_small(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The local process pool's results of SMALL (the reference)."""
    out = tmp_path_factory.mktemp("local-small")
    run_sweep(parse_sweep(SMALL), out, jobs=2, progress=False)
    return out


@pytest.fixture(scope="module")
def local_longer(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("local-longer")
    run_sweep(parse_sweep(LONGER), out, jobs=2, progress=False)
    return out


@pytest.fixture
def local_cluster() -> Iterator[Any]:
    """Two single-threaded workers in this process, on loopback TCP."""
    from distributed import LocalCluster

    with LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=False,
        protocol="tcp",
        host="127.0.0.1",
        dashboard_address=None,
    ) as cluster:
        yield cluster


def _assert_same_results(local: Path, remote: Path) -> None:
    assert _csv_rows(remote / "results.csv") == _csv_rows(local / "results.csv")
    ids = _jsonl_ids(remote / "rows.jsonl")
    assert len(ids) == len(set(ids)) == len(_jsonl_ids(local / "rows.jsonl"))


# --------------------------------------------------------------------------- in-process


def test_local_cluster_gives_the_local_rows(local_small: Path, local_cluster: Any, tmp_path: Path):
    spec = parse_sweep(SMALL)
    rows = run_sweep(spec, tmp_path, progress=False, scheduler=local_cluster.scheduler_address)
    local = [json.loads(line) for line in (local_small / "rows.jsonl").read_text().splitlines()]
    by_id = {r["id"]: r for r in local}
    assert _strip(rows) == _strip([by_id[c.id] for c in spec.conditions])
    _assert_same_results(local_small, tmp_path)
    # a rerun finds every row done: it neither connects nor writes a row
    before = (tmp_path / "rows.jsonl").read_text()
    run_sweep(spec, tmp_path, progress=False, scheduler="tcp://127.0.0.1:1")
    assert (tmp_path / "rows.jsonl").read_text() == before


def test_a_row_computed_twice_is_recorded_once(
    local_small: Path, local_cluster: Any, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
):
    """Every row submitted twice (as a resubmission would): one line per row all the same."""
    real_run = ClusterRunner.run

    def twice(self: ClusterRunner, base: Any, conds: Any, record: Callable) -> None:
        conds = list(conds)
        real_run(self, base, conds + conds, record)

    monkeypatch.setattr(ClusterRunner, "run", twice)
    run_sweep(
        parse_sweep(SMALL), tmp_path, progress=False, scheduler=local_cluster.scheduler_address
    )
    _assert_same_results(local_small, tmp_path)


def test_waiting_for_rows_does_not_pile_up_tasks(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The client's event loop holds about one waiter per pending row, however long the
    sweep: waiting must not leave a task per pending row behind at every completion or poll
    (a 1000-row sweep would then hold ~10^6 of them and gigabytes)."""
    import asyncio

    from distributed import LocalCluster

    rows = 40
    text = (
        '[sweep]\nbase = { "run.duration_s" = 0.5, "safety.enabled" = false }\n'
        f"[sweep.grid]\nseed = {list(range(rows))}\n"
    )
    counts: list[int] = []
    real_run = ClusterRunner.run

    async def n_tasks() -> int:
        return len(asyncio.all_tasks())

    def counting(self: ClusterRunner, base: Any, conds: Any, record: Callable) -> None:
        def counted(row: dict[str, Any]) -> None:
            counts.append(self.client.sync(n_tasks))
            record(row)

        real_run(self, base, conds, counted)

    monkeypatch.setattr(ClusterRunner, "run", counting)
    monkeypatch.setattr(sweep_cluster, "POLL_S", 0.002)  # poll often: many waits per row
    with LocalCluster(
        n_workers=1,
        threads_per_worker=1,
        processes=False,
        protocol="tcp",
        host="127.0.0.1",
        dashboard_address=None,
    ) as cluster:
        run_sweep(parse_sweep(text), tmp_path, progress=False, scheduler=cluster.scheduler_address)
    assert len(counts) == rows
    # about two per pending row (the row's own waiter and as_completed's), falling to ~none
    assert max(counts) <= 2 * rows + 20, counts
    assert counts[-1] <= 20, counts


def test_unreachable_scheduler_is_a_transport_error(tmp_path: Path) -> None:
    address = f"tcp://127.0.0.1:{free_port()}"
    started = time.monotonic()
    with pytest.raises(TransportError, match="cannot reach the Dask scheduler at tcp://127"):
        run_sweep(
            parse_sweep(SMALL),
            tmp_path,
            progress=False,
            scheduler=address,
            cluster_options={"connect_timeout_s": 1.0},
        )
    assert time.monotonic() - started < 10


def test_a_scheduler_without_workers_is_a_transport_error(tmp_path: Path) -> None:
    from distributed import LocalCluster

    with (
        LocalCluster(
            n_workers=0, processes=False, protocol="tcp", host="127.0.0.1", dashboard_address=None
        ) as cluster,
        pytest.raises(TransportError, match="no Dask worker joined the scheduler"),
    ):
        run_sweep(
            parse_sweep(SMALL),
            tmp_path,
            progress=False,
            scheduler=cluster.scheduler_address,
            cluster_options={"worker_timeout_s": 1.0},
        )


def test_scheduler_refuses_jobs_and_zenoh(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="--scheduler runs the rows in-process"):
        run_sweep(parse_sweep(SMALL), tmp_path, jobs=2, scheduler="tcp://127.0.0.1:1")


# --------------------------------------------------------------------------- dask CLI processes


def dask_proc(name: str, args: list[str], *, cwd: Path | None = None, **kw: Any) -> Process:
    """`python -m dask ROLE ...` (or another module) in its own session, run from the repo."""
    return Process(name, ["-m", *args], cwd=cwd or REPO, **kw)


class DaskCluster:
    """Starts scheduler, workers and sweep clients for one test; ends each by its group."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.all: list[Process] = []
        self.address = ""

    def start(self, name: str, *args: str, **kw: Any) -> Process:
        proc = dask_proc(name, list(args), **kw)
        self.all.append(proc)
        return proc

    def scheduler(self, host: str = "127.0.0.1", prefix: list[str] | None = None) -> str:
        """Start the scheduler on a free port and return its address at once: the workers
        started next import Dask while it does (each ~2 s on a slow VM), and keep trying to
        reach it until it listens; a worker's registration says that it does."""
        port = free_port()  # (free here; in a namespace of its own, any port is)
        self.start(
            "scheduler",
            "dask",
            "scheduler",
            "--host",
            host,
            "--port",
            str(port),
            "--no-dashboard",
            "--dashboard-address",
            f"{host}:0",
            prefix=prefix,
        )
        self.address = f"tcp://{host}:{port}"
        return self.address

    def workers(self, n: int, **kw: Any) -> list[Process]:
        """n workers started at once, returned once each registered."""
        procs = [self.worker(wait=False, **kw) for _ in range(n)]
        for proc in procs:
            proc.wait_for(r"Registered to:")
        return procs

    def worker(self, host: str = "127.0.0.1", *, wait: bool = True, **kw: Any) -> Process:
        """One single-threaded worker process (no nanny: its PID is the worker)."""
        proc = self.start(
            f"worker{len(self.all)}",
            "dask",
            "worker",
            self.address,
            "--host",
            host,
            "--nthreads",
            "1",
            "--no-nanny",
            "--no-dashboard",
            "--local-directory",
            str(self.tmp / "dask-scratch"),
            **kw,
        )
        if wait:
            proc.wait_for(r"Registered to:")
        return proc

    def sweep(self, sweep_file: Path, out: Path, prefix: list[str] | None = None) -> Process:
        return self.start(
            "sweep",
            "telerehab.cli",
            "sweep",
            str(sweep_file),
            "--out",
            str(out),
            "--scheduler",
            self.address,
            "--quiet",
            prefix=prefix,
        )

    def close(self) -> None:
        """SIGTERM the clients and workers, then the scheduler (a worker says goodbye to it)."""
        last = [p for p in self.all if p.name == "scheduler"]
        for group in ([p for p in self.all if p not in last], last):
            for proc in group:
                proc.signal(signal.SIGTERM)
            deadline = time.monotonic() + 10
            for proc in group:
                try:
                    proc.popen.wait(max(0.1, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    proc.kill()


@pytest.fixture
def dask_cli(tmp_path: Path) -> Iterator[DaskCluster]:
    cluster = DaskCluster(tmp_path)
    try:
        yield cluster
    finally:
        cluster.close()


def _write(tmp: Path, text: str, name: str = "sweep.toml") -> Path:
    path = tmp / name
    path.write_text(text)
    return path


@pytest.mark.integration
def test_dask_cli_cluster_gives_the_local_rows(
    local_small: Path, dask_cli: DaskCluster, tmp_path: Path
) -> None:
    dask_cli.scheduler()
    dask_cli.workers(2)
    sweep = dask_cli.sweep(_write(tmp_path, SMALL), tmp_path / "out")
    assert sweep.wait(60) == 0, sweep.output
    _assert_same_results(local_small, tmp_path / "out")


@pytest.mark.integration
def test_unreachable_scheduler_is_one_line(tmp_path: Path) -> None:
    path = _write(tmp_path, SMALL)
    out = subprocess.run(
        [sys.executable, "-m", "telerehab.cli", "sweep", str(path), "--out", str(tmp_path / "o"),
         "--scheduler", f"tcp://127.0.0.1:{free_port()}"],
        capture_output=True, text=True, timeout=60, cwd=REPO,
    )  # fmt: skip
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1, out.stderr
    assert lines[0].startswith(
        "telerehab: error: cannot reach the Dask scheduler at tcp://127.0.0.1"
    )


@pytest.mark.integration
def test_worker_with_other_code_is_refused_before_the_first_row(
    dask_cli: DaskCluster, tmp_path: Path
) -> None:
    """A worker importing a copy of the project with one changed line: one clear error."""
    src = tmp_path / "other"
    for pkg in ("common", "master_site", "slave_site", "netem"):
        shutil.copytree(REPO / pkg, src / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    with (src / "common" / "plant.py").open("a") as f:
        f.write("\n# a different build\n")
    dask_cli.scheduler()
    dask_cli.worker(env={"PYTHONPATH": str(src)}, cwd=src)
    sweep = dask_cli.sweep(_write(tmp_path, SMALL), tmp_path / "out")
    assert sweep.wait(60) == 2, sweep.output
    error = sweep.output.strip().splitlines()[-1]
    assert error.startswith("telerehab: error: Dask worker tcp://127.0.0.1:"), sweep.output
    assert "runs a different telerehab: code " in error
    rows_file = tmp_path / "out" / "rows.jsonl"
    assert not rows_file.exists() or not rows_file.read_text()  # no row ran


@pytest.mark.integration
def test_ctrl_c_keeps_finished_rows_and_a_rerun_resumes(
    local_longer: Path, dask_cli: DaskCluster, tmp_path: Path
) -> None:
    dask_cli.scheduler()
    dask_cli.worker()
    path = _write(tmp_path, LONGER)
    out = tmp_path / "out"
    rows_file = out / "rows.jsonl"
    sweep = dask_cli.sweep(path, out)
    deadline = time.monotonic() + 60
    while not (rows_file.exists() and len(_jsonl_ids(rows_file)) >= 2):
        assert sweep.popen.poll() is None, sweep.output
        assert time.monotonic() < deadline, sweep.output
        time.sleep(0.01)
    sweep.popen.send_signal(signal.SIGINT)
    assert sweep.wait(30) == 130, sweep.output
    assert sweep.output.strip().splitlines() == [
        f"telerehab: sweep interrupted; finished runs kept in {out}/ (run again to resume)"
    ]
    kept = _jsonl_ids(rows_file)
    assert 2 <= len(kept) < 12 and len(set(kept)) == len(kept)
    again = dask_cli.sweep(path, out)
    assert again.wait(60) == 0, again.output
    assert _jsonl_ids(rows_file)[: len(kept)] == kept
    _assert_same_results(local_longer, out)


@pytest.mark.integration
def test_scheduler_lost_mid_sweep_is_one_line_and_keeps_rows(
    local_longer: Path, dask_cli: DaskCluster, tmp_path: Path
) -> None:
    dask_cli.scheduler()
    dask_cli.worker()
    out = tmp_path / "out"
    sweep = dask_cli.sweep(_write(tmp_path, LONGER), out)
    deadline = time.monotonic() + 60
    while not ((out / "rows.jsonl").exists() and _jsonl_ids(out / "rows.jsonl")):
        assert sweep.popen.poll() is None and time.monotonic() < deadline, sweep.output
        time.sleep(0.01)
    dask_cli.all[0].kill()  # the scheduler
    assert sweep.wait(60) == 2, sweep.output
    lines = sweep.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(
        "telerehab: error: lost the Dask scheduler at tcp://127.0.0.1:"
    ), sweep.output
    kept = _jsonl_ids(out / "rows.jsonl")
    assert 1 <= len(kept) < 12 and len(set(kept)) == len(kept)


@pytest.mark.integration
def test_every_worker_gone_is_one_error_after_the_wait(
    dask_cli: DaskCluster, tmp_path: Path
) -> None:
    address = dask_cli.scheduler()
    worker = dask_cli.worker()
    out = tmp_path / "out"
    result: dict[str, Any] = {}

    def sweep() -> None:
        try:
            run_sweep(
                parse_sweep(LONGER),
                out,
                progress=False,
                scheduler=address,
                cluster_options={"worker_timeout_s": 2.0},
            )
        except BaseException as exc:
            result["error"] = exc

    runner = threading.Thread(target=sweep, daemon=True)
    runner.start()
    deadline = time.monotonic() + 60
    while not ((out / "rows.jsonl").exists() and _jsonl_ids(out / "rows.jsonl")):
        assert runner.is_alive() and time.monotonic() < deadline, result
        time.sleep(0.01)
    worker.kill()
    runner.join(30)
    assert not runner.is_alive()
    error = result.get("error")
    assert isinstance(error, TransportError), error
    assert str(error).startswith(f"no Dask worker at {address} for 2 s")
    kept = _jsonl_ids(out / "rows.jsonl")
    assert 1 <= len(kept) < 12 and len(set(kept)) == len(kept)


@pytest.mark.integration
@pytest.mark.slow
def test_worker_killed_mid_row_every_row_exactly_once(
    local_longer: Path, dask_cli: DaskCluster, tmp_path: Path
) -> None:
    """SIGKILL a worker while it runs a row: the row runs again on the other worker."""
    from distributed import Client

    address = dask_cli.scheduler()
    workers = dask_cli.workers(2)
    out = tmp_path / "out"
    result: dict[str, Any] = {}

    def sweep() -> None:
        try:
            result["rows"] = run_sweep(parse_sweep(LONGER), out, progress=False, scheduler=address)
        except BaseException as exc:  # reported by the assertion below
            result["error"] = exc

    with Client(address, timeout=10, set_as_default=False) as client:
        pids = client.run(os.getpid)
        victim = workers[0]
        victim_addr = next(a for a, pid in pids.items() if pid == victim.popen.pid)
        runner = threading.Thread(target=sweep, daemon=True)
        runner.start()
        deadline = time.monotonic() + 60
        while True:
            busy = client.processing([victim_addr]).get(victim_addr, [])
            done = _jsonl_ids(out / "rows.jsonl") if (out / "rows.jsonl").exists() else []
            if busy and done:
                break
            assert runner.is_alive() and time.monotonic() < deadline, result
            time.sleep(0.005)
        victim.signal(signal.SIGKILL)
        victim.popen.wait(10)
        runner.join(90)
        assert not runner.is_alive(), "the sweep did not finish after the worker died"
        assert "error" not in result, result.get("error")
        assert victim_addr not in client.nthreads() and len(client.nthreads()) == 1
    ids = _jsonl_ids(out / "rows.jsonl")
    assert len(ids) == len(set(ids)) == 12
    # the rows the victim held when it died were finished elsewhere
    lost = {key.split("-")[2] for key in busy}
    assert lost and lost <= set(ids)
    _assert_same_results(local_longer, out)


@pytest.mark.integration
@pytest.mark.netns
def test_two_hosts_worker_in_another_namespace(
    local_small: Path,
    two_hosts: tuple[str, str, str, str],
    dask_cli: DaskCluster,
    tmp_path: Path,
) -> None:
    """Host A (a namespace) runs the scheduler and the sweep client, host B the only worker:
    every row crosses the veth link, and the rows equal the local runner's."""
    ns_a, ip_a, ns_b, ip_b = two_hosts
    in_a, in_b = ["ip", "netns", "exec", ns_a], ["ip", "netns", "exec", ns_b]
    address = dask_cli.scheduler(ip_a, prefix=in_a)
    assert address.startswith(f"tcp://{ip_a}:")
    worker = dask_cli.worker(ip_b, prefix=in_b)
    assert f"tcp://{ip_b}:" in worker.wait_for(r"Start worker at:\s+(\S+)").group(1)
    sweep = dask_cli.sweep(_write(tmp_path, SMALL), tmp_path / "out", prefix=in_a)
    assert sweep.wait(90) == 0, sweep.output
    _assert_same_results(local_small, tmp_path / "out")
