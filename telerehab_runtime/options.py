"""Options shared by the three processes (master site, slave site, netem relay): the options
record each runs with, and the command-line arguments that fill it."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from common.errors import ConfigError, Interrupted, TelerehabError
from telerehab_runtime.realtime import limit_malloc_arenas
from telerehab_runtime.transport import ZenohOptions

ENV_KEY = "TELEREHAB_KEY"
ENV_RELAY_KEY = "TELEREHAB_RELAY_KEY"
# SCHED_FIFO priority of a realtime loop thread, for every process alike: a 1 kHz loop that
# shares two CPUs with its peers misses deadlines mostly by being preempted
DEFAULT_RT_PRIORITY = 10


def rt_priority_arg(text: str) -> int:
    """argparse type of --rt-priority: 0 (the normal scheduler) or a SCHED_FIFO priority."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if not 0 <= value <= 99:
        raise argparse.ArgumentTypeError(
            f"must be 0 (off) or a SCHED_FIFO priority 1-99, not {value}"
        )
    return value


@dataclass(frozen=True, slots=True, kw_only=True)
class ProcessOptions:
    """How any telerehab process runs: its session, Zenoh endpoints, clock and outputs."""

    # key namespace: every key is under telerehab/<session>/
    session: str = "default"
    zenoh: ZenohOptions = field(default_factory=ZenohOptions)
    clock: Literal["realtime", "lockstep"] = "realtime"
    # folder for this process's traces and report
    out_dir: Path | None = None
    # how long to wait for the peers to appear, and in lockstep for each tick [s]
    peer_timeout_s: float = 30.0
    # realtime: SCHED_FIFO priority of the loop thread (0: the normal scheduler)
    rt_priority: int = 0
    # realtime: keep this host's CPUs out of idle halt while the loop runs (PM QoS)
    cpus_awake: bool = True


def process_options(args: argparse.Namespace, role: str, default_mode: str) -> dict[str, Any]:
    """The ProcessOptions fields from a process's parsed command line."""
    return {
        "session": args.session,
        "zenoh": zenoh_options(args, default_mode),
        "clock": args.clock,
        "out_dir": Path(args.out) if args.out else Path("out") / args.session / role,
        "peer_timeout_s": args.peer_timeout,
        "rt_priority": args.rt_priority,
        "cpus_awake": not args.let_cpus_idle,
    }


def add_set_arg(p: argparse.ArgumentParser) -> None:
    """--set KEY=VALUE (repeatable)."""
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one setting, e.g. --set master.gamma=0.1 (repeatable)",
    )


def make_out_dir(path: Path) -> None:
    """Make the --out folder (and its parents); one that cannot be made is a ConfigError
    naming --out."""
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--out {path}: cannot make the folder: {exc.strerror}") from None


def add_config_args(p: argparse.ArgumentParser, *, runs: bool = True) -> None:
    """--config, --set, --duration, --seed (`runs=False`, for a viewer that runs nothing:
    --duration and --seed still taken, so that a site's command line works, but not listed)."""
    p.add_argument("--config", metavar="FILE", help="TOML config file (defaults: the SPEC's)")
    add_set_arg(p)
    p.add_argument(
        "--duration",
        type=float,
        metavar="S",
        help="duration of the run [s] (simulated time; realtime: wall time too)"
        if runs
        else argparse.SUPPRESS,
    )
    p.add_argument(
        "--seed",
        type=int,
        metavar="N",
        help="seed of every random choice" if runs else argparse.SUPPRESS,
    )


def add_session_args(p: argparse.ArgumentParser, connect_help: str) -> None:
    """--session and -e/--connect (repeatable), as a tool that joins a running session takes
    them (`telerehab viz`, `telerehab netem set/stats`)."""
    p.add_argument(
        "--session", default="default", metavar="NAME", help="session (default: %(default)s)"
    )
    p.add_argument(
        "-e", "--connect", action="append", default=[], metavar="ENDPOINT", help=connect_help
    )


def add_zenoh_args(p: argparse.ArgumentParser, default_mode: str) -> None:
    """--session, -l/--listen, -e/--connect, --mode, --zenoh-config, --no-low-latency."""
    g = p.add_argument_group("zenoh")
    g.add_argument(
        "--session",
        default="default",
        metavar="NAME",
        help="key namespace telerehab/NAME/... of the three processes (default: %(default)s)",
    )
    g.add_argument(
        "-l",
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="Zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)",
    )
    g.add_argument(
        "-e",
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="Zenoh endpoint to connect to, e.g. tcp/10.0.0.2:7447 (repeatable)",
    )
    g.add_argument(
        "--mode",
        choices=("peer", "client", "router"),
        default=None,
        help=f"Zenoh mode (default: {default_mode})",
    )
    g.add_argument(
        "--zenoh-config",
        metavar="FILE",
        help="Zenoh JSON5 config applied first (TLS, access control; see docs/SECURITY.md)",
    )
    g.add_argument(
        "--no-low-latency",
        action="store_true",
        help="use Zenoh's default transport instead of the low-latency one (a link is "
        "low-latency only when both ends ask for it)",
    )


