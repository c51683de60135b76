"""``trackloop virtual-lab [--config FILE]``: serve the digital twin as a PLUS-style tracker
server and a robot server until Ctrl-C (docs/virtual-lab.md)."""

from __future__ import annotations

import argparse
import math
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

from trackloop.cli import _args
from trackloop.cli._out import out_path
from trackloop.errors import InputError


def _port(text: str) -> int:
    v = _args.count(text)
    if v > 65535:
        raise argparse.ArgumentTypeError(f"expected a port number 0-65535, got {text!r}")
    return v


def register(sub: Any) -> None:
    p = sub.add_parser(
        "virtual-lab",
        help="serve the digital twin as a PLUS-style tracker and a robot server",
        description="Serves the digital twin of the lab on the network: a tracker stream as PLUS "
        "Server sends it (TRANSFORM ToolToTracker, ReferenceToTracker, TargetToTracker; port "
        "18944) and a robot server speaking the trackloop robot protocol "
        "(docs/robot-protocol.md; port 18945), with the arm's kinematic errors, tracker noise, "
        "line of sight, a calibration error and a target offset from --config "
        "(docs/virtual-lab.md). 3D Slicer (OpenIGTLinkIF, client to the tracker port) shows the "
        "tool approaching the target. Runs until Ctrl-C or SIGTERM (exit 0).",
    )
    p.add_argument(
        "--config",
        type=Path,
        default=None,
        metavar="FILE",
        help="settings, .toml or .json (docs/virtual-lab.md; default: every setting's default)",
    )
    p.add_argument(
        "--duration",
        type=_args.non_negative,
        default=None,
        metavar="S",
        help="stop after S seconds (default: run until Ctrl-C / SIGTERM)",
    )
    p.add_argument(
        "--write-calibration",
        type=out_path,
        default=None,
        metavar="FILE",
        help="write the calibration a user would have (X* = N^-1 X, simulated) for "
        "`trackloop target`",
    )
    p.add_argument(
        "--tracker-port",
        type=_port,
        default=None,
        metavar="N",
        help="overrides tracker_server.port (0: any)",
    )
    p.add_argument(
        "--robot-port",
        type=_port,
        default=None,
        metavar="N",
        help="overrides robot_server.port (0: any)",
    )
    p.add_argument(
        "--allow-remote",
        action="store_true",
        help="listen on the config's host even if it is not loopback: anyone on that network "
        "can then move the (twin) robot",
    )
    p.set_defaults(run=run)


def _is_loopback(host: str) -> bool:
    import ipaddress

    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _fmt3(v: tuple[float, ...]) -> str:
    return "(" + ", ".join(f"{c:g}" for c in v) + ")"


def run(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from trackloop.atomic import refuse_overwriting_inputs
    from trackloop.hardware.virtual_lab import VirtualLab, VirtualLabConfig, load_config

    cfg = load_config(args.config) if args.config is not None else VirtualLabConfig()
    if args.tracker_port is not None:
        cfg = replace(cfg, tracker_server=replace(cfg.tracker_server, port=args.tracker_port))
    if args.robot_port is not None:
        cfg = replace(cfg, robot_server=replace(cfg.robot_server, port=args.robot_port))
    if not _is_loopback(cfg.host):
        if not args.allow_remote:
            raise InputError(
                f"host {cfg.host!r}: not a loopback address; the servers would be reachable "
                f"from the network (and the robot server moves the robot for anyone): pass "
                f"--allow-remote to mean it"
            )
        print(
            f"trackloop virtual-lab: warning: --allow-remote: listening on {cfg.host}, every "
            f"machine on that network can read the tracker and move the twin robot",
            file=sys.stderr,
            flush=True,
        )
    if args.write_calibration is not None:
        refuse_overwriting_inputs(
            {"--write-calibration": args.write_calibration}, {"--config": args.config}
        )

    stop = threading.Event()
    handlers: dict[signal.Signals, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            handlers[sig] = signal.signal(sig, lambda *_: stop.set())
    try:
        with VirtualLab(cfg, allow_remote=args.allow_remote) as lab:
            t0 = time.monotonic()
            s, e, t, r = cfg.scene, cfg.calibration_error, cfg.tracker_server, cfg.robot_server
            d = lab.devices
            print(
                f"virtual lab: {s.robot} (errors {s.errors}, seed {s.seed}) tracked by "
                f"{s.tracker}"
                + (", tool DRF turned away at the target" if s.drf_faces_away else "")
            )
            print(
                f"tracker server {cfg.host}:{lab.tracker_port} (PLUS-style): TRANSFORM "
                f"{d['tool']}, {d['reference']}, {d['target']} at {t.rate_hz:g} Hz, "
                f"{'noise' if t.noise else 'no noise'}, "
                f"{'valid transforms only' if t.send_valid_only else 'invalid ones as identity'}"
            )
            print(
                f"robot server {cfg.host}:{lab.robot_port} (docs/robot-protocol.md): "
                f"CURRENT_POSITION{', CURRENT_JOINTS' if r.stream_joints else ''} at "
                f"{r.rate_hz:g} Hz, moves TGT_<id> in {r.move_duration_s:g} s"
            )
            print(
                f"calibration error N: {e.angle_deg:g} deg about {_fmt3(e.axis)}, "
                f"{_fmt3(e.translation_mm)} mm (X* = N^-1 X)"
            )
            if args.write_calibration is not None:
                out = lab.write_calibration(
                    args.write_calibration,
                    source=f"trackloop virtual-lab {args.config or '(defaults)'}",
                )
                print(f"wrote {out} (simulated calibration X* = N^-1 X)")
            print(f"ports tracker={lab.tracker_port} robot={lab.robot_port}")
            print("Ctrl-C to stop", flush=True)
            duration = math.inf if args.duration is None else float(args.duration)
            while not stop.is_set():
                left = duration - (time.monotonic() - t0)
                if left <= 0:
                    break
                stop.wait(min(left, 0.2))
            moves = lab.twin.moves
            elapsed = time.monotonic() - t0
    finally:
        for sig, old in handlers.items():
            signal.signal(sig, old)
    why = "stopped" if stop.is_set() else "duration reached"
    print(f"{why} after {elapsed:.1f} s: {moves} moves; servers closed", flush=True)
    return 0
