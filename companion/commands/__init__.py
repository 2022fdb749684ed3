"""Subcommands of the ``companion`` CLI, one module each (see :mod:`companion.cli`)."""
