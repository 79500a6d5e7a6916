"""Errors of the virtual resection. Each is a :class:`ValueError` with a stable short ``code``
that the API reports; the message says what is wrong in words (millimetres where a person
reads a length)."""

from __future__ import annotations


class ResectionError(ValueError):
    """Base class: the resection cannot be built from this input. Nothing was changed."""

    code = "resection_error"


class TooFewPointsError(ResectionError):
    """The delineation chain has fewer than 3 points."""

    code = "too_few_points"


class PointOffSurfaceError(ResectionError):
    """A delineation point lies more than the snapping tolerance (2 mm) from the surface."""

    code = "point_off_surface"


class DegenerateChainError(ResectionError):
    """The chain has coincident points, is (nearly) collinear, or has no usable plane."""

    code = "degenerate_chain"


class SelfIntersectingChainError(ResectionError):
    """Two non-adjacent segments of the chain cross (seen along the chain's mean normal)."""

    code = "self_intersecting_chain"


class EmptySelectionError(ResectionError):
    """The chain encloses no surface face."""

    code = "empty_selection"


class SelectionTooLargeError(ResectionError):
    """The selected area covers more than half of the surface."""

    code = "selection_too_large"


class SelectionMismatchError(ResectionError):
    """A selection or volume is used with a surface it was not made from."""

    code = "selection_mismatch"


class ParameterRangeError(ResectionError):
    """A resection-volume parameter is outside its allowed range."""

    code = "parameter_out_of_range"


class InvalidVolumeError(ResectionError):
    """The resection volume is not a valid closed solid (e.g. dragged vertices fold it)."""

    code = "invalid_volume"


class VolumeMissesSurfaceError(ResectionError):
    """The resection volume does not overlap the tongue."""

    code = "volume_misses_surface"


class SurfaceSplitError(ResectionError):
    """Subtracting the volume would cut the tongue into more than one piece."""

    code = "surface_split"


class BooleanError(ResectionError):
    """manifold3d rejected an input mesh or produced an invalid result."""

    code = "boolean_failed"


class RevoxelizationError(ResectionError):
    """The resected surface cannot be voxelised with the requested element volume."""

    code = "revoxelization_failed"
