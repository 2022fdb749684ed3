"""Pure route planning: references the controller tracks (no I/O)."""

from companion.planning.reference import (
    HoverReference,
    Phase,
    ReferenceSample,
    ReferenceTrajectory,
    StepReference,
)

__all__ = ["HoverReference", "Phase", "ReferenceSample", "ReferenceTrajectory", "StepReference"]
