"""matplotlib's pyplot with the Agg backend (files only, no display), the ``plot`` extra:
imported through :func:`~drift_observer.errors.import_extra` (one line when it is missing)."""

from __future__ import annotations

from typing import Any

from ..errors import import_extra

__all__ = ["pyplot"]


def pyplot(what: str) -> Any:
    """``matplotlib.pyplot`` on the Agg backend; ``what`` names the feature in the message of
    a missing extra (:class:`~drift_observer.errors.MissingExtraError`)."""
    matplotlib = import_extra("matplotlib", "plot", what)
    matplotlib.use("Agg", force=True)
    return import_extra("matplotlib.pyplot", "plot", what, "matplotlib")
