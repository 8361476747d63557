"""Benches built from the real engine traces (Bosch gengine1), sensor samples at their own time.

Owns the construction of a real-trace bench (issue 25): the truth, the model, the drift, the
sensor sampled exactly at any times, and the bag a user would record of it.

* **Truth**: column 9 (NOx) of a ``../shared/data/bosch-gengine1`` recording (10 Hz,
  standardised), rescaled linearly to 50..800 ppm; speed (column 0) to ``2000 + 550 z`` rpm and
  load (column 1, the fuel-mass proxy) to ``22 + 10 z`` mg/stroke, so the engine moves over the
  default drift-map grid (``drift_map.speed_breakpoints`` x ``drift_map.fuel_breakpoints``).
* **Drift** θ (truth − model without error): ``global`` = 20 ppm + a random walk (0.05 ppm per
  step) + ageing of 20 ppm/h; ``op`` = a smooth true map over the default grid (±25 ppm),
  bilinear at the operating point (clamped at the edges), + ageing of 20 ppm/h.
* **Model** = truth − θ + model error, the error white (1 ppm) or AR(1) (2 ppm stationary,
  φ = 0.36^(1/10) per 0.1 s step: autocorrelation 0.36 at 1 s, inside the 0.27-0.45 of the
  real traces).
* **Sensor**: the truth delayed by τ = 0.6 s through a first-order lag with a = 0.85 per
  0.1 s, plus 3 ppm white noise, sampled at its own times. The truth between the 10 Hz samples
  is **held backward**: on ``((k-1)·P, k·P]`` the delayed truth is ``truth[k - d]`` (d = τ/P =
  6), the convention of DESIGN §2/§12 (``u_k = m_{k-d}`` over that interval). The lag state on
  the grid is then exactly the recursion of §2, ``x_k = a x_{k-1} + (1-a) truth[k-d]``, and a
  sample at ``s = (k-1)·P + h`` (0 < h <= P) is exactly
  ``e^{-h/T} x_{k-1} + (1 - e^{-h/T}) truth[k-d]`` with ``T = -P/ln a``.
* **Timings**: 10 Hz on the grid; 10 Hz with a 50 ms phase and ±30 ms uniform jitter; 1 Hz
  with the same phase and jitter; 1 Hz on the grid.

The bag (rosbag2 + MCAP, the package's :class:`~drift_observer.io.bags.BagWriter`) holds
``nox/model``, ``engine/speed`` and ``engine/fuel_mass`` on the grid and ``nox/sensor`` at its own
log times; no truth (``tune`` would use it), which the bench keeps in memory.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

PERIOD = 0.1
PERIOD_NS = 100_000_000
A_TRUE = 0.85
TAU_TRUE = 0.6
DELAY_STEPS = 6
T_LAG = -PERIOD / math.log(A_TRUE)
SENSOR_NOISE = 3.0
WHITE_ERROR = 1.0
AR_ERROR = 2.0
AR_PHI = 0.36 ** 0.1  # autocorrelation 0.36 at 1 s
START_NS = 1_000 * 1_000_000_000  # a whole number of periods: the model's stamps are the grid
SPEED_BP = (1000.0, 1500.0, 2000.0, 2500.0, 3000.0)  # params.py defaults (DESIGN §8)
FUEL_BP = (5.0, 15.0, 25.0, 35.0, 45.0)
FILES = ("raw_000053_measurement_000000.csv", "raw_000061_measurement_000000.csv")


def find_data() -> Path:
    """``shared/data/bosch-gengine1`` beside the checkout or in any folder above it."""
    here = Path(__file__).resolve().parent
    for up in here.parents:
        cand = up / "shared" / "data" / "bosch-gengine1"
        if cand.is_dir():
            return cand
    return here.parent.parent / "shared" / "data" / "bosch-gengine1"


@dataclass(frozen=True)
class Timing:
    """When the sensor is sampled: ``rate`` Hz, first sample at ``phase`` s, ±``jitter`` s."""

    name: str
    rate: float
    phase: float = 0.0
    jitter: float = 0.0


TIMINGS = (
    Timing("10 Hz grid", 10.0),
    Timing("10 Hz +50ms ±30ms", 10.0, 0.05, 0.03),
    Timing("1 Hz +50ms ±30ms", 1.0, 0.05, 0.03),
    Timing("1 Hz grid", 1.0),
)


@dataclass(frozen=True)
class Trace:
    """One recording, rescaled: truth NOx (ppm), speed (rpm), fuel mass (mg/stroke), 10 Hz."""

    name: str
    truth: FloatArray
    speed: FloatArray
    fuel: FloatArray


def load_trace(path: Path) -> Trace:
    """The recording at ``path``, rescaled (module docstring)."""
    d = np.loadtxt(path, delimiter=",")
    z = d[:, 9]
    nox = 50.0 + 750.0 * (z - z.min()) / (z.max() - z.min())
    return Trace(path.name.split("_")[1], nox, 2000.0 + 550.0 * d[:, 0], 22.0 + 10.0 * d[:, 1])


def bilinear_weights(speed: FloatArray, fuel: FloatArray) -> FloatArray:
    """``(n, 25)`` bilinear weights of the grid nodes (speed-major), clamped at the edges."""
    def axis(x: FloatArray, bp: tuple[float, ...]) -> tuple[IntArray, FloatArray]:
        b = np.asarray(bp)
        xc = np.clip(x, b[0], b[-1])
        i = np.clip(np.searchsorted(b, xc, side="right") - 1, 0, b.size - 2)
        return i.astype(np.int64), (xc - b[i]) / (b[i + 1] - b[i])

    i, fs = axis(speed, SPEED_BP)
    j, ff = axis(fuel, FUEL_BP)
    nf = len(FUEL_BP)
    w = np.zeros((speed.size, len(SPEED_BP) * nf))
    rows = np.arange(speed.size)
    for di, wi in ((0, 1.0 - fs), (1, fs)):
        for dj, wj in ((0, 1.0 - ff), (1, ff)):
            np.add.at(w, (rows, (i + di) * nf + j + dj), wi * wj)
    return w


def true_node_map(seed: int, amplitude: float = 25.0) -> FloatArray:
    """A smooth true map at the nodes (ppm), speed-major, about ±``amplitude``."""
    rng = np.random.default_rng(seed)
    k = rng.uniform(-1.0, 1.0, 4)
    s = np.linspace(-1.0, 1.0, len(SPEED_BP))[:, None]
    f = np.linspace(-1.0, 1.0, len(FUEL_BP))[None, :]
    out: FloatArray = amplitude * (0.5 * k[1] * s + 0.5 * k[2] * f + 0.2 * k[0]
                                   + 0.5 * k[3] * np.sin(np.pi * s) * np.cos(0.5 * np.pi * f))
    return out.ravel()


@dataclass(frozen=True)
class Bench:
    """A bench on the grid (model, truth, drift, engine) and its sensor samples."""

    name: str
    model: FloatArray
    truth: FloatArray
    theta: FloatArray
    speed: FloatArray
    fuel: FloatArray
    weights: FloatArray
    sensor_ns: IntArray  # sample times since START_NS
    sensor: FloatArray
    timing: Timing


def drift_of(trace: Trace, kind: str, rng: np.random.Generator, seed: int) -> FloatArray:
    """The true drift θ at each step (module docstring)."""
    n = trace.truth.size
    ageing = 20.0 * np.arange(n) * PERIOD / 3600.0
    if kind == "global":
        walk = np.cumsum(rng.normal(0.0, 0.05, n))
        out: FloatArray = 20.0 + walk + ageing
        return out
    if kind == "op":
        w = bilinear_weights(trace.speed, trace.fuel)
        out = w @ true_node_map(seed) + ageing
        return out
    raise ValueError(f"drift kind must be global or op, got {kind!r}")


def model_error(n: int, kind: str, rng: np.random.Generator) -> FloatArray:
    """White (``WHITE_ERROR`` ppm) or AR(1) (``AR_ERROR`` ppm stationary std) model error."""
    if kind == "white":
        out: FloatArray = rng.normal(0.0, WHITE_ERROR, n)
        return out
    from scipy.signal import lfilter

    drive = rng.normal(0.0, AR_ERROR * math.sqrt(1.0 - AR_PHI ** 2), n)
    zi = [AR_PHI * rng.normal(0.0, AR_ERROR)]
    out = lfilter([1.0], [1.0, -AR_PHI], drive, zi=zi)[0]
    return out


def sample_times(n: int, timing: Timing, rng: np.random.Generator) -> IntArray:
    """Sample times (ns since START_NS) within the run's grid ``(0, (n-1)·P]``."""
    end = (n - 1) * PERIOD
    nominal = np.arange(0.0, end + 1.0, 1.0 / timing.rate) + timing.phase
    if timing.jitter > 0.0:
        nominal = nominal + rng.uniform(-timing.jitter, timing.jitter, nominal.size)
    t_ns = np.round(nominal * 1e9).astype(np.int64)
    keep = (t_ns >= 0) & (t_ns <= (n - 1) * PERIOD_NS)
    return np.sort(t_ns[keep])


