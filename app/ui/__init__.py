"""The surgeon's interface: a viser web UI on the session backend (see :mod:`app.ui.app`)."""
