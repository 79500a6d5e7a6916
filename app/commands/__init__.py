"""Subcommands of the ``glossplan`` command line, one module each (see :mod:`app.cli`)."""

COMMANDS: tuple[str, ...] = ("mesh", "serve", "simulate", "evaluate", "inverse", "study")
