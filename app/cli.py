"""The `sgdapp` command line.

Each subcommand lives in its own module under `sgdapp.app.commands` and exposes
`register(subparsers)`, which adds its parser and sets `func(args) -> int`. The modules are
discovered, so adding a mode never edits this file.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

from sgdapp.app import commands
from sgdapp.app.errors import CliError
from sgdapp.drivers.interfaces import SgdappError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sgdapp",
        description="Teach a UR5e a manipulation skill from ten demonstrations.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        module = importlib.import_module(f"{commands.__name__}.{info.name}")
        register = getattr(module, "register", None)
        if register is not None:
            register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from sgdapp.sim.camera import ensure_gl_backend

    # MuJoCo picks its OpenGL platform when it is first imported, which any command may do
    # early (`sim check` imports the experts first): choose the headless backend before all.
    ensure_gl_backend()
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except (CliError, SgdappError) as exc:  # a user-facing error, or any wing's own: one line, no traceback
        print(f"sgdapp {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