def sensor_at(truth: FloatArray, t_ns: IntArray) -> FloatArray:
    """The noise-free sensor at times ``t_ns`` (exact; the held-backward truth, docstring)."""
    from scipy.signal import lfilter

    d = DELAY_STEPS
    u = np.concatenate((np.full(d, truth[0]), truth[: truth.size - d]))
    x = lfilter([1.0 - A_TRUE], [1.0, -A_TRUE], u, zi=[A_TRUE * u[0]])[0]
    k = -(-t_ns // PERIOD_NS)  # the grid time at or after the sample
    on = t_ns == k * PERIOD_NS
    h = (t_ns - (k - 1) * PERIOD_NS) / 1e9
    e = np.exp(-h / T_LAG)
    prev = x[np.maximum(k - 1, 0)]
    out: FloatArray = np.where(on, x[k], e * prev + (1.0 - e) * u[k])
    return out


def sensor_on_grid(bench: Bench) -> FloatArray:
    """The bench's sensor samples at the grid step at or after each (NaN at steps without one;
    on a grid timing the samples' own steps)."""
    n = bench.model.size
    y = np.full(n, np.nan)
    k = -(-bench.sensor_ns // PERIOD_NS)
    ok = (k >= 0) & (k < n)
    y[k[ok]] = bench.sensor[ok]
    return y


def make_bench(trace: Trace, drift: str, error: str, timing: Timing, seed: int = 0) -> Bench:
    """The bench of ``trace`` with that drift, model error and sensor timing.

    The drift and model error depend on ``seed`` and the kinds only, so the four timings of one
    (trace, drift, error) share the model, and differ in the sensor alone.
    """
    n = trace.truth.size
    kinds = {"global": 1, "op": 2}[drift] * 10 + {"white": 1, "ar1": 2}[error]
    rng = np.random.default_rng([seed, kinds, int(trace.name)])
    theta = drift_of(trace, drift, rng, seed)
    model = trace.truth - theta + model_error(n, error, rng)
    srng = np.random.default_rng([seed, kinds, int(trace.name), round(timing.rate * 1000),
                                  round(timing.jitter * 1000)])
    t_ns = sample_times(n, timing, srng)
    y = sensor_at(trace.truth, t_ns) + srng.normal(0.0, SENSOR_NOISE, t_ns.size)
    return Bench(f"{trace.name} {drift} {error}", model, trace.truth, theta, trace.speed,
                 trace.fuel, bilinear_weights(trace.speed, trace.fuel), t_ns, y, timing)


def write_bag(bench: Bench, out: Path) -> None:
    """The bench as a user's recording: model and engine on the grid, the sensor at its own
    log times (no truth)."""
    from drift_observer.core.topics import FUEL_TOPIC, MODEL_TOPIC, SENSOR_TOPIC, SPEED_TOPIC
    from drift_observer.io.bags import BagWriter, Series

    grid = START_NS + np.arange(bench.model.size, dtype=np.int64) * PERIOD_NS
    with BagWriter(out) as writer:
        for topic in (MODEL_TOPIC, SENSOR_TOPIC, SPEED_TOPIC, FUEL_TOPIC):
            writer.add_topic(topic)
        writer.write({
            MODEL_TOPIC: Series(grid, bench.model),
            SENSOR_TOPIC: Series(START_NS + bench.sensor_ns, bench.sensor),
            SPEED_TOPIC: Series(grid, bench.speed),
            FUEL_TOPIC: Series(grid, bench.fuel),
        })
