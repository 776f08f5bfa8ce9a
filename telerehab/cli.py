"""The `telerehab` command line: reproduce, run, config, netem, keygen."""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NoReturn

from common.errors import ConfigError, Interrupted, TelerehabError, TransportError
from telerehab_runtime.options import (
    DEFAULT_RT_PRIORITY,
    ENV_KEY,
    add_config_args,
    add_session_args,
    add_set_arg,
    resolve_config,
    rt_priority_arg,
    with_netem_args,
)
from telerehab_runtime.realtime import one_blas_thread

log = logging.getLogger("telerehab")
# when this command started (its imports included): `telerehab run` reports tick 0 from here
STARTED_MONO_NS = time.monotonic_ns()


def _cmd_config_show(args: argparse.Namespace) -> int:
    from common.config import config_to_dict, config_to_toml
    from telerehab_runtime.files import load_config

    cfg = load_config(args.file, args.overrides)
    if args.json:
        print(json.dumps(config_to_dict(cfg), indent=2))
    else:
        print(config_to_toml(cfg), end="")
    return 0


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from telerehab.reproduce import failed_checks, reproduce

    cfg = resolve_config(args)
    metrics = reproduce(
        cfg,
        Path(args.out),
        transport=args.transport,
        figures=not args.no_figures,
        ablation=not args.no_ablation,
        session=args.session,
        key_file=args.key_file,
        rerun=args.rerun,
    )
    return 1 if failed_checks(metrics) else 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    from telerehab.sweep import conditions_table, parse_sweep, run_sweep

    path = Path(args.file)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read sweep file '{path}': {exc.strerror}") from exc
    spec = parse_sweep(text, str(path), args.config)
    if args.dry_run:
        for row in conditions_table(spec.conditions):
            print(json.dumps(row))
        return 0
    out = Path(args.out)
    try:
        rows = run_sweep(
            spec,
            out,
            transport=args.transport,
            jobs=args.jobs,
            progress=not args.quiet,
            scheduler=args.scheduler,
        )
    except KeyboardInterrupt:
        print(f"telerehab: sweep interrupted; finished runs kept in {out}/ (run again to resume)",
              file=sys.stderr)  # fmt: skip
        return 130
    print(f"{len(rows)} runs; results in {out}/: results.csv, results.parquet, summary.md, plots/")
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from common.protocol import DIRECTIONS
    from telerehab.launcher import LaunchOptions, check_options, launch_run

    cfg = with_netem_args(resolve_config(args), args)
    opts = LaunchOptions(
        out_dir=Path(args.out),
        session=args.session,
        clock=args.clock,
        direct=args.direct,
        key_file=args.key_file,
        show_status=not args.quiet,
        figures=not args.no_figures,
        rerun=args.rerun,
        listen=args.listen,
        announce=True,
        rt_priority=args.rt_priority,
    )
    if args.direct and not (cfg.network.m2s.is_perfect and cfg.network.s2m.is_perfect):
        raise ConfigError("--direct runs without the relay: drop --m2s/--s2m (or network.*)")
    if args.rerun != "save":  # a typo is refused before anything is printed or started
        from telerehab.viz.spec import parse_rerun_spec

        parse_rerun_spec(args.rerun)
    check_options(opts)  # a bad session, endpoint or key file too
    # what the relay will do, as parsed: 'delay 50' would have been refused above
    if args.direct:
        print("network: direct, no relay", flush=True)
    else:
        for d in DIRECTIONS:
            print(f"network {d}: {getattr(cfg.network, d)}", flush=True)
    metrics = launch_run(cfg, opts, {"command": "run", "launched_mono_ns": STARTED_MONO_NS})
    # (imported only now: what a run's start-up does not need is not in its way)
    from telerehab.console import make_console
    from telerehab.reproduce import print_control, print_network

    console = make_console()
    print_control(metrics, console)
    print_network(metrics, console)
    _print_auth(metrics, console)
    timing = metrics["timing"]
    miss = timing.get("deadline_miss_rate")
    tick0 = timing.get("tick0_after_launch_s")
    console.print(
        f"the processes ran {timing['wall_s']:.2f} s (start-up and the recording's end "
        "included)"
        + (f", tick 0 {tick0:.2f} s after the start" if tick0 is not None else "")
        + (f", deadline misses {100 * miss:.3f} %" if miss is not None else "")
        + f"; results in {args.out}/"
    )
    warning = timing_warning(timing)
    if warning:
        console.print(warning, style="yellow", highlight=False)
    warning = recording_warning(metrics["run"].get("viewer_bridge"))
    if warning:
        console.print(warning, style="yellow", highlight=False)
    if metrics["run"].get("interrupted"):
        console.print("interrupted: the processes were stopped cleanly, outputs are complete")
        return 130
    return 0


