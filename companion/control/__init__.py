"""Pure trajectory-tracking laws: the paper's (eq. 3-9) and the full-order law through eq. 2."""

from companion.control.command import AttitudeThrustCommand, ControlLaw, Limits, limit_tilt
from companion.control.full_order import FullOrderGains, FullOrderLaw
from companion.control.paper import PaperGains, PaperLaw
from companion.control.thrust import HoverThrustEstimate, HoverThrustEstimator, ThrustMap

__all__ = [
    "AttitudeThrustCommand",
    "ControlLaw",
    "FullOrderGains",
    "FullOrderLaw",
    "HoverThrustEstimate",
    "HoverThrustEstimator",
    "Limits",
    "PaperGains",
    "PaperLaw",
    "ThrustMap",
    "limit_tilt",
]
