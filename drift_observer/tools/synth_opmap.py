r"""The ``op-map`` synthetic bench (docs/drift-map.md): an operating-point-dependent drift.

The engine dwells at operating points of the map grid (speed ``n`` × fuel mass ``m_f``) with
linear ramps between them; the drift the model carries depends on the operating point, plus a
slow ageing common to all points::

    θ(t) = Θ(n(t), m_f(t)) + ageing_rate · (t - start) / 3600                 (ppm)

    Θ(n, m_f) = A [k0 + k1 (2s - 1) + k2 (2u - 1) + k3 (2s - 1)(2u - 1)
                   + k4 sin(π s) sin(π u)]                                    (smooth, curved)

with ``s``, ``u`` the speed and fuel mass scaled to [0, 1] over the grid (clamped), ``A`` =
``map_amplitude`` and ``k0..k4`` drawn uniformly from [-0.5, 0.5] by the seed. Between the
nodes Θ is not bilinear (the ``sin·sin`` term), so a bilinear map is exact only at its nodes.
The true NOx depends on the operating point (plus a few ppm of texture so the model is not
constant in a dwell); the model is ``truth - θ + noise`` (θ is the observer's drift,
``truth = model + θ``); the sensor is synth's (pure delay ``tau``, first-order lag ``a``, noise,
warm-up NaN, jitter).

:class:`OpMapSignals` is the signal model (functions of the time since the start); the bag is
written by :mod:`drift_observer.tools.synth` like every scenario. What it records in the bag's
``custom_data`` (:data:`~drift_observer.io.bags.SCENARIO_KEY`) besides synth's fields (and
``op_map``, these options): ``map_model`` (the form of Θ and its coefficients), ``true_map``
(``speed_breakpoints``, ``fuel_breakpoints``, ``values``: Θ at the nodes, rows per speed
breakpoint, without ageing), ``ageing`` (the law and its rate) and ``op_schedule`` (the knots
``[t_rel, speed, fuel]`` of the operating-point path; a dwell is two knots at the same point).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..core.drift_map import (
    DEFAULT_FUEL_BREAKPOINTS,
    DEFAULT_SPEED_BREAKPOINTS,
    validate_breakpoints,
)
from ..core.units import FloatArray

__all__ = ["OpMapOptions", "OpMapSignals", "true_map_values"]


@dataclass
class OpMapOptions:
    """Parameters of the ``op-map`` bench (recorded in the bag)."""

    speed_breakpoints: list[float] = field(default_factory=lambda: list(DEFAULT_SPEED_BREAKPOINTS))
    fuel_breakpoints: list[float] = field(default_factory=lambda: list(DEFAULT_FUEL_BREAKPOINTS))
    dwell_min: float = 8.0  # s
    dwell_max: float = 15.0  # s
    ramp_min: float = 1.0  # s
    ramp_max: float = 3.0  # s
    map_amplitude: float = 20.0  # ppm, A
    ageing_rate: float = 10.0  # ppm per hour
    coefficients: list[float] = field(default_factory=list)  # k0..k4; [] = drawn by the seed

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first option out of its domain."""
        validate_breakpoints("speed_breakpoints", self.speed_breakpoints)
        validate_breakpoints("fuel_breakpoints", self.fuel_breakpoints)
        for name in ("dwell_min", "ramp_min"):
            v = getattr(self, name)
            if not (0.0 < v < math.inf):
                raise ValueError(f"{name} must be in (0, inf) s, got {v!r}")
        for lo, hi in (("dwell_min", "dwell_max"), ("ramp_min", "ramp_max")):
            if not (getattr(self, lo) <= getattr(self, hi) < math.inf):
                raise ValueError(f"{hi} must be in [{lo}, inf) s, got {getattr(self, hi)!r}")
        if not (0.0 <= self.map_amplitude < math.inf):
            raise ValueError(f"map_amplitude must be in [0, inf) ppm, got {self.map_amplitude!r}")
        if not math.isfinite(self.ageing_rate):
            raise ValueError(f"ageing_rate must be finite (ppm/h), got {self.ageing_rate!r}")
        if self.coefficients and (
            len(self.coefficients) != 5 or not all(math.isfinite(c) for c in self.coefficients)
        ):
            raise ValueError(f"coefficients must be 5 finite numbers, got {self.coefficients!r}")


def _scaled(x: FloatArray, bp: list[float]) -> FloatArray:
    out: FloatArray = np.clip((x - bp[0]) / (bp[-1] - bp[0]), 0.0, 1.0)
    return out


def _theta_map(
    speed: FloatArray, fuel: FloatArray, opt: OpMapOptions
) -> FloatArray:
    """Θ(n, m_f) of the module docstring (no ageing)."""
    s = _scaled(speed, opt.speed_breakpoints)
    u = _scaled(fuel, opt.fuel_breakpoints)
    k0, k1, k2, k3, k4 = opt.coefficients
    xs, xu = 2.0 * s - 1.0, 2.0 * u - 1.0
    out: FloatArray = opt.map_amplitude * (
        k0 + k1 * xs + k2 * xu + k3 * xs * xu + k4 * np.sin(np.pi * s) * np.sin(np.pi * u)
    )
    return out