def recording_warning(bridge: dict[str, Any] | None) -> str:
    """The end-of-run warning of a live run whose recording lacks telemetry batches, from
    the viewer bridge's summary ("" when it holds them all)."""
    if not bridge:
        return ""
    if "summary" in bridge and bridge["summary"] is None:
        return (
            "warning: the viewer bridge ended without its summary (killed? see viz.log): the "
            "Rerun recording may lack rows. The traces, metrics and figures hold every row"
        )
    parts = []
    for what, key in (("dropped by the bridge, which fell behind", "behind"),
                      ("lost on the way", "gaps")):  # fmt: skip
        counts = {role: n for role, n in (bridge.get(key) or {}).items() if n}
        if counts:
            per = ", ".join(f"{role} {n}" for role, n in sorted(counts.items()))
            parts.append(f"{sum(counts.values())} {what} ({per})")
    if not parts:
        return ""
    return (
        "warning: the Rerun recording lacks some of the telemetry (batches of trace rows): "
        + "; ".join(parts)
        + ". The traces, metrics and figures hold every row; `telerehab viz` on a host "
        "with CPU to spare records whole"
    )


def timing_warning(timing: dict[str, Any]) -> str:
    """The end-of-run warning of a realtime run whose loops missed their deadlines, from its
    merged `timing` ("" when they kept them, and for lockstep runs)."""
    from telerehab_runtime.realtime import missed_deadlines_warning

    work = {
        role: w["p99"]
        for role, w in (timing.get("control_work_us") or {}).items()
        if w.get("p99") is not None
    }
    return missed_deadlines_warning(timing.get("deadline_miss_rate"), work)


# `telerehab check`'s table in a pipe or a log [characters]: its long cells fold to fit
CHECK_PIPE_WIDTH = 120


def _cmd_check(args: argparse.Namespace) -> int:
    from rich.table import Table

    from telerehab.check import MARGINAL, NO, OK, findings_json, overall, run_checks
    from telerehab.console import make_console

    if args.seconds < 1:
        # the ok threshold is 0.1 % of the ticks: fewer than 1000 cannot tell it
        raise ConfigError(f"--seconds must be 1 or more (got {args.seconds:g})")
    findings, raw = run_checks(args.seconds, args.rt_priority)
    verdict = overall(findings)
    if args.json:
        print(json.dumps(findings_json(findings, raw), indent=2))
        return 1 if verdict == NO else 0
    table = Table(title="can this host keep a live session's 1 kHz loops?")
    for column in ("check", "measured", "verdict", "what to do"):
        table.add_column(column, overflow="fold")
    style = {OK: "green", MARGINAL: "yellow", NO: "bold red"}
    for f in findings:
        table.add_row(f.name, f.measured, f"[{style[f.verdict]}]{f.verdict}[/]", f.advice)
    console = make_console(pipe_width=CHECK_PIPE_WIDTH)
    console.print(table)
    load = ", ".join(f"{x:.2f}" for x in raw["load_average"])
    console.print(
        {
            OK: "ready: the defaults of `telerehab run` should hold RUN here",
            MARGINAL: "usable, with the caveats above: expect some DEGRADED ticks",
            NO: "not ready: a live session here will degrade (a lockstep run is not "
            "affected: `telerehab reproduce`, `--clock lockstep`)",
        }[verdict]
        + f" (load average {load}). Measured now: a shared host varies, so run it again "
        "near a threshold. The thresholds are for one host running the whole session; a "
        "host running one site has more headroom (not measured)."
    )
    return 1 if verdict == NO else 0


