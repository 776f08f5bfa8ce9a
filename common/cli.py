"""The `telerehab` command line: reproduce, run, sweep, config, netem, keygen."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from common.errors import TelerehabError

log = logging.getLogger("telerehab")


def _add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE", help="TOML config file (defaults: the SPEC's)")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one setting, e.g. --set master.gamma=0.1 (repeatable)",
    )
    p.add_argument(
        "--duration", type=float, metavar="S", help="simulated duration [s] (run.duration_s)"
    )
    p.add_argument("--seed", type=int, metavar="N", help="seed of every random choice (run.seed)")


def _resolved_config(args: argparse.Namespace):
    from common.config import load_config

    overrides = list(args.overrides)
    if getattr(args, "duration", None) is not None:
        overrides.append(f"run.duration_s={args.duration}")
    if getattr(args, "seed", None) is not None:
        overrides.append(f"run.seed={args.seed}")
    return load_config(args.config, overrides)


def _cmd_config_show(args: argparse.Namespace) -> int:
    import json

    from common.config import config_to_dict, config_to_toml, load_config

    cfg = load_config(args.file, args.overrides)
    if args.json:
        print(json.dumps(config_to_dict(cfg), indent=2))
    else:
        print(config_to_toml(cfg), end="")
    return 0


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from common.reproduce import reproduce

    cfg = _resolved_config(args)
    reproduce(
        cfg,
        Path(args.out),
        transport=args.transport,
        figures=not args.no_figures,
        ablation=not args.no_ablation,
    )
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="telerehab",
        description="Distributed upper-limb tele-rehabilitation: HJI-RBF master, adaptive "
        "impedance slave, netem relay, over Zenoh.",
    )
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser(
        "reproduce",
        help="the paper's zero-delay experiment: figures 3-11, metrics, traces",
        description="Run the paper's zero-delay experiment and write metrics.json, "
        "traces.parquet and figures/fig03..fig11 into --out.",
    )
    _add_config_args(p)
    p.add_argument(
        "--out", default="out/reproduce", metavar="DIR", help="output folder (default: %(default)s)"
    )
    p.add_argument(
        "--transport",
        choices=("inproc",),
        default="inproc",
        help="inproc: one process, the same channel model as the relay",
    )
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument(
        "--no-ablation",
        action="store_true",
        help="skip the in-process RBF-off comparison run",
    )
    p.set_defaults(func=_cmd_reproduce)

    p = sub.add_parser("config", help="show the fully resolved configuration")
    csub = p.add_subparsers(dest="config_command", required=True, metavar="ACTION")
    ps = csub.add_parser("show", help="print the resolved config as TOML")
    ps.add_argument("file", nargs="?", help="TOML config file (defaults: the SPEC's)")
    ps.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    ps.add_argument("--json", action="store_true", help="print JSON instead of TOML")
    ps.set_defaults(func=_cmd_config_show)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.WARNING - 10 * min(args.verbose, 2),
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    try:
        return args.func(args)
    except TelerehabError as exc:
        print(f"telerehab: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("telerehab: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
