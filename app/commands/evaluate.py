"""``glossplan evaluate CASE --out DIR``: run a patient case file end to end (surgery, suture,
post-op model, maneuvers on every fibrosis variant) and write report.html, results.json,
results.csv and the meshes (STL, mm) into DIR (:mod:`app.evaluate`)."""

from __future__ import annotations

import sys
import time
from pathlib import Path

from app.commands.outputs import add_overwrite, output_folder
from app.commands.values import element_volume_mm3

WRITES = ("report.html", "results.json", "results.csv", "meshes/*")  # main file first
"""What ``evaluate`` writes into ``--out`` (:func:`app.evaluate.write_outputs`)."""


def add_parser(sub) -> None:
    p = sub.add_parser(
        "evaluate",
        help="run a case file end to end and write the patient report (HTML, JSON, CSV, STL)",
    )
    p.add_argument("case", metavar="CASE", help="case file (JSON, see cases/README.md)")
    p.add_argument("--out", required=True, metavar="DIR", help="folder for the report files")
    p.add_argument(
        "--element-volume",
        type=float,
        metavar="MM3",
        help="override the FE element volume of the pre-op, resection and post-op meshes in "
        "mm^3 (e.g. 141 for a quick coarse run; default: the case's)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress in the terminal")
    add_overwrite(p)
    p.set_defaults(run=run)


class TerminalProgress:
    """Progress on stderr: one rewritten line on a terminal, else a line per message change
    at most every ``interval`` seconds."""

    def __init__(self, stream=None, interval: float = 2.0):
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty()
        self.interval = interval
        self.start = time.perf_counter()
        self._last = -1e9
        self._last_message = None

    def __call__(self, fraction: float, message: str = "", frame=None) -> None:
        now = time.perf_counter()
        line = f"[{100 * fraction:5.1f}% {now - self.start:6.1f} s] {message}"
        if self.tty:
            self.stream.write("\r" + line[:110].ljust(110))
            self.stream.flush()
            return
        head = message.split(":")[0]
        if head != self._last_message or now - self._last >= self.interval:
            self.stream.write(line + "\n")
            self.stream.flush()
            self._last, self._last_message = now, head

    def finish(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


def new_folders(path: Path) -> list[Path]:
    """The folders that making ``path`` creates, deepest first (none if it exists)."""
    missing = []
    for folder in (path, *path.parents):
        if folder.exists():
            break
        missing.append(folder)
    return missing


def remove_if_empty(folders: list[Path]) -> None:
    """Remove ``folders`` (deepest first) while each is empty; stop at the first that is not
    or that cannot be removed."""
    for folder in folders:
        try:
            folder.rmdir()  # only an empty folder goes
        except OSError:
            return


def run(args) -> int:
    from app.evaluate import evaluate_case, load_case, planned_steps, warnings_of, write_outputs

    if args.element_volume is not None:
        element_volume_mm3(args.element_volume)
    case = load_case(args.case)
    planned_steps(case, args.element_volume)  # a bad case makes no folder
    made = new_folders(Path(args.out))
    output_folder(args.out, WRITES, args.overwrite)  # fails now, not after the evaluation
    progress = (lambda f, m="", frame=None: None) if args.quiet else TerminalProgress()
    try:
        evaluation = evaluate_case(case, args.element_volume, progress)
    except BaseException as exc:  # noqa: BLE001 -- tidy up, then report as before
        if not args.quiet:
            progress.finish()
        remove_if_empty(made)  # a failed run leaves no empty folder of its own behind
        if isinstance(exc, RuntimeError):
            print(f"glossplan evaluate: the simulation failed: {exc}", file=sys.stderr)
            return 1
        raise  # a plan a step refuses (the error goes below the progress line), an interrupt
    if not args.quiet:
        progress.finish()
    paths = write_outputs(evaluation, args.out)
    stages = evaluation.stages
    print(f"glossplan evaluate: {evaluation.name or args.case} -> {args.out}")
    print("  time per stage (s): " + ", ".join(f"{k} {v:.1f}" for k, v in stages.items()))
    man = evaluation.values["maneuvers"]
    distances = man.distances_mm()
    width = max(len(v) for v in man.variants)
    print("  travelled distance in the maneuver's direction (mm):")
    print("    " + " " * 11 + "".join(f"{v:>{width + 1}}" for v in man.variants))
    for m, row in distances.items():
        print(f"    {m:<11}" + "".join(f"{row[v]:>{width + 1}.1f}" for v in man.variants))
    for warning in warnings_of(evaluation.values):
        print(f"  warning: {warning}", file=sys.stderr)
    print(f"  report: {paths['report.html']}")
    return 0