def _print_auth(metrics: dict[str, Any], console: Any) -> None:
    """One line: whether authentication was on (key ids) and what each process rejected."""
    auth = metrics["run"].get("auth") or {}
    ids = next((a for a in auth.values() if a.get("session_key")), None)
    if ids is None:
        console.print("authentication off")
        return
    rejected = {
        role: sum(sum(c.values()) for c in a.get("rejected", {}).values())
        for role, a in auth.items()
    }
    console.print(
        f"authentication on: session key {ids['session_key']}, relay key {ids['relay_key']}; "
        "control messages rejected: " + ", ".join(f"{role} {n}" for role, n in rejected.items())
    )


def _zenoh_client(args: argparse.Namespace) -> Any:
    from telerehab_runtime.transport import ZenohOptions, check_endpoint, open_session

    if not args.connect:
        raise ConfigError("give the relay's endpoint with -e/--connect, e.g. -e tcp/127.0.0.1:7447")
    for endpoint in args.connect:
        check_endpoint(endpoint, "-e/--connect")
    return open_session(
        ZenohOptions.observer(connect=tuple(args.connect), connect_timeout_s=args.timeout)
    )


def _operator(args: argparse.Namespace) -> Any:
    """The relay key `netem set`/`stats` sign with (--key-file: relay.key or the session key
    it derives from; else $TELEREHAB_RELAY_KEY, else $TELEREHAB_KEY), or None."""
    from telerehab_runtime.auth import load_operator_key
    from telerehab_runtime.control_auth import OperatorAuth

    key = load_operator_key(args.key_file)
    return None if key is None else OperatorAuth(key, args.session)


def _reply_body(data: bytes, key: str) -> dict[str, Any]:
    try:
        body = json.loads(data)
    except ValueError:
        raise TransportError(f"the reply on {key} is not JSON") from None
    if not isinstance(body, dict):
        raise TransportError(f"the reply on {key} is not a JSON object")
    return body


def _query(
    session: Any, key: str, payload: str | None, timeout_s: float, operator: Any = None
) -> dict[str, Any]:
    """Ask every relay queryable on `key`. With a key, only the reply signed for this very
    request counts (an impostor's or a replayed one is ignored); without, the first."""
    import zenoh

    data = b"" if payload is None else payload.encode()
    extra: dict[str, Any] = {}
    ids = None
    if operator is not None:
        att, ids = operator.request(key, data)
        extra["attachment"] = att
    replies = list(
        session.get(
            key,
            payload=data or None,
            timeout=timeout_s,
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
            **extra,
        )
    )
    if not replies:
        raise TransportError(f"no relay answered on {key} within {timeout_s:g} s")
    errors: list[dict[str, Any]] = []
    answers: list[dict[str, Any]] = []
    unsigned = 0
    for reply in replies:
        if reply.ok is None:
            errors.append(_reply_body(reply.err.payload.to_bytes(), key))
            continue
        body = reply.ok.payload.to_bytes()
        att = reply.ok.attachment
        if operator is not None and not operator.reply_ok(
            key, ids, body, att.to_bytes() if att is not None else None
        ):
            unsigned += 1
            continue
        answer = _reply_body(body, key)
        if "error" in answer:  # the relay's signed refusal (a bad spec, --no-live-config)
            raise ConfigError(str(answer["error"]))
        if operator is not None:
            return answer
        answers.append(answer)
    # without a key nothing can be told apart: a refusal (a relay that requires keys, a bad
    # spec) wins over an answer anyone could have sent
    if errors:
        raise ConfigError(str(errors[0].get("error", errors[0])))
    if answers:
        return answers[0]
    raise TransportError(
        f"no authenticated reply on {key}: {unsigned} reply(ies) without the relay key's "
        "signature ignored (a relay without a key, one with another key, or an impostor)"
    )