def add_run_args(p: argparse.ArgumentParser, *, site: bool) -> None:
    """--clock, --out, --peer-timeout, --key-file (and --direct for sites)."""
    p.add_argument(
        "--clock",
        choices=("realtime", "lockstep"),
        default="realtime",
        help="realtime: 1 kHz on the wall clock; lockstep: virtual time, tick by tick, "
        "deterministic (default: %(default)s)",
    )
    p.add_argument(
        "--out",
        metavar="DIR",
        help="write this process's traces and metrics here (default: out/SESSION/ROLE)",
    )
    p.add_argument(
        "--peer-timeout",
        type=float,
        default=30.0,
        metavar="S",
        help="give up when the other processes do not appear or go silent (default: %(default)s)",
    )
    p.add_argument(
        "--key-file",
        metavar="FILE",
        help=f"pre-shared session key for message authentication (or ${ENV_KEY}); "
        "see `telerehab keygen`"
        if site
        else f"the relay key (relay.key of `telerehab keygen`, or ${ENV_RELAY_KEY}; never "
        "the session key): authenticates grants, the handshake and netem set/stats",
    )
    if site:
        p.add_argument(
            "--direct",
            action="store_true",
            help="talk to the peer site directly, without the netem relay",
        )
        p.add_argument(
            "--expect-viewer",
            action="store_true",
            help="a viewer bridge (telerehab viz) records this session: before leaving, wait "
            "(at most 5 s) until it holds this site's last telemetry batch",
        )
    p.add_argument(
        "--rt-priority",
        type=rt_priority_arg,
        default=DEFAULT_RT_PRIORITY,
        metavar="N",
        help="realtime: run the 1 kHz loop thread in SCHED_FIFO at priority N where permitted "
        "(root or CAP_SYS_NICE; otherwise a warning, and the normal scheduler); 0: off "
        "(default: %(default)s)",
    )
    p.add_argument(
        "--let-cpus-idle",
        action="store_true",
        help="realtime: do not hold /dev/cpu_dma_latency at 0 while the loop runs (by default, "
        "where permitted, idle CPUs poll instead of halting: wake-ups on time, at the cost of "
        "idle CPU time and power)",
    )
    p.add_argument(
        "--log-level",
        default="INFO",
        metavar="LEVEL",
        help="DEBUG, INFO, WARNING or ERROR (default: %(default)s)",
    )


def zenoh_options(args: argparse.Namespace, default_mode: str) -> ZenohOptions:
    """ZenohOptions from the parsed arguments; `auto` picks peer when listening, else client."""
    mode = args.mode or default_mode
    if mode == "auto":
        mode = "peer" if args.listen else "client"
    return ZenohOptions(
        mode=mode,
        listen=tuple(args.listen),
        connect=tuple(args.connect),
        low_latency=not args.no_low_latency,
        config_file=args.zenoh_config,
        connect_timeout_s=getattr(args, "peer_timeout", 30.0),
    )


def resolve_config(args: argparse.Namespace) -> Any:
    """The Config of --config, --set, --duration and --seed."""
    from telerehab_runtime.files import load_config

    overrides = list(args.overrides)
    if args.duration is not None:
        overrides.append(f"run.duration_s={args.duration}")
    if args.seed is not None:
        overrides.append(f"run.seed={args.seed}")
    return load_config(args.config, overrides)


def with_netem_args(cfg: Any, args: argparse.Namespace) -> Any:
    """The config with --m2s / --s2m applied over its network section, each parsed once here."""
    from common.config import replace_network
    from telerehab_runtime.files import parse_netem_text

    m2s, s2m = getattr(args, "m2s", None), getattr(args, "s2m", None)
    return replace_network(
        cfg,
        m2s=None if m2s is None else parse_netem_text(m2s, "--m2s"),
        s2m=None if s2m is None else parse_netem_text(s2m, "--s2m"),
    )


def session_key(args: argparse.Namespace) -> bytes | None:
    """The session key from --key-file or $TELEREHAB_KEY, or None (authentication off)."""
    from telerehab_runtime.auth import load_key

    return load_key(args.key_file, ENV_KEY)


def relay_key(args: argparse.Namespace) -> bytes | None:
    """The relay key from --key-file or $TELEREHAB_RELAY_KEY, or None (authentication off);
    a session key is refused."""
    from telerehab_runtime.auth import load_relay_key

    return load_relay_key(args.key_file, ENV_RELAY_KEY)


def run_process_main(
    prog: str,
    argv: Sequence[str] | None,
    parser: argparse.ArgumentParser,
    build: Callable[[argparse.Namespace], Callable[[], Any]],
) -> int:
    """Parse, configure logging, build and run; a TelerehabError is one line on stderr."""
    # before any thread (Zenoh's) allocates: a long session's memory stays flatter
    limit_malloc_arenas()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=getattr(logging, str(args.log_level).upper(), logging.INFO),
        format=f"%(asctime)s {prog} %(levelname)s %(message)s",
        stream=sys.stderr,
    )
    try:
        run = build(args)
        run()
    except Interrupted as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 130
    except TelerehabError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"{prog}: error: {exc.strerror or exc}: {exc.filename or ''}".rstrip(": "),
              file=sys.stderr)  # fmt: skip
        return 2
    except KeyboardInterrupt:
        return 130
    return 0
