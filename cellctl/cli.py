"""`cellctl`: the command line (DESIGN.md section 5).

Subcommands import their machinery lazily, so `check-config` and `diagram` start fast and work on a PC that
only validates configs.
"""

from __future__ import annotations

import argparse
import os
import sys

# One BLAS thread: the cell's linear algebra is many tiny calls (3x3 solves, 128x12 SVDs), which OpenBLAS's
# thread pool made cost 5-35 ms each on a busy 2-core PC instead of 0.1 ms (measured by the vision-speed work).
# Set before numpy is first imported; a value from the environment wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
from collections.abc import Sequence
from pathlib import Path


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {value}")
    return value


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every subcommand."""
    parser = argparse.ArgumentParser(prog="cellctl", description="Cell controller for robotic de-palletizing.")
    parser.add_argument("--version", action="store_true", help="print the version and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("run", help="the daemon (under systemd on the cell PC)")
    p.add_argument("--config", required=True, type=Path, help="config TOML file")

    p = sub.add_parser("twin", help="serve the simulated cell's devices")
    p.add_argument("--scenario", required=True, type=Path, help="scenario TOML file")
    p.add_argument("--speed", type=_positive_float, default=1.0, help="twin time runs X times faster")
    p.add_argument("--host", default="127.0.0.1", help="loopback address every server binds (UR ports are fixed)")
    p.add_argument("--plc-port", type=int, default=1502, help="Modbus TCP port of the PLC (0: a free one)")
    p.add_argument("--frames-port", type=int, default=7100, help="frame server port (0: a free one)")
    p.add_argument("--ptu-link", default="runs/sim/ptu", help="symlink to the pan/tilt unit's pty")

    p = sub.add_parser("sim", help="twin + daemon on loopback: run a simulated pallet, write report.json")
    p.add_argument("--scenario", required=True, type=Path, help="scenario TOML file")
    p.add_argument("--out", required=True, type=Path, help="output directory (report.json, MCAP files)")
    p.add_argument("--layers", type=_positive_int, default=None, help="stop after N layers")
    p.add_argument("--speed", type=_positive_float, default=1.0, help="twin time runs X times faster")
    p.add_argument("--config", type=Path, default=None, help="daemon config (default: config/sim.toml)")

    p = sub.add_parser("replay", help="timeline of a recording; --check re-runs the vision")
    p.add_argument("file", type=Path, help="MCAP file (events or frames)")
    p.add_argument("--check", action="store_true", help="re-run the vision on recorded frames, diff decisions")
    p.add_argument("--plot", type=Path, default=None, metavar="DIR", help="write PNGs per layer into DIR")

    p = sub.add_parser("recover", help="rebuild an indexed MCAP file from a truncated one")
    p.add_argument("input", type=Path)
    p.add_argument("output", type=Path)

    p = sub.add_parser("check-config", help="validate a config file")
    p.add_argument("file", type=Path, nargs="+")

    sub.add_parser("diagram", help="print the state machine as Mermaid text")
    return parser


def check_config_command(files: Sequence[Path]) -> int:
    """Print `FILE: key.path: reason` for every problem; 0 when all files are valid, else 2."""
    from cellctl.faults import ConfigInvalid
    from cellctl.settings import load_settings, problems_of

    status = 0
    for f in files:
        try:
            load_settings(f)
        except ConfigInvalid as fault:
            for line in problems_of(fault):
                print(line)
            status = 2
        else:
            print(f"{f}: ok")
    return status


def diagram_command() -> int:
    """Print the FSM as Mermaid."""
    from cellctl.fsm import mermaid

    sys.stdout.write(mermaid())
    return 0


def exit_despite_blocked_threads(rc: int, grace_s: float = 5.0) -> int:
    """Return `rc`, or end the process with it when worker threads are still blocked after `grace_s`.

    A ur_rtde call into a controller that has gone away (connect, stop, disconnect) can block its worker thread
    for good; the interpreter joins such threads at exit, so a daemon told to stop by systemd would hang until
    it is killed. Everything the daemon owns (recorder, state files, devices) is closed by then.
    """
    import threading
    import time

    deadline = time.monotonic() + grace_s
    for t in threading.enumerate():
        if t is not threading.current_thread() and not t.daemon:
            t.join(max(0.0, deadline - time.monotonic()))
    stuck = [
        t.name for t in threading.enumerate() if t.is_alive() and not t.daemon and t is not threading.current_thread()
    ]
    if not stuck:
        return rc
    print(f"cellctl: exiting with {len(stuck)} worker thread(s) still blocked: {', '.join(stuck)}", file=sys.stderr)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `cellctl` script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.version:
        from cellctl import __version__

        print(__version__)
        return 0
    if args.command is None:
        parser.print_help()
        return 2
    if args.command == "check-config":
        return check_config_command(args.file)
    if args.command == "diagram":
        return diagram_command()
    if args.command == "run":
        from cellctl.daemon import run_command

        return exit_despite_blocked_threads(run_command(args.config))
    if args.command == "twin":
        from cellctl.twin.process import twin_command

        return twin_command(
            args.scenario,
            args.speed,
            host=args.host,
            plc_port=args.plc_port,
            frames_port=args.frames_port,
            ptu_link=args.ptu_link,
        )
    if args.command == "sim":
        from cellctl.sim import sim_command

        return sim_command(args.scenario, args.out, layers=args.layers, speed=args.speed, config=args.config)
    if args.command == "replay":
        from cellctl.recording.replay import replay_command

        return replay_command(args.file, check=args.check, plot_dir=args.plot)
    if args.command == "recover":
        from cellctl.recording.recover import recover_command

        return recover_command(args.input, args.output)
    parser.error(f"unknown command {args.command}")
    return 2


if __name__ == "__main__":
    sys.exit(main())