def _cmd_netem_set(args: argparse.Namespace) -> int:
    from common.protocol import Keys
    from telerehab_runtime.files import parse_netem_text

    request = {d: getattr(args, d) for d in ("m2s", "s2m") if getattr(args, d) is not None}
    if not request:
        raise ConfigError("netem set: give --m2s SPEC and/or --s2m SPEC")
    for direction, text in request.items():
        parse_netem_text(text, f"--{direction}")  # a typo is reported before anything is sent
    operator = _operator(args)
    session = _zenoh_client(args)
    try:
        reply = _query(
            session, Keys(args.session).netem_config, json.dumps(request), args.timeout, operator
        )
    finally:
        session.close()
    print(json.dumps(reply, indent=2))
    return 0


def _cmd_netem_stats(args: argparse.Namespace) -> int:
    from common.protocol import Keys
    from telerehab.console import make_console

    key = Keys(args.session).netem_stats
    operator = _operator(args)
    session = _zenoh_client(args)
    console = make_console()
    try:
        while True:
            stats = _query(session, key, None, args.timeout, operator)
            if args.json:
                print(json.dumps(stats, indent=2))
            else:
                _print_netem_stats(stats, console)
            if args.watch is None:
                return 0
            time.sleep(args.watch)
    except KeyboardInterrupt:
        return 0
    finally:
        session.close()


def _print_netem_stats(stats: dict[str, Any], console: Any) -> None:
    from rich.table import Table

    table = Table(
        title=f"netem relay, session {stats['session']} ({stats['clock']}, tick {stats['tick']})"
    )
    for col in ("dir", "netem", "sent", "delivered", "dropped", "in flight", "p50 ms", "p99 ms"):
        table.add_column(col)
    for d in ("m2s", "s2m"):
        s = stats[d]
        lat = s.get("latency_ms") or {}
        fmt = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
        table.add_row(
            d,
            s.get("netem") or "(none)",
            str(s.get("sent")),
            str(s.get("delivered")),
            str(s.get("dropped")),
            str(s.get("in_flight")),
            fmt(lat.get("p50")),
            fmt(lat.get("p99")),
        )
    console.print(table)


def _cmd_router(args: argparse.Namespace) -> int:
    import signal
    import threading

    from telerehab_runtime.transport import ZenohOptions, open_session, ready_line

    if not args.listen:
        raise ConfigError(
            "router: give at least one -l/--listen endpoint, e.g. -l tcp/0.0.0.0:7447"
        )
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    opts = ZenohOptions(mode="router", listen=tuple(args.listen), connect=tuple(args.connect))
    session = open_session(opts)
    try:
        print(ready_line("router", "-", listen=",".join(args.listen)), flush=True)
        stop.wait(args.duration)
    finally:
        session.close()
    return 0


def _transport_of(out: Path) -> str | None:
    """The transport a run folder's metrics.json names (None: no readable one)."""
    from telerehab.results import read_metrics

    try:
        return read_metrics(out)["run"]["transport"]
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _sites_folder(path: str, command: str, also: str = "") -> Path:
    """A run folder with the sites' subfolders, or the ConfigError that says what it lacks."""
    out = Path(path)
    if not (out / "master").is_dir() or not (out / "slave").is_dir():
        if _transport_of(out) == "inproc":
            raise ConfigError(
                f"{command}: {out} is an in-process run (--transport inproc), with no sites' "
                "folders: it is the pure model's run already, its results written"
            )
        raise ConfigError(
            f"{command}: {out} needs the sites' folders master/ and slave/{also}, as each "
            "process wrote them with --out (`telerehab run --out` writes all of them)"
        )
    return out


def _cmd_replay(args: argparse.Namespace) -> int:
    from telerehab.replay import describe, replay_run

    out = _sites_folder(args.dir, "replay")
    report = replay_run(out, ideal=not args.no_ideal)
    for line in describe(report):
        print(line)
    return report.exit_status


def _cmd_merge(args: argparse.Namespace) -> int:
    from telerehab.console import make_console
    from telerehab.merge import merge_run
    from telerehab.reproduce import print_control, print_network

    out = _sites_folder(args.dir, "merge", " (and netem/ if a relay ran)")
    metrics = merge_run(
        out, wall_s=None, run_info={"command": "merge"}, figures=not args.no_figures
    )
    console = make_console()
    print_control(metrics, console)
    print_network(metrics, console)
    files = "metrics.json, traces.parquet, config.toml" + ("" if args.no_figures else ", figures/")
    console.print(f"results in {out}/: {files}")
    return 0


