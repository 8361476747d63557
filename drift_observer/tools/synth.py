"""Synthetic engine-bench bags with ground truth (the command is :mod:`.synth_cli`).

Signals (all std_msgs/Float64, topics relative like the node's):

* ``nox/truth``: true NOx (ppm) at the model's timestamps.
* ``nox/model``: truth (no lag) - a slowly varying drift θ that changes sign + white noise.
  θ follows the observer's convention (``truth = model + θ``): it is what the observer's
  θ̂ should converge to.
* ``nox/sensor``: truth through the paper's sensor model, a pure delay ``tau`` and a first-order
  lag whose discrete pole at ``sample_period`` is ``a`` (continuous time constant
  ``T = -sample_period / ln a``), simulated on a fine grid, plus white noise; NaN during the
  heating warm-up.
* ``nox/true_drift``: θ, on the filter's step grid.
* ``engine/speed`` (rpm) and ``engine/fuel_mass`` (mg/stroke).

Scenarios: ``soi-steps`` (the paper's Fig. 7: start-of-injection steps at constant speed and
load, NOx jumping instantly), ``eudc`` (Fig. 8: the NEDC extra-urban driving cycle's speed
profile through a simple vehicle/engine model to a plausible NOx) and ``op-map`` (docs/drift-map.md:
dwells at the drift map's grid points with ramps between them, a drift that depends on the
operating point plus slow ageing; the true map in custom_data, see
:mod:`drift_observer.tools.synth_opmap`). Timestamps carry jitter. The
bag is a deterministic function of the arguments (seed included). The scenario's parameters and
the true ``a``, ``tau`` and drift are stored as JSON in the bag's custom_data under
:data:`~drift_observer.io.bags.SCENARIO_KEY`; read them back with :func:`read_scenario`.

The signals are generated segment by segment, so memory stays flat in the duration. Sizes
are checked before anything is allocated: at most :data:`MAX_MESSAGES` messages,
:data:`MAX_GRID_POINTS` points of the sensor's simulation grid and :data:`MAX_SOI_STEPS`
SOI steps; a scenario beyond them is refused with one line.

A scenario is a :class:`ScenarioKind` registered in :data:`SCENARIO_KINDS` (its truth and
operating point as functions of time, and optionally its own drift); the sensor model, noise,
jitter and the bag layout are common to all.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np

from ..core._iir import lfilter
from ..core.estimator import tau_to_steps
from ..core.topics import (
    FUEL_TOPIC,
    MODEL_TOPIC,
    SENSOR_TOPIC,
    SPEED_TOPIC,
    TRUE_DRIFT_TOPIC,
    TRUTH_TOPIC,
)
from ..core.units import NS_PER_S, FloatArray, Int64Array
from ..io.bags import SCENARIO_KEY, BagWriter, Series, read_scenario
from .synth_opmap import OpMapOptions, OpMapSignals
from .synth_sensor import EventSensor, check_sensor_timing

__all__ = [
    "EUDC_PROFILE",
    "FUEL_TOPIC",
    "MAX_GRID_POINTS",
    "MAX_MESSAGES",
    "MAX_SOI_STEPS",
    "SCENARIOS",
    "SCENARIO_KINDS",
    "SPEED_TOPIC",
    "TRUE_DRIFT_TOPIC",
    "Scenario",
    "ScenarioKind",
    "read_scenario",
    "write_scenario_bag",
]

#: NEDC extra-urban segment (EUDC, UN ECE R83): (time s, vehicle speed km/h) knots, 400 s.
EUDC_PROFILE: tuple[tuple[float, float], ...] = (
    (0, 0), (20, 0), (61, 70), (111, 70), (119, 50), (188, 50), (201, 70), (251, 70),
    (286, 100), (316, 100), (336, 120), (346, 120), (362, 80), (370, 50), (380, 0), (400, 0),
)

#: Most messages a synthetic bag may hold (all topics).
MAX_MESSAGES = 1_000_000_000
#: Most points of the fine grid the sensor is simulated on (whole run).
MAX_GRID_POINTS = 1_000_000_000
#: Most SOI steps of a soi-steps schedule.
MAX_SOI_STEPS = 1_000_000
_SEGMENT_S = 200.0  # generation segment (s): bounds memory ...
_SEGMENT_POINTS = 2_000_000  # ... and so does this cap on grid points / messages per topic
_MARGIN_S = 1.0  # s of fine grid beyond a segment: covers jittered sensor stamps


@dataclass
class Scenario:
    """All parameters of a synthetic bench run (recorded in the bag as JSON)."""

    scenario: str = "soi-steps"
    duration: float = 120.0
    seed: int = 0
    start: float = 1_700_000_000.0  # s, first timestamp (sim time)
    model_rate: float = 100.0
    sensor_rate: float = 10.0
    engine_rate: float = 10.0
    sample_period: float = 0.1  # the node's; a is the sensor pole at this period
    a: float = 0.9
    tau: float = 0.75
    model_noise: float = math.nan  # ppm, std; NaN = the scenario's (4; op-map 1)
    sensor_noise: float = 4.0  # ppm, std
    drift_amplitude: float = 40.0  # ppm
    drift_period: float = 0.0  # s; 0 = random in [0.8, 1.2] x duration (>= 60 s)
    drift_phase: float = math.nan  # rad; NaN = random
    drift_offset: float = 0.0  # ppm added to the drift (an aged sensor: synth --fleet)
    warmup: float = 10.0  # s of NaN sensor output at the start
    jitter: float = 0.002  # s, std of timestamp jitter (clipped to 0.4 periods)
    #: "fine": the lag simulated on a fine grid of the truth, stamps jittered by ``jitter``;
    #: "events": the paper's model exactly, at the sensor's own times (synth_sensor.py).
    sensor_timing: str = "fine"
    sensor_phase: float = 0.0  # s, in [0, 1 / sensor_rate); "events" only
    sensor_jitter: float = 0.0  # s, std of the sensor stamps' jitter; "events" only
    step_period: float = 8.0  # s between SOI steps (soi-steps)
    soi_schedule: list[list[float]] = field(default_factory=list)  # [t_rel, soi, nox]
    #: op-map: :class:`~drift_observer.tools.synth_opmap.OpMapOptions` fields to override.
    op_map: dict[str, object] = field(default_factory=dict)

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first parameter out of its domain (after filling in
        the scenario's defaults for parameters left NaN)."""
        if self.scenario not in SCENARIO_KINDS:
            raise ValueError(f"scenario must be one of {', '.join(SCENARIO_KINDS)}")
        kind = SCENARIO_KINDS[self.scenario]
        if isinstance(self.model_noise, float) and math.isnan(self.model_noise):
            self.model_noise = kind.default_model_noise
        positive = ("duration", "sample_period", "step_period")
        for name in positive:
            v = getattr(self, name)
            if not (0.0 < v < math.inf):
                raise ValueError(f"{name} must be in (0, inf), got {v!r}")
        if not math.isfinite(self.drift_offset):
            raise ValueError(f"drift_offset must be finite, got {self.drift_offset!r}")
        for name in ("model_noise", "sensor_noise", "drift_amplitude", "drift_period",
                     "warmup", "jitter", "tau"):
            v = getattr(self, name)
            if not (0.0 <= v < math.inf):
                raise ValueError(f"{name} must be in [0, inf), got {v!r}")
        for name in ("model_rate", "sensor_rate", "engine_rate"):
            v = getattr(self, name)
            if not (1.0 <= v <= 100_000.0):
                raise ValueError(f"{name} must be in [1, 100000] Hz, got {v!r}")
        if not (0.0 < self.a < 1.0):
            raise ValueError(f"a must be in (0, 1) for a simulated sensor, got {self.a!r}")
        check_sensor_timing(self.sensor_timing, self.sensor_rate, self.sensor_phase,
                            self.sensor_jitter)
        if not (0.0 <= self.start < 9e9):
            raise ValueError(f"start must be in [0, 9e9) s, got {self.start!r}")
        if not (0 <= self.seed < 2**63):
            raise ValueError(f"seed must be in [0, 2^63), got {self.seed!r}")
        if self.sample_period < 1e-9:
            raise ValueError(f"sample_period must be at least 1 ns, got {self.sample_period!r}")
        if self.start + self.duration >= 9e9:
            raise ValueError("start + duration must be below 9e9 s (log times are int64 ns)")
        self._check_sizes()
        SCENARIO_KINDS[self.scenario].check(self)

    def _check_sizes(self) -> None:
        """Refuse, before anything is allocated, a run beyond the work limits."""
        per_s = 2 * self.model_rate + self.sensor_rate + 2 * self.engine_rate
        messages = self.duration * per_s + self.duration / self.sample_period
        if messages > MAX_MESSAGES:
            raise ValueError(
                f"{messages:.3g} messages ({self.duration:g} s of {per_s:g} messages/s and one "
                f"per sample_period of {self.sample_period:g} s), at most {MAX_MESSAGES:.0e}"
            )
        points = (self.duration + 1.0 + _MARGIN_S) / self.fine_dt
        if points > MAX_GRID_POINTS:
            raise ValueError(
                f"the sensor simulation needs a {self.fine_dt:.3g} s grid (sample_period / 20, "
                f"rates / 10): {points:.3g} points for {self.duration:g} s, at most "
                f"{MAX_GRID_POINTS:.0e}; use a longer sample_period or a shorter duration"
            )

    @property
    def fine_dt(self) -> float:
        """Step (s) of the grid the sensor's lag is simulated on."""
        return min(1e-3, 0.1 / max(self.model_rate, self.sensor_rate), self.sample_period / 20.0)

    @property
    def time_constant(self) -> float:
        """Continuous sensor time constant ``T = -sample_period / ln(a)`` (s)."""
        return -self.sample_period / math.log(self.a)


