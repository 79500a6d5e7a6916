"""Virtual suturing (paper, "Virtual suturing", Figure 6): point forces pull the wound walls
to a virtual plane, surface-only collision keeps them apart, virtual knots tie the edges, the
tissue settles under gravity and the remaining hole is closed.

Entry point: :func:`suture` (a generator of :class:`SutureFrame` ending in a
:class:`SutureResult`); the post-op model is :func:`sim.postop.build_postop`.
"""

from sim.suture.stream import SutureFrame, SutureParams, SutureResult, Wound, suture, wound_of

__all__ = ["SutureFrame", "SutureParams", "SutureResult", "Wound", "suture", "wound_of"]
