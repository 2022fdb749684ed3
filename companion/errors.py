"""Exceptions raised by companion; each also subclasses the built-in it refines."""

from __future__ import annotations


class CompanionError(Exception):
    """Base class of every error companion raises on purpose."""


class ConfigError(CompanionError, ValueError):
    """A configuration or scenario file is invalid; the message names the key path and the value."""


class MissionError(CompanionError, ValueError):
    """A mission is infeasible or malformed; the message names the corner or point and what would fit."""


class LinkError(CompanionError, ConnectionError):
    """The MAVLink link failed: bad connection string, transport error or a refused command."""


class VisionError(CompanionError, RuntimeError):
    """A camera or calibration could not be opened or read."""
