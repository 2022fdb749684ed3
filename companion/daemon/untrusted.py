"""Parsing what operators send over the control socket: YAML without aliases, bounded in size and depth.

``yaml.safe_load`` constructs no objects but still expands aliases by reference, so a few hundred bytes of
nested aliases ("billion laughs") become a structure whose traversal never ends; deep nesting exhausts the
recursion limit. Mission files never need either, so mission text from the socket is refused when it uses
an alias, nests deeper than :data:`MAX_DEPTH`, or is longer than :data:`MAX_MISSION_BYTES`.
"""

from __future__ import annotations

from typing import Any

import yaml
from yaml.composer import ComposerError

from companion.errors import MissionError

#: Longest mission text accepted from the socket (thousands of points; parsing takes < 1 s here).
MAX_MISSION_BYTES = 256 * 1024
#: Deepest nesting of lists/mappings accepted (a mission needs 3).
MAX_DEPTH = 32


class _StrictLoader(yaml.SafeLoader):
    """SafeLoader that refuses aliases and deep nesting while composing."""

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self._depth = 0

    def compose_node(self, parent: Any, index: Any) -> Any:
        if self.check_event(yaml.AliasEvent):
            mark = self.peek_event().start_mark  # type: ignore[no-untyped-call]
            raise ComposerError(None, None, "aliases (*name) are not accepted here", mark)
        self._depth += 1
        try:
            if self._depth > MAX_DEPTH:
                mark = self.peek_event().start_mark  # type: ignore[no-untyped-call]
                raise ComposerError(None, None, f"nested deeper than {MAX_DEPTH} levels", mark)
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1


def load_mission_yaml(text: str, source: str) -> Any:
    """Return the parsed YAML of mission text from an operator; MissionError naming what is refused."""
    size = len(text.encode("utf-8", errors="replace"))
    if size > MAX_MISSION_BYTES:
        raise MissionError(f"{source}: mission text of {size} bytes is larger than {MAX_MISSION_BYTES} bytes")
    loader: _StrictLoader | None = None
    try:
        loader = _StrictLoader(text)  # the reader already refuses control characters
        return loader.get_single_data()
    except yaml.YAMLError as exc:
        problem = getattr(exc, "problem", None) or exc
        mark = getattr(exc, "problem_mark", None)
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark is not None else ""
        raise MissionError(f"{source}: invalid YAML{where}: {problem}") from None
    except Exception as exc:  # PyYAML's constructors raise ValueError/AttributeError on bad tagged scalars
        raise MissionError(f"{source}: invalid YAML: {type(exc).__name__}: {exc}") from None
    finally:
        if loader is not None:
            loader.dispose()