def _cmd_viz(args: argparse.Namespace) -> int:
    import signal
    import threading

    from telerehab.viz.bridge import bridge_from_args
    from telerehab.viz.spec import be_nice
    from telerehab_runtime.lockstep import StopFlag

    # a stop during the start-up (rerun is slow to import) still ends with a whole file
    stop = StopFlag(threading.Event())
    stop.install()
    # a viewer: it yields the CPU to the control loops and the relay of the same host (one
    # that `telerehab run` started is nice from its start)
    be_nice()
    bridge_from_args(args, stop.event)()
    # the recording is whole; what is left is Zenoh's and Rerun's teardown, during which
    # Python restores the default handlers: a stop request now would kill the process
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, signal.SIG_IGN)
    return 0


def _cmd_keygen(args: argparse.Namespace) -> int:
    import os

    from telerehab_runtime.auth import (
        derive_relay_key,
        generate_key,
        key_id,
        load_key,
        relay_key_text,
        write_key_pair,
        write_relay_key_file,
    )

    if args.relay_of:
        session_key = load_key(args.relay_of)
        assert session_key is not None
        if args.relay_out:
            ident = write_relay_key_file(args.relay_out, session_key)
            print(f"wrote relay key {ident} to {args.relay_out} (mode 600)", file=sys.stderr)
        else:
            print(relay_key_text(derive_relay_key(session_key)))
        return 0
    if args.out:
        relay_out = args.relay_out or os.path.join(os.path.dirname(args.out), "relay.key")
        session_id, relay_id = write_key_pair(args.out, relay_out)
        print(
            f"wrote session key {session_id} to {args.out} (master and slave) and relay key "
            f"{relay_id} to {relay_out} (relay and operator), mode 600",
            file=sys.stderr,
        )
        return 0
    if args.relay_out:
        raise ConfigError("keygen: --relay-out needs --out (or --relay-of SESSION_KEY_FILE)")
    key_hex = generate_key()
    print(key_hex)
    relay = derive_relay_key(bytes.fromhex(key_hex))
    print(
        f"session key {key_id(bytes.fromhex(key_hex))}; its relay key {key_id(relay)} is "
        "`telerehab keygen --relay-of FILE` of the file you save it in",
        file=sys.stderr,
    )
    return 0


def _add_rerun_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--rerun",
        default="save",
        metavar="SPEC",
        help="Rerun recording: save (OUT/run.rrd, default), off, spawn, connect[=URL], "
        "serve[=PORT], save=PATH.rrd",
    )


def _add_endpoint_args(p: argparse.ArgumentParser) -> None:
    add_session_args(p, "the relay's Zenoh endpoint, e.g. tcp/127.0.0.1:7447")
    p.add_argument(
        "--timeout",
        type=float,
        default=10.0,
        metavar="S",
        help="how long to wait for the relay to connect and answer [s] (default: %(default)s)",
    )
    p.add_argument(
        "--key-file",
        metavar="FILE",
        help="sign the request with the relay key: relay.key, or the session key it derives "
        "from (or $TELEREHAB_RELAY_KEY, $TELEREHAB_KEY); needed when the relay has keys",
    )


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("telerehab")
    except PackageNotFoundError:
        return "(not installed)"


