"""The output folder of a command (``--out DIR``), checked before the command computes
anything: the work of minutes must not end in an error about the folder, and no file a user
already has is overwritten unless they ask for it (``--overwrite``)."""

from __future__ import annotations

import tempfile
from collections.abc import Iterable
from pathlib import Path


def add_overwrite(parser) -> None:
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="replace this command's files where --out already has them (other files in the "
        "folder are left alone)",
    )


def output_folder(arg, writes: Iterable[str], overwrite: bool = False) -> Path:
    """The folder ``--out`` names, made now and checked writable. ValueError for an empty
    value, a file, a folder that cannot be made or written, and, without ``overwrite``, a
    folder that already holds any of the entries this command writes (``writes``: names
    relative to the folder; ``meshes/*`` matches anything in ``meshes``)."""
    text = str(arg)
    if not text.strip():
        raise ValueError("--out is empty: name the folder for the output files")
    out = Path(text)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {text!r} is a file, not a folder")
    taken = sorted(
        str(p.relative_to(out))
        for pattern in writes
        for p in (out.glob(pattern) if out.is_dir() else ())
        if p.is_file()
    )
    if taken and not overwrite:
        shown = ", ".join(taken[:4]) + (f" and {len(taken) - 4} more" if len(taken) > 4 else "")
        raise ValueError(
            f"--out {text!r} already has {shown}; choose another folder, or pass --overwrite "
            "to replace them"
        )
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=out):
            pass
    except OSError as exc:
        raise ValueError(f"--out {text!r}: cannot write there ({exc.strerror or exc})") from None
    return out
