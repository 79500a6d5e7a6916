"""The plan's steps, in order. Each step is one module ``app/steps/<name>.py`` exposing
``STEP`` (a :class:`app.steps.spec.StepSpec`); adding a step is adding its module and its
name to :data:`STEP_MODULES`. A plan is always a prefix of this order."""

from __future__ import annotations

import importlib

from app.steps.spec import StepSpec

STEP_MODULES: tuple[str, ...] = (
    "preop",
    "delineation",
    "resection_volume",
    "resection",
    "suture",
    "postop",
    "maneuvers",
)


def registry() -> tuple[StepSpec, ...]:
    """The step specs in plan order."""
    return tuple(importlib.import_module(f"app.steps.{m}").STEP for m in STEP_MODULES)
