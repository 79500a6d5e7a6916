"""What a plan step is: :class:`StepSpec` (its name, input schema, computation, summary and
downloadable artifacts), and the validation of step inputs against the schema.

A step's ``compute(inputs, previous, progress)`` is a pure function of its recorded inputs
(JSON values, millimetres, defaults filled in) and of the values of the steps before it
(``previous``: step name -> value, in plan order); it returns the step's value (typically a
frozen dataclass of meshes, SI units) and may call ``progress(fraction, message, frame=None)``
(see :mod:`app.worker`). It must be deterministic: values are not stored, they are recomputed
from the recorded inputs after a restart. Invalid inputs raise ``ValueError`` with a message
that names the problem. ``summarize(value)`` gives the small JSON result that is stored with
the step and reported in the state (millimetres, keys with unit suffixes). An optional
``check(inputs)`` raises ``ValueError`` for what the schema cannot say (e.g. two maneuvers of
one name), so that a plan fails when it is given, not steps later.
"""

from __future__ import annotations

import copy
import math
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import jsonschema

MM = 1e-3
"""m per mm: step inputs and summaries are in millimetres, values in SI."""
MM3 = 1e-9
"""m^3 per mm^3."""
SURFACE_FORMATS = ("stl", "ply", "obj")
VOLUME_FORMATS = ("vtu",)


@dataclass(frozen=True)
class Artifact:
    """A downloadable mesh of a step's value.

    ``build(value, previous)`` (the step's value and the earlier steps' values by name)
    returns, for ``kind`` ``"surface"``, a ``trimesh.Trimesh`` (m), offered as STL, PLY and
    OBJ; for ``"volume"``, a ``meshio.Mesh`` (m), offered as VTU. Files are written in
    millimetres."""

    name: str
    kind: str
    description: str
    build: Callable[[Any, Mapping[str, Any]], Any]

    @property
    def formats(self) -> tuple[str, ...]:
        return SURFACE_FORMATS if self.kind == "surface" else VOLUME_FORMATS


@dataclass(frozen=True)
class StepSpec:
    name: str
    title: str
    heavy: bool
    input_schema: dict
    compute: Callable[[dict, Mapping[str, Any], Callable], Any]
    summarize: Callable[[Any], dict]
    artifacts: tuple[Artifact, ...] = ()
    check: Callable[[dict], None] | None = None
    as_computed: Callable[[dict], dict] | None = None
    """Recorded inputs with the values they were computed with filled in for inputs added
    since, whose default differs from what was done before them (None: nothing to fill)."""
    summary_as_now: Callable[[dict], dict] | None = None
    """A summary saved by an earlier version, in this version's keys and meanings (None:
    summaries have not changed)."""

    def recorded(self, inputs: dict) -> dict:
        """A record's inputs as they were computed (:attr:`as_computed`), e.g. for a plan file
        that is to replay as it was."""
        return inputs if self.as_computed is None else self.as_computed(inputs)

    def saved_summary(self, summary: dict) -> dict:
        """A record's saved summary as this version states it (:attr:`summary_as_now`)."""
        return summary if self.summary_as_now is None else self.summary_as_now(summary)

    def artifact(self, name: str) -> Artifact | None:
        return next((a for a in self.artifacts if a.name == name), None)

    def normalize(self, inputs: Any) -> dict:
        """Validated inputs with defaults filled in; raises ``ValueError`` naming the first
        problem (wrong type, missing field, out of range, unknown field, a number that is
        NaN or infinite, or what the step's own ``check`` finds, e.g. two maneuvers of one
        name), before any computation."""
        if not isinstance(inputs, dict):
            raise ValueError(
                f"inputs of step '{self.name}' must be a JSON object, got {_json_type(inputs)}"
            )
        bad = _non_finite(inputs)
        if bad is not None:  # NaN passes every schema bound (it fails every comparison)
            where, value = bad
            raise ValueError(
                f"inputs of step '{self.name}': {where}: {value} is not a finite number"
            )
        validator = jsonschema.Draft202012Validator(self.input_schema)
        error = jsonschema.exceptions.best_match(validator.iter_errors(inputs))
        if error is not None:
            where = "/".join(str(p) for p in error.absolute_path) or "(inputs)"
            raise ValueError(f"inputs of step '{self.name}': {where}: {error.message}")
        out = copy.deepcopy(inputs)
        for key, prop in self.input_schema.get("properties", {}).items():
            if key not in out and "default" in prop:
                out[key] = copy.deepcopy(prop["default"])
        if self.check is not None:
            try:
                self.check(out)
            except ValueError as exc:
                raise ValueError(f"inputs of step '{self.name}': {exc}") from None
        return out


def module_step(
    module_name: str, title: str, *, heavy: bool, artifacts: tuple[Artifact, ...] = ()
) -> StepSpec:
    """The :class:`StepSpec` of a step module, built at its end as
    ``STEP = module_step(__name__, title, heavy=...)``: the step is named after the module
    (``app.steps.<name>``, as :func:`app.steps.registry` finds it) and takes the module's
    ``INPUT_SCHEMA``, ``compute``, ``summarize`` and, if it has them, ``check`` and
    ``summary_as_now``."""
    module = sys.modules[module_name]
    return StepSpec(
        name=module_name.rpartition(".")[2],
        title=title,
        heavy=heavy,
        input_schema=module.INPUT_SCHEMA,
        compute=module.compute,
        summarize=module.summarize,
        artifacts=artifacts,
        check=getattr(module, "check", None),
        summary_as_now=getattr(module, "summary_as_now", None),
    )


def _non_finite(value: Any, where: str = "") -> tuple[str, float] | None:
    """(path, value) of the first NaN or infinite number in a JSON value, or None."""
    if isinstance(value, float) and not math.isfinite(value):
        return where or "(inputs)", value
    items = (
        value.items()
        if isinstance(value, dict)
        else enumerate(value)
        if isinstance(value, list)
        else ()
    )
    for key, item in items:
        found = _non_finite(item, f"{where}/{key}" if where else str(key))
        if found is not None:
            return found
    return None


def _json_type(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, int | float):
        return "a number"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, list):
        return "an array"
    return type(value).__name__
