"""The ``glossplan`` command line. Each subcommand lives in ``app/commands/<name>.py`` and
exposes ``add_parser(subparsers)`` and ``run(args) -> int``; :data:`app.commands.COMMANDS`
lists them. Lengths on the command line and in ``--json`` output are in millimetres."""

from __future__ import annotations

import argparse
import importlib
import sys

from app import __version__
from app.commands import COMMANDS

MAX_MESSAGE_CHARS = 500
"""Longest error message printed whole: one that echoes a huge input (a case nested 500
deep printed 1,117 characters of brackets) is cut."""


def cut(message: str) -> str:
    """``message``, cut after :data:`MAX_MESSAGE_CHARS` characters."""
    if len(message) <= MAX_MESSAGE_CHARS:
        return message
    return message[:MAX_MESSAGE_CHARS] + f" … (cut; {len(message):,} characters in all)"


class CliError(Exception):
    """A user error: printed as one line, exit status 2."""


class SimulationFailed(ArithmeticError):
    """The simulation found no solution for good input (no equilibrium, a failed time
    step): printed as one line, exit status 1."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="glossplan",
        description="Surgical planner for partial glossectomy on a biomechanical tongue model.",
    )
    parser.add_argument("--version", action="version", version=f"glossplan {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        module = importlib.import_module(f"app.commands.{name}")
        module.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except (CliError, ValueError, KeyError, FileNotFoundError) as exc:
        message = str(exc.args[0] if isinstance(exc, KeyError) and exc.args else exc)
        print(f"glossplan {args.command}: error: {cut(message)}", file=sys.stderr)
        return 2
    except OSError as exc:  # a file named on the command line: a folder, no permission, ...
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"glossplan {args.command}: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except ArithmeticError as exc:  # a singular or indefinite system the solver cannot treat
        print(f"glossplan {args.command}: the simulation failed: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"glossplan {args.command}: interrupted", file=sys.stderr)
        return 130