class _Version(argparse.Action):
    """--version, looked up only when asked (the package metadata costs ~20 ms to read,
    which every `telerehab run` would pay before it starts its processes)."""

    def __call__(self, parser: argparse.ArgumentParser, *_: object) -> None:
        print(f"{parser.prog} {_version()}")  # to stdout, as argparse's own version action
        parser.exit()


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="telerehab",
        description="Distributed upper-limb tele-rehabilitation: HJI-RBF master, adaptive "
        "impedance slave, netem relay, over Zenoh.",
    )
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    parser.add_argument("--version", action=_Version, nargs=0, help="show the version and exit")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser(
        "reproduce",
        help="the paper's zero-delay experiment: figures 3-11, metrics, traces",
        description="Run the paper's zero-delay experiment through the distributed stack "
        "(master, relay and slave as three processes over Zenoh, in lockstep) and write "
        "metrics.json, traces.parquet and figures/fig03..fig11 into --out. Exit code 0 when "
        "every SPEC §5 check passes, 1 when one fails.",
    )
    add_config_args(p)
    p.add_argument(
        "--out", default="out/reproduce", metavar="DIR", help="output folder (default: %(default)s)"
    )
    p.add_argument(
        "--transport",
        choices=("zenoh", "inproc"),
        default="zenoh",
        help="zenoh: three processes in lockstep (default); inproc: one process, the same "
        "channel model, bit-identical traces",
    )
    p.add_argument("--session", default="reproduce", metavar="NAME", help=argparse.SUPPRESS)
    p.add_argument("--key-file", metavar="FILE", help="authenticate messages with this key")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument(
        "--no-ablation", action="store_true", help="skip the in-process RBF-off comparison run"
    )
    _add_rerun_arg(p)
    p.set_defaults(func=_cmd_reproduce)

    p = sub.add_parser(
        "run",
        help="start master, relay and slave locally and gather their outputs",
        description="Start the three processes locally in one process group, show their "
        "status, stop them all on exit or Ctrl-C, and merge their outputs into --out.",
        epilog='Example: telerehab run --m2s "delay 50ms loss 2%" --s2m "delay 80ms" --duration 10',
    )
    add_config_args(p)
    p.add_argument("--m2s", metavar="SPEC", help="master -> slave impairment (tc netem words)")
    p.add_argument("--s2m", metavar="SPEC", help="slave -> master impairment")
    p.add_argument(
        "--clock",
        choices=("realtime", "lockstep"),
        default="realtime",
        help="realtime: 1 kHz on the wall clock; lockstep: virtual time, deterministic "
        "(default: %(default)s)",
    )
    p.add_argument("--direct", action="store_true", help="no relay: master and slave talk directly")
    p.add_argument(
        "--out", default="out/run", metavar="DIR", help="output folder (default: %(default)s)"
    )
    p.add_argument(
        "--session", default="default", metavar="NAME", help="session (default: %(default)s)"
    )
    p.add_argument(
        "-l",
        "--listen",
        metavar="ENDPOINT",
        help="where the relay listens, e.g. tcp/0.0.0.0:7447 (default: a free loopback port)",
    )
    p.add_argument("--key-file", metavar="FILE", help=f"session key (or ${ENV_KEY})")
    p.add_argument(
        "--rt-priority",
        type=rt_priority_arg,
        default=DEFAULT_RT_PRIORITY,
        metavar="N",
        help="realtime: SCHED_FIFO priority of the processes' loop threads, if permitted "
        "(0: the normal scheduler; default: %(default)s)",
    )
    p.add_argument("--quiet", action="store_true", help="no live status table")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    _add_rerun_arg(p)
    p.set_defaults(func=_cmd_run)

    p = sub.add_parser(
        "check",
        help="can this host keep a live session's 1 kHz loops? (a few seconds)",
        description="Measure what a live session's dependability depends on here: the CPUs, "
        "SCHED_FIFO and /dev/cpu_dma_latency permissions, how fast this host runs the "
        "control code, and a bare 1 kHz loop paced as a site paces its control thread. "
        "Exit code 0 when the host is ready or usable with caveats (marginal), 1 when a "
        "live session here would degrade. Run it on each host of a two-host session, as the "
        "user that runs the sites and in the same environment (limits, systemd unit). A "
        "shared host varies from minute to minute: near a threshold, run it again.",
    )
    p.add_argument(
        "--seconds",
        type=float,
        default=10.0,
        metavar="S",
        help="how long the bare 1 kHz loop runs, 1 or more (default: %(default)s)",
    )
    p.add_argument(
        "--rt-priority",
        type=rt_priority_arg,
        default=DEFAULT_RT_PRIORITY,
        metavar="N",
        help="the SCHED_FIFO priority the sites will use (default, as theirs: %(default)s)",
    )
    p.add_argument("--json", action="store_true", help="print the findings as JSON")
    p.set_defaults(func=_cmd_check)

    p = sub.add_parser(
        "sweep",
        help="run a grid of conditions (delay, loss, coupling, patient, ...) in parallel",
        description="Run every condition of a sweep file in parallel (in-process by default, "
        "the same channel model as the relay), resumable; writes results.csv/.parquet, plots "
        "and summary.md. See examples/sweep_*.toml.",
    )
    p.add_argument("file", help="sweep file (TOML)")
    p.add_argument(
        "--out",
        default="out/sweep",
        metavar="DIR",
        help="output folder; a sweep run again into it resumes (default: %(default)s)",
    )
    p.add_argument("--config", metavar="FILE", help="base config file under the sweep's base")
    p.add_argument(
        "--transport",
        choices=("inproc", "zenoh"),
        default="inproc",
        help="inproc: each run in one process (default); zenoh: each run as three processes "
        "over Zenoh in lockstep (the same rows, slower)",
    )
    p.add_argument("--jobs", type=int, metavar="N", help="parallel runs (default: all cores)")
    p.add_argument(
        "--scheduler",
        metavar="ADDR",
        help="run the rows on this Dask cluster, e.g. tcp://HOST:8786 (docs/CLUSTER.md)",
    )
    p.add_argument("--dry-run", action="store_true", help="list the conditions and stop")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_sweep)

    p = sub.add_parser("config", help="show the fully resolved configuration")
    csub = p.add_subparsers(dest="config_command", required=True, metavar="ACTION")
    ps = csub.add_parser("show", help="print the resolved config as TOML")
    ps.add_argument("file", nargs="?", help="TOML config file (defaults: the SPEC's)")
    add_set_arg(ps)
    ps.add_argument("--json", action="store_true", help="print JSON instead of TOML")
    ps.set_defaults(func=_cmd_config_show)

    p = sub.add_parser("netem", help="reconfigure a running relay or read its statistics")
    nsub = p.add_subparsers(dest="netem_command", required=True, metavar="ACTION")
    pn = nsub.add_parser(
        "set",
        help="change the impairment of a running relay",
        epilog='Example: telerehab netem set -e tcp/127.0.0.1:7447 --m2s "delay 80ms loss 5%"',
    )
    _add_endpoint_args(pn)
    pn.add_argument("--m2s", metavar="SPEC", help="new master -> slave impairment ('' for none)")
    pn.add_argument("--s2m", metavar="SPEC", help="new slave -> master impairment")
    pn.set_defaults(func=_cmd_netem_set)
    pn = nsub.add_parser("stats", help="live statistics of a running relay")
    _add_endpoint_args(pn)
    pn.add_argument("--watch", type=float, metavar="S", help="repeat every S seconds")
    pn.add_argument("--json", action="store_true", help="print JSON")
    pn.set_defaults(func=_cmd_netem_stats)

    p = sub.add_parser(
        "router",
        help="a bare Zenoh router (embedded, no zenohd needed) for sites and relays to meet at",
        description="Run a Zenoh router in this process (no zenohd to install): sites, relays "
        "and viewers on other hosts connect to it (-e) instead of to each other, e.g. when "
        "only one host can accept connections. It forwards, stores nothing and runs until "
        "Ctrl-C or --duration.",
        epilog="Example: telerehab router -l tcp/0.0.0.0:7447  (then -e tcp/HOST:7447 everywhere)",
    )
    p.add_argument(
        "-l",
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)",
    )
    p.add_argument(
        "-e",
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="another router to join (repeatable)",
    )
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    p.set_defaults(func=_cmd_router)

    p = sub.add_parser(
        "merge",
        help="merge the outputs of processes run by hand (two hosts) into one run folder",
        description="DIR holds master/, slave/ (and netem/) as the processes wrote them with "
        "--out; writes metrics.json, traces.parquet and figures/ there.",
    )
    p.add_argument("dir", metavar="DIR")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.set_defaults(func=_cmd_merge)

    p = sub.add_parser(
        "replay",
        help="replay a run's arrivals through the pure cores and compare the traces",
        description="Feed the master and slave cores, in process, the peer samples each "
        "site's trace says it held at each tick (the slave's master_seq, the master's "
        "fb_seq), and compare every column of both traces with the run's, bit for bit: "
        "whether each site computed exactly what its pure core computes from the samples it "
        "held. Prints the first difference if any, and Ĥ of the run, "
        "of the replay and over an ideal link (each sample applied at the tick it was sent: "
        "no delay, no loss). Exit status 0: identical; 1: a trace differs; 2: not a "
        "readable run folder; 3: no difference, but a site's replay stopped early (a killed "
        "peer's trace ends first, or a peer restarted).",
        epilog="Example: telerehab replay out/run",
    )
    p.add_argument("dir", metavar="DIR", help="a run folder: master/ and slave/ inside")
    p.add_argument("--no-ideal", action="store_true", help="skip the replay over an ideal link (Ĥ)")
    p.set_defaults(func=_cmd_replay)

    p = sub.add_parser(
        "viz",
        help="the viewer bridge: log a running session's telemetry into a Rerun recording",
        description="Subscribe to the telemetry of a running session (trace rows, safety "
        "events, link statistics) and log it into one Rerun recording: a local viewer "
        "(spawn), a remote one (connect=URL), a gRPC server (serve) or a file (save=PATH). "
        "Runs on any host that reaches the session; the control processes never call Rerun.",
        epilog="Example: telerehab viz --session clinic1 -e tcp/10.0.0.2:7447 --rerun spawn",
    )
    from telerehab.viz.spec import build_parser as build_viz_parser

    build_viz_parser(p)
    p.set_defaults(func=_cmd_viz)

    p = sub.add_parser(
        "keygen",
        help="make the keys of a session: the session key and the relay key",
        description="Write a new random 32-byte session key (master and slave) to --out and "
        "the relay key derived from it (relay and operator: netem set/stats) to --relay-out, "
        "both readable only by you; or print a session key; or derive the relay key of an "
        "existing session key (--relay-of). See docs/SECURITY.md for who holds which.",
        epilog="Example: telerehab keygen --out keys/session.key   (also writes keys/relay.key)",
    )
    p.add_argument("--out", metavar="FILE", help="write the session key to FILE (mode 600)")
    p.add_argument(
        "--relay-out",
        metavar="FILE",
        help="write the relay key to FILE (default with --out: relay.key next to it)",
    )
    p.add_argument(
        "--relay-of",
        metavar="SESSION_KEY_FILE",
        help="derive the relay key of this session key (printed, or written to --relay-out)",
    )
    p.set_defaults(func=_cmd_keygen)
    return parser