def true_map_values(opt: OpMapOptions) -> FloatArray:
    """Θ at the grid nodes, speed-major (shape ``(len(speed_bp), len(fuel_bp))``)."""
    n = np.asarray(opt.speed_breakpoints, dtype=np.float64)[:, None]
    f = np.asarray(opt.fuel_breakpoints, dtype=np.float64)[None, :]
    return _theta_map(np.broadcast_to(n, (n.size, f.size)), np.broadcast_to(f, (n.size, f.size)),
                      opt)


def _schedule(
    duration: float, opt: OpMapOptions, rng: np.random.Generator
) -> list[list[float]]:
    """Knots ``[t_rel, speed, fuel]``: dwells at random grid nodes (each different from the
    previous one), linear ramps between them, covering ``[0, duration]``."""
    sbp, fbp = opt.speed_breakpoints, opt.fuel_breakpoints
    cur = (int(rng.integers(len(sbp))), int(rng.integers(len(fbp))))
    t = 0.0
    knots = [[0.0, sbp[cur[0]], fbp[cur[1]]]]
    while True:
        t += float(rng.uniform(opt.dwell_min, opt.dwell_max))
        knots.append([t, sbp[cur[0]], fbp[cur[1]]])
        if t >= duration:
            return knots
        nxt = cur
        while nxt == cur:
            nxt = (int(rng.integers(len(sbp))), int(rng.integers(len(fbp))))
        t += float(rng.uniform(opt.ramp_min, opt.ramp_max))
        knots.append([t, sbp[nxt[0]], fbp[nxt[1]]])
        cur = nxt


class OpMapSignals:
    """Truth, drift and operating point of the ``op-map`` bench as functions of the time since
    the start (s), deterministic in ``rng``'s state.

    Args:
        duration: s.
        opt: the bench's options (``coefficients`` are drawn and stored if empty).
        rng: the scenario's generator (draws: coefficients, schedule, texture phases).
    """

    def __init__(self, duration: float, opt: OpMapOptions, rng: np.random.Generator) -> None:
        opt.validate()
        if not opt.coefficients:
            opt.coefficients = [float(c) for c in rng.uniform(-0.5, 0.5, 5)]
        self.opt = opt
        self.schedule = _schedule(duration, opt, rng)
        k = np.array(self.schedule, dtype=np.float64)
        self._kt, self._ks, self._kf = k[:, 0], k[:, 1], k[:, 2]
        self._phases = rng.uniform(0.0, 2.0 * math.pi, 2)

    def engine(self, t_rel: FloatArray) -> tuple[FloatArray, FloatArray]:
        """True engine speed (rpm) and fuel mass (mg/stroke)."""
        sp: FloatArray = np.interp(t_rel, self._kt, self._ks)
        fu: FloatArray = np.interp(t_rel, self._kt, self._kf)
        return sp, fu

    def ageing(self, t_rel: FloatArray) -> FloatArray:
        """Ageing part of the drift (ppm)."""
        out: FloatArray = self.opt.ageing_rate * np.asarray(t_rel, dtype=np.float64) / 3600.0
        return out

    def drift(self, t_rel: FloatArray) -> FloatArray:
        """θ(t) = Θ(n(t), m_f(t)) + ageing (ppm)."""
        sp, fu = self.engine(t_rel)
        out: FloatArray = _theta_map(sp, fu, self.opt) + self.ageing(t_rel)
        return out

    def truth(self, t_rel: FloatArray) -> FloatArray:
        """True NOx (ppm): rises with fuel mass and speed, plus 2 x 3 ppm of texture."""
        sp, fu = self.engine(t_rel)
        texture = sum(
            3.0 * np.sin(2.0 * np.pi * t_rel / p + ph)
            for p, ph in zip((5.3, 11.7), self._phases.tolist())
        )
        out: FloatArray = 60.0 + 6.0 * fu * np.sqrt(sp / 1500.0) + texture
        return out

    def info(self) -> dict[str, Any]:
        """What the bag records besides synth's fields (module docstring)."""
        o = self.opt
        return {
            "map_model": {
                "form": "A [k0 + k1 (2s-1) + k2 (2u-1) + k3 (2s-1)(2u-1) + "
                        "k4 sin(pi s) sin(pi u)], s, u = speed, fuel scaled to [0, 1] on the grid",
                "A": o.map_amplitude, "k": list(o.coefficients),
            },
            "true_map": {
                "speed_breakpoints": list(o.speed_breakpoints),
                "fuel_breakpoints": list(o.fuel_breakpoints),
                "values": true_map_values(o).tolist(),
                "meaning": "theta at the nodes without ageing; true drift = "
                           "Theta(n, m_f) + ageing (not bilinear between nodes)",
            },
            "ageing": {"form": "rate * (t - start) / 3600", "rate": o.ageing_rate,
                       "unit": "ppm/h"},
            "op_schedule": self.schedule,
        }
