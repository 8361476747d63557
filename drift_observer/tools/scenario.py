"""The scenario a synthetic bag records (``synth``), read back by the tools: the one reader of
the bag's ``custom_data`` entry :data:`~drift_observer.io.bags.SCENARIO_KEY` for ``replay``
(the true map to score the learned one against) and ``plot`` (the true map beside it).

A scenario that is missing or does not parse is no scenario (None): the tools then show and
score what they can without it. :func:`drift_observer.io.bags.read_scenario` is the strict
reader of a bag path (one line naming the file when it does not parse).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from ..io.bags import SCENARIO_KEY
from ..io.safe_read import parse_json

__all__ = ["scenario_in"]


def scenario_in(custom_data: Mapping[str, str]) -> dict[str, Any] | None:
    """The scenario in a bag's ``custom_data``, or None (none, or not a JSON object)."""
    text = custom_data.get(SCENARIO_KEY)
    if text is None:
        return None
    try:
        doc = parse_json(text, SCENARIO_KEY)  # depth, size and integers capped
    except ValueError:
        return None
    return doc if isinstance(doc, dict) else None