# ----------------------------------------------------------------------------- signals


def _eudc_speed(t_rel: FloatArray) -> FloatArray:
    """Vehicle speed (km/h) of the EUDC, repeated for durations beyond 400 s."""
    kt = np.array([k[0] for k in EUDC_PROFILE])
    kv = np.array([k[1] for k in EUDC_PROFILE])
    out: FloatArray = np.interp(np.mod(t_rel, kt[-1]), kt, kv)
    return out


def _eudc_engine(t_rel: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Engine speed (rpm) and fuel mass (mg/stroke) of a 1.5 t car on the EUDC."""
    v_kmh = _eudc_speed(t_rel)
    acc = (_eudc_speed(t_rel + 0.5) - _eudc_speed(t_rel - 0.5)) / 3.6  # m/s^2
    v = v_kmh / 3.6
    gear_rpm_per_kmh = np.select(
        [v_kmh < 15, v_kmh < 35, v_kmh < 55, v_kmh < 80], [95.0, 55.0, 40.0, 31.0], 25.0
    )
    rpm = np.maximum(800.0, v_kmh * gear_rpm_per_kmh)
    force = 1500.0 * acc + 0.012 * 1500.0 * 9.81 + 0.5 * 1.2 * 0.7 * v * v
    power_kw = np.maximum(force * v / 1000.0, 0.0)
    fuel_g_s = power_kw / (0.36 * 43.0)  # efficiency x LHV (MJ/kg) -> g/s per kW
    strokes_per_s = rpm / 120.0 * 4.0  # 4-cylinder four-stroke
    fuel = 4.0 + 1000.0 * fuel_g_s / strokes_per_s
    return rpm, fuel


def _eudc_nox(t_rel: FloatArray, seed_phases: FloatArray) -> FloatArray:
    rpm, fuel = _eudc_engine(t_rel)
    base = 60.0 + 22.0 * fuel * (rpm / 2000.0) ** 0.5
    texture = sum(
        6.0 * np.sin(2 * np.pi * t_rel / p + ph)
        for p, ph in zip((7.3, 13.1, 29.7), seed_phases.tolist())
    )
    out: FloatArray = np.maximum(base + texture, 5.0)
    return out


def _soi_nox(soi: FloatArray) -> FloatArray:
    """Steady NOx (ppm) vs start of injection (deg ATDC) at 1800 rpm, 25 mg/stroke."""
    out: FloatArray = 350.0 * np.exp(-0.09 * (soi + 6.0))
    return out


def _next_soi(prev: float, rng: np.random.Generator) -> float:
    """A new SOI at least 3 degrees from ``prev`` (rejection sampling, bounded)."""
    for _ in range(1000):
        nxt = float(rng.integers(-12, 1))
        if abs(nxt - prev) >= 3.0:
            return nxt
    return -12.0 if prev > -6.0 else 0.0  # never reached in practice (p < 1e-100)


def _soi_schedule(sc: Scenario, rng: np.random.Generator) -> list[list[float]]:
    n = math.ceil(sc.duration / sc.step_period) + 1
    soi = [-6.0]
    for _ in range(1, n):
        soi.append(_next_soi(soi[-1], rng))
    return [
        [i * sc.step_period, s, float(_soi_nox(np.array([s]))[0])] for i, s in enumerate(soi)
    ]


class ScenarioKind:
    """A scenario: the true NOx and the operating point as functions of time since start.

    Subclass, set the class attributes, override :meth:`truth` and :meth:`engine` (and
    :meth:`prepare`/:meth:`check` if the scenario has its own parameters), and register it in
    :data:`SCENARIO_KINDS`.
    """

    name: ClassVar[str] = ""
    help: ClassVar[str] = ""
    default_duration: ClassVar[float] = 120.0
    default_model_noise: ClassVar[float] = 4.0  # ppm

    def __init__(self, sc: Scenario, phases: FloatArray) -> None:
        self.sc = sc
        self.phases = phases  # three random phases every scenario draws (texture, if any)

    @classmethod
    def check(cls, sc: Scenario) -> None:
        """Raise ``ValueError`` for parameters this scenario cannot run with."""

    def prepare(self, rng: np.random.Generator) -> None:
        """Draw the scenario's random parts (after the common ones; keeps bags per seed)."""

    def truth(self, t_rel: FloatArray) -> FloatArray:
        raise NotImplementedError

    def engine(self, t_rel: FloatArray) -> tuple[FloatArray, FloatArray]:
        raise NotImplementedError

    def drift(self, t_rel: FloatArray) -> FloatArray | None:
        """The scenario's own drift θ(t), or None for the common slow sine."""
        return None

    def info(self) -> dict[str, object]:
        """Fields the bag records besides the common ones (a ``drift`` entry replaces the
        sine's)."""
        return {}


class _SoiSteps(ScenarioKind):
    name = "soi-steps"
    help = "Fig. 7: start-of-injection steps at constant speed and load"
    default_duration = 120.0

    @classmethod
    def check(cls, sc: Scenario) -> None:
        steps = sc.duration / sc.step_period + 1
        if steps > MAX_SOI_STEPS:
            raise ValueError(f"duration / step_period gives {steps:.3g} SOI steps, at most "
                             f"{MAX_SOI_STEPS:.0e}")

    def prepare(self, rng: np.random.Generator) -> None:
        sc = self.sc
        sc.soi_schedule = _soi_schedule(sc, rng)
        self._st = np.array([s[0] for s in sc.soi_schedule])
        self._sn = np.array([s[2] for s in sc.soi_schedule])

    def truth(self, t_rel: FloatArray) -> FloatArray:
        idx = np.clip(np.searchsorted(self._st, t_rel, side="right") - 1, 0, None)
        out: FloatArray = self._sn[idx]
        return out

    def engine(self, t_rel: FloatArray) -> tuple[FloatArray, FloatArray]:
        return np.full(t_rel.shape, 1800.0), np.full(t_rel.shape, 25.0)


class _Eudc(ScenarioKind):
    name = "eudc"
    help = "Fig. 8: the NEDC extra-urban driving cycle"
    default_duration = 400.0  # one cycle

    def truth(self, t_rel: FloatArray) -> FloatArray:
        return _eudc_nox(t_rel, self.phases)

    def engine(self, t_rel: FloatArray) -> tuple[FloatArray, FloatArray]:
        return _eudc_engine(t_rel)


class _OpMap(ScenarioKind):
    name = "op-map"
    help = ("the drift map's bench: dwells at grid points, ramps, a drift that depends on "
            "the operating point plus ageing")
    default_duration = 1200.0
    # A NOx model's error is mostly its drift; white noise of 1 ppm keeps the bench about
    # the drift (4 ppm, the other benches' value, floors both estimates alike).
    default_model_noise = 1.0

    @classmethod
    def check(cls, sc: Scenario) -> None:
        cls._options(sc).validate()

    @staticmethod
    def _options(sc: Scenario) -> OpMapOptions:
        try:
            return OpMapOptions(**sc.op_map)  # type: ignore[arg-type]
        except TypeError as exc:
            raise ValueError(f"op_map: {exc}") from None

    def prepare(self, rng: np.random.Generator) -> None:
        opt = self._options(self.sc)
        self.sig = OpMapSignals(self.sc.duration, opt, rng)
        self.sc.op_map = {k: v for k, v in asdict(opt).items()}  # recorded, coefficients drawn

    def truth(self, t_rel: FloatArray) -> FloatArray:
        return self.sig.truth(t_rel)

    def engine(self, t_rel: FloatArray) -> tuple[FloatArray, FloatArray]:
        return self.sig.engine(t_rel)

    def drift(self, t_rel: FloatArray) -> FloatArray | None:
        return self.sig.drift(t_rel)

    def info(self) -> dict[str, object]:
        out = self.sig.info()
        out["drift"] = {
            "form": "Theta(speed, fuel) + ageing (see map_model, true_map and ageing)",
            "meaning": "theta = truth - model (without noise), the observer's drift",
            "topic": TRUE_DRIFT_TOPIC,
        }
        return out


#: Every scenario by name (``--scenario``).
SCENARIO_KINDS: dict[str, type[ScenarioKind]] = {
    k.name: k for k in (_SoiSteps, _Eudc, _OpMap)
}
SCENARIOS = tuple(SCENARIO_KINDS)


class _Signals:
    """Truth, drift and operating point of a scenario as functions of time since start."""

    def __init__(self, sc: Scenario, rng: np.random.Generator) -> None:
        self.sc = sc
        if sc.drift_period <= 0.0:
            sc.drift_period = max(60.0, sc.duration) * float(rng.uniform(0.8, 1.2))
        if not math.isfinite(sc.drift_phase):
            sc.drift_phase = float(rng.uniform(0.0, 2.0 * math.pi))
        phases = rng.uniform(0.0, 2.0 * math.pi, 3)
        self.kind = SCENARIO_KINDS[sc.scenario](sc, phases)
        self.kind.prepare(rng)

    def truth(self, t_rel: FloatArray) -> FloatArray:
        return self.kind.truth(t_rel)

    def drift(self, t_rel: FloatArray) -> FloatArray:
        own = self.kind.drift(t_rel)
        sc = self.sc
        if own is not None:
            return own + sc.drift_offset if sc.drift_offset else own
        out: FloatArray = sc.drift_offset + sc.drift_amplitude * np.sin(
            2.0 * np.pi * t_rel / sc.drift_period + sc.drift_phase
        )
        return out

    def engine(self, t_rel: FloatArray) -> tuple[FloatArray, FloatArray]:
        return self.kind.engine(t_rel)


def _stamps(
    i0: int, i1: int, rate: float, jitter: float, rng: np.random.Generator
) -> FloatArray:
    """Jittered sample times (s since start) of samples ``i0 .. i1-1`` of a ``rate`` stream."""
    nominal = np.arange(i0, i1, dtype=np.float64) / rate
    if jitter <= 0.0:
        return nominal
    lim = 0.4 / rate
    out: FloatArray = nominal + np.clip(rng.normal(0.0, jitter, nominal.size), -lim, lim)
    return out


def _ns(start_ns: int, t_rel: FloatArray) -> Int64Array:
    return start_ns + np.round(t_rel * NS_PER_S).astype(np.int64)


class _Generator:
    """The bag of a scenario, segment by segment (memory flat in the duration)."""

    def __init__(self, sc: Scenario) -> None:
        self.sc = sc
        self.rng = np.random.default_rng(sc.seed)
        self.sig = _Signals(sc, self.rng)
        self.start_ns = round(sc.start * NS_PER_S)
        self.fine_dt = sc.fine_dt
        self.e = math.exp(-self.fine_dt / sc.time_constant)
        dur = sc.duration
        self.n_model = math.floor(dur * sc.model_rate) + 1
        self.n_sensor = math.floor(dur * sc.sensor_rate) + 1
        self.n_engine = math.floor(dur * sc.engine_rate) + 1
        self.period_ns = round(sc.sample_period * NS_PER_S)
        self.k_first = -(-self.start_ns // self.period_ns)
        self.k_end = (self.start_ns + round(dur * NS_PER_S)) // self.period_ns
        self.guard = 0.5 / min(sc.model_rate, sc.sensor_rate, sc.engine_rate)  # > any jitter
        fastest = max(sc.model_rate, sc.sensor_rate, sc.engine_rate, 1.0 / sc.sample_period)
        self.segment = min(_SEGMENT_S, _SEGMENT_POINTS * self.fine_dt, _SEGMENT_POINTS / fastest)
        self.lag_state: float | None = None  # sensor's first-order state at the segment start
        self.events = EventSensor(
            a=sc.a, tau=sc.tau, sample_period=sc.sample_period, rate=sc.sensor_rate,
            phase=sc.sensor_phase, jitter=sc.sensor_jitter, noise=sc.sensor_noise,
            warmup=sc.warmup, duration=sc.duration, start_ns=self.start_ns,
        ) if sc.sensor_timing == "events" else None
        self.prev_z: tuple[float, float] | None = None  # last fine point (t_rel, z)

    def segments(self) -> Iterator[tuple[int, float, float]]:
        n_seg = math.ceil((self.sc.duration + 1.0) / self.segment)
        for j in range(n_seg):
            yield j, j * self.segment, (j + 1) * self.segment

    def sensor_internals(self, s0: float, s1: float) -> tuple[FloatArray, FloatArray]:
        """The lagged truth on a fine grid of (undelayed) time ``[s0, s1 + margin)``, with
        the last point of the previous segment in front (for interpolation)."""
        dt, e = self.fine_dt, self.e
        nf0, nf_end = round(s0 / dt), round(s1 / dt)
        nf1 = nf_end + round(_MARGIN_S / dt)
        tf = np.arange(nf0, nf1, dtype=np.float64) * dt
        u = self.sig.truth(tf)
        if self.lag_state is None:
            self.lag_state = float(u[0])  # steady state before the start
        z = lfilter([1.0 - e], [1.0, -e], u, zi=[e * self.lag_state])[0]
        zt, zv = tf, z
        if self.prev_z is not None:
            zt = np.concatenate(([self.prev_z[0]], tf))
            zv = np.concatenate(([self.prev_z[1]], z))
        n_own = nf_end - nf0
        self.lag_state = float(z[n_own - 1])
        self.prev_z = (float(tf[n_own - 1]), self.lag_state)
        return zt, zv

    def model_and_truth(self, s0: float, s1: float, series: dict[str, Series]) -> None:
        """Model and truth: nominal stamps in ``[s0, s1)``."""
        sc, rng = self.sc, self.rng
        i0 = math.ceil(s0 * sc.model_rate)
        i1 = min(math.ceil(s1 * sc.model_rate), self.n_model)
        if i0 < i1:
            tm = np.clip(_stamps(i0, i1, sc.model_rate, sc.jitter, rng), 0.0, None)
            truth = self.sig.truth(tm)
            model = truth - self.sig.drift(tm) + rng.normal(0.0, sc.model_noise, tm.size)
            series[TRUTH_TOPIC] = Series(_ns(self.start_ns, tm), truth)
            series[MODEL_TOPIC] = Series(_ns(self.start_ns, tm), model)

    def sensor(self, j: int, s0: float, s1: float, zt: FloatArray, zv: FloatArray,
               series: dict[str, Series]) -> None:
        """Sensor: nominal stamps ts with ``ts - tau`` in ``[s0, s1)`` (all before tau in the
        first segment); NaN during the warm-up."""
        sc, rng = self.sc, self.rng
        i0 = 0 if j == 0 else math.ceil((s0 + sc.tau) * sc.sensor_rate)
        i1 = min(math.ceil((s1 + sc.tau) * sc.sensor_rate), self.n_sensor)
        if i0 < i1:
            ts = np.clip(_stamps(i0, i1, sc.sensor_rate, sc.jitter, rng), 0.0, None)
            y = np.interp(ts - sc.tau, zt, zv, left=float(zv[0]))
            y = y + rng.normal(0.0, sc.sensor_noise, ts.size)
            y[np.arange(i0, i1) / sc.sensor_rate < sc.warmup] = np.nan  # nominal time
            series[SENSOR_TOPIC] = Series(_ns(self.start_ns, ts), y)

    def engine(self, s0: float, s1: float, series: dict[str, Series]) -> None:
        sc, rng = self.sc, self.rng
        i0 = math.ceil(s0 * sc.engine_rate)
        i1 = min(math.ceil(s1 * sc.engine_rate), self.n_engine)
        if i0 < i1:
            te = np.clip(_stamps(i0, i1, sc.engine_rate, sc.jitter, rng), 0.0, None)
            rpm, fuel = self.sig.engine(te)
            rpm = rpm + rng.normal(0.0, 3.0, te.size)
            fuel = fuel + rng.normal(0.0, 0.1, te.size)
            series[SPEED_TOPIC] = Series(_ns(self.start_ns, te), rpm)
            series[FUEL_TOPIC] = Series(_ns(self.start_ns, te), fuel)

    def true_drift(self, s0: float, s1: float, series: dict[str, Series]) -> None:
        """The drift on the node's step grid."""
        p, t0 = self.period_ns, self.start_ns
        g0 = max(self.k_first, -(-(t0 + round(s0 * NS_PER_S)) // p))
        g1 = min(self.k_end + 1, -(-(t0 + round(s1 * NS_PER_S)) // p))
        if g0 < g1:
            tg = np.arange(g0, g1, dtype=np.int64) * p
            series[TRUE_DRIFT_TOPIC] = Series(tg, self.sig.drift((tg - t0) / NS_PER_S))

    def write(self, writer: BagWriter) -> None:
        for name in (TRUTH_TOPIC, MODEL_TOPIC, SENSOR_TOPIC, TRUE_DRIFT_TOPIC, SPEED_TOPIC,
                     FUEL_TOPIC):
            writer.add_topic(name)
        for j, s0, s1 in self.segments():
            series: dict[str, Series] = {}
            self.model_and_truth(s0, s1, series)
            if self.events is not None:
                self.events.write(s0, s1, self.sig.truth, self.rng, series)
            else:
                zt, zv = self.sensor_internals(s0, s1)
                self.sensor(j, s0, s1, zt, zv, series)
            self.engine(s0, s1, series)
            self.true_drift(s0, s1, series)
            writer.write(series, upto_ns=self.start_ns + round((s1 - self.guard) * NS_PER_S))
        writer.set_custom_data(SCENARIO_KEY, json.dumps(self.info(), sort_keys=True))

    def info(self) -> dict[str, object]:
        """The scenario as recorded in the bag (JSON)."""
        sc = self.sc
        info = asdict(sc)
        if sc.sensor_timing == "fine":  # the bags of before these fields: unchanged
            for name in ("sensor_timing", "sensor_phase", "sensor_jitter"):
                info.pop(name)
        info.update(
            version=1,
            start_ns=self.start_ns,
            time_constant=sc.time_constant,
            delay_steps=tau_to_steps(sc.tau, sc.sample_period),
            drift={
                "form": "offset + amplitude * sin(2 pi (t - start) / period + phase)",
                "offset": sc.drift_offset,
                "meaning": "theta = truth - model (without noise), the observer's drift",
                "amplitude": sc.drift_amplitude,
                "period": sc.drift_period,
                "phase": sc.drift_phase,
                "topic": TRUE_DRIFT_TOPIC,
            },
            topics={
                "truth": TRUTH_TOPIC, "model": MODEL_TOPIC, "sensor": SENSOR_TOPIC,
                "true_drift": TRUE_DRIFT_TOPIC, "speed": SPEED_TOPIC, "fuel_mass": FUEL_TOPIC,
            },
        )
        info.update(self.sig.kind.info())
        return info


def write_scenario_bag(out: str | Path, sc: Scenario, overwrite: bool = False) -> Scenario:
    """Write the bag of ``sc`` to ``out`` (atomically); returns the completed scenario.

    Raises ``ValueError`` (one line) for a scenario out of its domain or beyond the size
    limits, before anything is allocated or written.
    """
    sc.validate()
    gen = _Generator(sc)
    with BagWriter(out, overwrite=overwrite) as writer:
        gen.write(writer)
    return sc
