"""companion: flight-control daemon for a PX4 companion computer.

The pure core (importable without I/O): :mod:`companion.frames`, :mod:`companion.dynamics`,
:mod:`companion.planning`, :mod:`companion.estimation`, :mod:`companion.control`.
"""

__version__ = "0.1.0"
