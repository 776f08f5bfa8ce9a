"""What a launcher needs of the viewer side without importing rerun (~0.5 s), numpy or Zenoh:
the `--rerun` choice, `telerehab viz`'s arguments and the bridge's niceness. A launcher that
only passes them on to its viewer bridge starts fast."""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from common.errors import ConfigError

log = logging.getLogger(__name__)

Mode = Literal["off", "spawn", "connect", "serve", "save"]
# rerun's own default viewer/proxy address and gRPC port
DEFAULT_URL = "rerun+http://127.0.0.1:9876/proxy"
DEFAULT_GRPC_PORT = 9876
_URL_RE = re.compile(r"^rerun(\+https?)?://[^/\s]+/proxy$")
VALID_FORMS = "off | spawn | connect | connect=URL | serve | serve=PORT | save=PATH.rrd"
# the viewer bridge runs at this niceness: on a host it shares with a site or the relay, a
# viewer must never take a CPU from them (the loops run in SCHED_FIFO, their Zenoh threads not)
VIZ_NICE = 10


def no_display_reason(env: dict[str, str] | None = None, platform: str | None = None) -> str:
    """Why a viewer spawned here could not show (Linux without $DISPLAY or $WAYLAND_DISPLAY:
    a headless host, an ssh session without X forwarding), or "" when it could."""
    env = os.environ if env is None else env
    platform = sys.platform if platform is None else platform
    if platform.startswith("linux") and not (env.get("DISPLAY") or env.get("WAYLAND_DISPLAY")):
        return "no display here ($DISPLAY and $WAYLAND_DISPLAY unset)"
    return ""


def be_nice(pid: int = 0) -> None:
    """Make a viewer process (0: this one) at least VIZ_NICE nice (nothing if it is gone)."""
    with contextlib.suppress(ProcessLookupError):
        if os.getpriority(os.PRIO_PROCESS, pid) < VIZ_NICE:
            os.setpriority(os.PRIO_PROCESS, pid, VIZ_NICE)


@dataclass(frozen=True, slots=True, kw_only=True)
class RerunSpec:
    """Where a process's recording goes: nowhere, a spawned viewer, a URL, a gRPC server, a file."""

    mode: Mode = "off"
    # connect: the viewer or proxy URL (rerun+http://HOST:PORT/proxy)
    url: str | None = None
    # serve: the gRPC port this process hosts
    port: int | None = None
    # save: the .rrd path (each process writes PATH with its role inserted, see role_path)
    path: Path | None = None

    def __post_init__(self) -> None:
        if self.mode not in ("off", "spawn", "connect", "serve", "save"):
            raise ConfigError(f"rerun mode {self.mode!r} is not one of: {VALID_FORMS}")
        if self.mode == "save" and self.path is None:
            raise ConfigError(f"rerun mode 'save' needs a path; valid forms: {VALID_FORMS}")

    @property
    def enabled(self) -> bool:
        return self.mode != "off"

    def __str__(self) -> str:
        if self.mode == "connect":
            return f"connect={self.url or DEFAULT_URL}"
        if self.mode == "serve" and self.port is not None:
            return f"serve={self.port}"
        if self.mode == "save":
            return f"save={self.path}"
        return self.mode

    def for_child(self) -> RerunSpec:
        """What a process started by this one should use to join the same live view.

        `spawn` and `serve` are done once, by the parent (the launcher): its children connect
        to the viewer it spawned or the server it hosts. `save=PATH` is passed on unchanged:
        every process writes its own `role_path(PATH, role)`.
        """
        if self.mode == "spawn":
            return RerunSpec(mode="connect", url=DEFAULT_URL)
        if self.mode == "serve":
            port = self.port or DEFAULT_GRPC_PORT
            return RerunSpec(mode="connect", url=f"rerun+http://127.0.0.1:{port}/proxy")
        return self


def parse_rerun_spec(text: str) -> RerunSpec:
    """`off | spawn | connect[=URL] | serve[=PORT] | save=PATH`, after rerun's own flags."""
    raw = text.strip()
    name, sep, value = raw.partition("=")
    name = name.strip().lower()
    value = value.strip()

    def bad(why: str) -> ConfigError:
        return ConfigError(f"--rerun {text!r}: {why}; valid forms: {VALID_FORMS}")

    if name in ("off", "spawn"):
        if sep:
            raise bad(f"'{name}' takes no value")
        return RerunSpec(mode=name)  # type: ignore[arg-type]
    if name == "connect":
        url = value if sep else DEFAULT_URL
        if not _URL_RE.match(url):
            raise bad(
                f"URL {url!r} must look like rerun+http://HOST:PORT/proxy "
                "(scheme rerun://, rerun+http:// or rerun+https://, path /proxy)"
            )
        return RerunSpec(mode="connect", url=url)
    if name == "serve":
        if not sep:
            return RerunSpec(mode="serve")
        if not value.isdigit() or not 1 <= int(value) <= 65535:
            raise bad(f"port {value!r} must be an integer in 1-65535")
        return RerunSpec(mode="serve", port=int(value))
    if name == "save":
        if not value:
            raise bad("'save' needs a path")
        path = Path(value).expanduser()
        if path.suffix != ".rrd":
            raise bad(f"save path {value!r} must end in .rrd")
        return RerunSpec(mode="save", path=path)
    raise bad(f"unknown choice {name!r}")


def rerun_spec_for(text: str, out_dir: Path) -> RerunSpec:
    """`save` means OUT/run.rrd; anything else is a --rerun spec. `spawn` where no viewer can
    show (a headless host) saves OUT/run.rrd instead, and says so."""
    spec = parse_rerun_spec(f"save={out_dir / 'run.rrd'}" if text == "save" else text)
    reason = no_display_reason() if spec.mode == "spawn" else ""
    if reason:
        path = out_dir / "run.rrd"
        log.warning(
            "--rerun spawn: %s, so no viewer can open; saving the recording to %s instead "
            "(open it with: rerun %s; or --rerun serve, and connect a viewer from another "
            "host)",
            reason, path, path,
        )  # fmt: skip
        spec = parse_rerun_spec(f"save={path}")
    return spec


def build_parser(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """`telerehab viz`'s arguments (added to the CLI's sub-parser); here, not beside the
    bridge, so that building the CLI imports neither numpy nor Zenoh."""
    from telerehab_runtime.options import add_config_args, add_session_args

    add_config_args(p, runs=False)  # the config's coupling and tick length matter here
    add_session_args(p, "a Zenoh endpoint of the session (the relay's, or the listening site's)")
    p.add_argument(
        "-l", "--listen", action="append", default=[], metavar="ENDPOINT", help=argparse.SUPPRESS
    )
    p.add_argument(
        "--rerun",
        default="spawn",
        metavar="SPEC",
        help="where the recording goes: spawn (a local viewer, default), connect[=URL], "
        "serve[=PORT], save=PATH.rrd",
    )
    p.add_argument("--run-id", metavar="ID", help="the recording's run id (default: the time)")
    p.add_argument(
        "--direct", action="store_true", help="the sites talk directly (no relay, no network tab)"
    )
    p.add_argument("--peer-timeout", type=float, default=30.0, metavar="S", help=argparse.SUPPRESS)
    return p
