"""Where a run's observer parameters and drift map come from: one typed options object.

``--params YAML`` overridden by ``--a``/``--tau``/``--noise-ratio``, and ``--drift-map`` /
``--map-in`` / ``--map-out``, as :class:`ParamOptions`. ``replay`` and ``plot`` build it from
their parsed command line (:meth:`ParamOptions.from_args`, the only place that reads an
``argparse.Namespace``), ``fleet`` from its :class:`~drift_observer.tools.fleet.FleetOptions`.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..core.params import Params, retired_warnings
from ..core.pipeline import MapConfig
from ..errors import CliError
from ..io.params_file import load_params_yaml, value_error

__all__ = ["ParamOptions", "reporting_retired"]

#: The retired-parameter warnings this process has printed (once per run).
_RETIRED_SAID: set[str] = set()


def _warning_line(text: str) -> None:
    print(f"warning: {text}", file=sys.stderr, flush=True)


def reporting_retired() -> contextlib.AbstractContextManager[None]:
    """Around the reading of ``--params``: a retired parameter set in it (a Python
    DeprecationWarning, hidden by default) is one ``warning:`` line on stderr, once per
    run."""
    return retired_warnings(_warning_line, _RETIRED_SAID)


@dataclass(frozen=True)
class ParamOptions:
    """The parameters file, its overrides and the drift map's switches of one run."""

    params: Path | None = None  # the node's params file
    a: float | None = None
    tau: float | None = None
    noise_ratio: float | None = None
    drift_map: bool = False
    map_in: Path | None = None
    map_out: Path | None = None

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> ParamOptions:
        """The options of a parsed command line (``--drift-map``, ``--map-in``, ``--map-out``
        are optional: a command without them has no map switches)."""
        return cls(params=args.params, a=args.a, tau=args.tau, noise_ratio=args.noise_ratio,
                   drift_map=bool(getattr(args, "drift_map", False)),
                   map_in=getattr(args, "map_in", None), map_out=getattr(args, "map_out", None))

    def load_params(self) -> Params:
        """``params`` overridden by ``a``/``tau``/``noise_ratio``, validated.

        Raises:
            InputError: a value outside its domain (naming the parameter); a params file that
                cannot be read raises what
                :func:`~drift_observer.io.params_file.load_params_yaml` raises.
        """
        values: dict[str, Any] = {}
        if self.params is not None:
            values.update(load_params_yaml(self.params))
        from_file = dict(values)
        for name, arg in (("a", self.a), ("tau", self.tau), ("noise_ratio", self.noise_ratio)):
            if arg is not None:
                values[name] = arg
                from_file.pop(name, None)
        try:
            with reporting_retired():
                return Params.create(**values)
        except ValueError as exc:
            raise value_error(exc, self.params, from_file) from None

    def map_config(self, params: Params) -> MapConfig | None:
        """The drift map's configuration if it is on (``drift_map.enabled``, ``drift_map`` or
        ``map_in``), from ``params``; else None (``map_out`` alone is an error)."""
        on = params.drift_map_enabled or self.drift_map or self.map_in is not None
        if not on:
            if self.map_out is not None:
                raise CliError("--map-out needs the drift map: add --drift-map (or --map-in, "
                               "or drift_map.enabled: true in --params)")
            return None
        return MapConfig.from_params(params)
