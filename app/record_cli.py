"""`sgdapp record` without `--headless`: the interactive recorder (the record screen).

`app/commands/record.py` owns the parser and the headless path; it calls `add_args` for the
hardware flags and hands over to `run` for everything interactive, so the recorder's own
module keeps only a two-line hook.
"""

from __future__ import annotations

import argparse
import sys

from sgdapp.app.errors import CliError


def add_args(p: argparse.ArgumentParser) -> None:
    """Flags only the interactive recorder uses (the parser's --robot already exists)."""
    from sgdapp.app.hardware import add_rig_args

    add_rig_args(p)
    p.add_argument("--max-steps", type=int, default=None, help="episode length cap in 10 Hz steps")


def has_terminal() -> bool:
    return sys.stdin.isatty() and sys.stdout.isatty()


def run(args: argparse.Namespace) -> int:
    """Open the hardware, check the dataset can be resumed, run the record screen."""
    if args.headless:
        raise CliError("headless recording drives the stand-in's scripted expert: use --robot sim --teleop expert, "
                       "or drop --headless for the interactive recorder")
    if args.teleop == "expert" and args.robot != "sim":
        raise CliError("--teleop expert exists only in the stand-in (--robot sim)")
    if args.max_steps is not None and args.max_steps < 1:
        raise CliError("--max-steps must be at least 1")
    if not has_terminal():
        raise CliError("the interactive recorder needs a terminal (stdin/stdout are not a TTY); "
                       "for scripts pass --headless (with --teleop expert)")
    from sgdapp.app.hardware import RigSpec, build_rig_or_exit
    from sgdapp.app.record_session import RecordSession
    from sgdapp.app.teleop import PySpaceMouseSource, SpaceMouseTeleop, TeleopOperator
    from sgdapp.app.tui.app import SgdApp
    from sgdapp.app.tui.record_screen import RecordScreen
    from sgdapp.recorder.dataset import DatasetError
    from sgdapp.recorder.writer import WriterConfig

    rig = build_rig_or_exit(RigSpec.from_args(args, realtime=True))
    try:
        teleop = TeleopOperator()
        operator = teleop
        if args.teleop == "spacemouse":
            try:
                teleop.sources.append(SpaceMouseTeleop(PySpaceMouseSource()))
            except RuntimeError as exc:
                raise CliError(str(exc)) from exc
        elif args.teleop == "expert":
            from sgdapp.sim.experts import make_expert

            operator = make_expert(rig.env)
        try:
            session = RecordSession(rig, args.out, args.task, episodes=args.episodes, seed=None, operator=operator,
                                    teleop=args.teleop, max_steps=args.max_steps, note=args.note,
                                    writer=WriterConfig(color_format=args.color, jpeg_quality=args.jpeg_quality))
            if operator is not teleop:
                session.teleop = teleop
        except DatasetError as exc:
            raise CliError(str(exc)) from exc
        app = SgdApp(lambda: RecordScreen(session))
        try:
            app.run()
        finally:
            session.close()
        snap = session.snapshot
        print(f"{len(snap.entries)} episode(s) in {args.out}; last message: {snap.message}")
        return 0 if session.error is None else 1
    finally:
        rig.close()