def _refuse_unknown(
    parser: argparse.ArgumentParser, args: argparse.Namespace, extra: list[str]
) -> NoReturn:
    """Exit 2 with the usage of the (sub)command given and, for a mistyped option, the
    nearest one it has (argparse alone says it with the top-level usage, and no hint)."""
    import difflib

    chosen = parser
    while True:
        subs = [a for a in chosen._actions if isinstance(a, argparse._SubParsersAction)]
        name = getattr(args, subs[0].dest, None) if subs else None
        if name is None:
            break
        chosen = subs[0].choices[name]
    message = "unrecognized arguments: " + " ".join(extra)
    options = [o for a in chosen._actions for o in a.option_strings if o.startswith("--")]
    near = difflib.get_close_matches(extra[0].split("=", 1)[0], options, n=1)
    if extra[0].startswith("-") and near:
        message += f" (did you mean {near[0]}?)"
    chosen.error(message)


def main(argv: Sequence[str] | None = None) -> int:
    one_blas_thread()  # before numpy is imported: this process, and the programs it starts
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if extra:  # said by the command's own parser: its usage, and the option meant
        _refuse_unknown(parser, args, extra)
    logging.basicConfig(
        level=logging.WARNING - 10 * min(args.verbose, 2),
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    try:
        return args.func(args)
    except Interrupted as exc:
        print(f"telerehab: {exc}", file=sys.stderr)
        return 130
    except TelerehabError as exc:
        print(f"telerehab: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        where = f": {exc.filename}" if exc.filename else ""
        print(f"telerehab: error: {exc.strerror or exc}{where}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("telerehab: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
