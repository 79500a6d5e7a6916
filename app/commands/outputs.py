"""The output paths of a command (``--out DIR``, ``--trajectory FILE``), checked before the
command computes anything: the work of minutes must not end in an error about where to write
it, and no file a user already has in an output folder is overwritten unless they ask for it
(``--overwrite``)."""

from __future__ import annotations

import os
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
    taken = [  # in the order the command writes them, so its main file comes first
        str(p.relative_to(out))
        for pattern in writes
        for p in (sorted(out.glob(pattern)) if out.is_dir() else ())
        if p.is_file()
    ]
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


def output_file(path: str, option: str) -> None:
    """Refuse, before the work, an output file that cannot be written: a folder, a missing
    folder, or no permission (ValueError naming ``option``)."""
    target = Path(path)
    if target.is_dir():
        raise ValueError(f"{option} {path!r} is a folder, not a file")
    folder = target.parent
    if not folder.is_dir():
        raise ValueError(f"{option} {path!r}: there is no folder {str(folder)!r}")
    if not os.access(folder, os.W_OK) or (target.exists() and not os.access(target, os.W_OK)):
        raise ValueError(f"{option} {path!r}: no permission to write there")
