"""Pure route planning: references the controller tracks (no I/O)."""

from companion.planning.reference import (
    HoverReference,
    Phase,
    ReferenceSample,
    ReferenceTrajectory,
    StepReference,
)
from companion.planning.route import Corner, Route, RouteParams, RouteSamples, YawMode, plan_route

__all__ = [
    "Corner",
    "HoverReference",
    "Phase",
    "ReferenceSample",
    "ReferenceTrajectory",
    "Route",
    "RouteParams",
    "RouteSamples",
    "StepReference",
    "YawMode",
    "plan_route",
]
