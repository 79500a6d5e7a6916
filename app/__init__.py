"""glossplan application layer: command line, session backend, HTTP API and web UI."""

__version__ = "0.1.0"
