"""Virtual resection (paper, "Interactively defining a resection volume"): delineate an area on
the tongue surface, build the cone-like resection volume, subtract it.

Typical use (UI and API alike)::

    index = surface_index(surface)                      # once per surface
    selection = delineate(surface, clicked_points, index)
    volume = resection_volume(surface, selection, ResectionParams(apex_depth=0.012))
    result = resect(surface, volume, 16e-9, reference_attachments(), field)
"""

from sim.resection.delineation import Selection, SurfaceIndex, delineate, surface_index
from sim.resection.errors import (
    BooleanError,
    DegenerateChainError,
    EmptySelectionError,
    InvalidVolumeError,
    ParameterRangeError,
    PointOffSurfaceError,
    ResectionError,
    RevoxelizationError,
    SelectionMismatchError,
    SelectionTooLargeError,
    SelfIntersectingChainError,
    SurfaceSplitError,
    TooFewPointsError,
    VolumeMissesSurfaceError,
)
from sim.resection.lateral_border import lateral_border_chain
from sim.resection.subtract import Resection, midline_crossing, resect, wound_openings
from sim.resection.volume import (
    PARAMETER_RANGES,
    ClosureLine,
    ResectionParams,
    ResectionVolume,
    dragged_apex,
    dragged_halfway,
    resection_volume,
)

__all__ = [
    "PARAMETER_RANGES",
    "BooleanError",
    "ClosureLine",
    "DegenerateChainError",
    "EmptySelectionError",
    "InvalidVolumeError",
    "ParameterRangeError",
    "PointOffSurfaceError",
    "Resection",
    "ResectionError",
    "ResectionParams",
    "ResectionVolume",
    "RevoxelizationError",
    "Selection",
    "SelectionMismatchError",
    "SelectionTooLargeError",
    "SelfIntersectingChainError",
    "SurfaceIndex",
    "SurfaceSplitError",
    "TooFewPointsError",
    "VolumeMissesSurfaceError",
    "delineate",
    "dragged_apex",
    "dragged_halfway",
    "lateral_border_chain",
    "midline_crossing",
    "resect",
    "resection_volume",
    "surface_index",
    "wound_openings",
]
