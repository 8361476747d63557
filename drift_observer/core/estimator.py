"""Steady-state Kalman drift observer (Guardiola et al., RIAI 2015), free of ROS.

The model of the paper, eq. (1)-(4), per sample step k::

    x_k = A x_{k-1} + B u_k + [w_k, 0]^T,     y_k = C x_k + v_k
    A = [[1, 0], [1-a, a]],  B = [0, 1-a]^T,  C = [0, 1]
    Q = diag(sigma_w^2, 0),  r = sigma_v^2,   rho = sigma_w^2 / sigma_v^2

with ``x = [theta, x_f]`` (drift, modelled sensor output) and ``u_k = m_{k-d}`` the model
value delayed by the sensor's pure delay of ``d`` steps. The filter, eq. (5)::

    x^-_k = A x_{k-1} + B u_k                     (5a)
    x_k   = x^-_k + K (y_k - C x^-_k)             (5b)

uses the fixed point ``K = [k1, k2]`` of the Riccati recursion (6a)-(6c), in closed form
(:mod:`.steady_state`).

Invariant: the state stays finite whatever the input. A step whose result would not be finite,
or would leave the filter's safe region (see :class:`DriftObserver`), is rejected: the state
stays as it was and the step is counted in :attr:`DriftObserver.rejected_steps`.

Erratum: the closed form printed in the paper, eqs. (19)-(21) and (23a), is *not* the fixed
point of its own recursion (6). The correct elimination (see :func:`steady_state_gain`) gives
a quartic in ``u = sqrt(1 - k2)``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import numpy.typing as npt

from . import _recurrence
from ._safe_region import SafeRegion, safe_region
from .steady_state import (
    as_real,
    gain_parts,
    innovation_variance,
    steady_state_covariance,
    steady_state_gain,
    tau_to_steps,
    validate_a,
    validate_finite,
    validate_noise_ratio,
)
from .units import FloatArray

__all__ = [
    "BatchOutput",
    "DriftObserver",
    "filter_batch",
    "innovation_variance",
    "steady_state_covariance",
    "steady_state_gain",
    "tau_to_steps",
    "validate_a",
    "validate_noise_ratio",
]

#: Default depth of the delay line (model history kept beyond the current delay), in steps.
DEFAULT_MAX_DELAY_STEPS = 100

# Stretches of at most this many steps are filtered by the scalar loop in DriftObserver.run():
# below it, the per-call overhead of the vectorised path costs more than it saves.
_SHORT_RUN = _recurrence.MIN_LANE
# Runs of one kind (all updates, or all predictions) at least this long are solved as
# time-invariant recurrences (_recurrence.time_invariant_run).
_LONG_RUN = 256
# DriftObserver.run() works through long inputs in chunks of this many steps.
_CHUNK = 1 << 18
# Where the vectorised path cannot be certified, the scalar step runs blocks of this many.
_SCALAR_BLOCK = 64


# --------------------------------------------------------------------------- validation


def _validate_delay_steps(delay_steps: object, max_delay_steps: int) -> int:
    if isinstance(delay_steps, bool) or not isinstance(delay_steps, (int, np.integer)):
        raise ValueError(f"delay_steps must be an integer, got {delay_steps!r}")
    d = int(delay_steps)
    if not (0 <= d <= max_delay_steps):
        raise ValueError(
            f"delay_steps must be in [0, {max_delay_steps}] (max_delay_steps), got {d}"
        )
    return d



# --------------------------------------------------------------------------- one step

# Outcomes of _filter_step.
_REJECTED, _PREDICTED, _UPDATED, _CLAMPED = 0, 1, 2, 3


def _filter_step(
    theta: float, xf: float, u: float, y: float,
    a: float, k1: float, k2: float, region: SafeRegion, bound: float = math.inf,
) -> tuple[float, float, int]:
    """One step, eq. (5a) and, with a finite sensor value ``y`` (NaN: none), eq. (5b).

    The one scalar implementation: :meth:`DriftObserver.step` and the scalar stretches of
    :meth:`DriftObserver.run` both call it, so their arithmetic is identical. Returns the new
    state and the outcome; a rejected step returns the old state. An update that takes
    theta-hat beyond ``+-bound`` sets it to the bound (outcome ``_CLAMPED``, an update).
    """
    b = 1.0 - a
    xp = b * theta + a * xf + b * u  # (5a)
    if y == y:  # finite sensor sample: (5b)
        e = y - xp
        new_theta = theta + k1 * e
        new_xf = xp + k2 * e
        outcome = _UPDATED
        if not abs(new_theta) <= bound and abs(new_theta) < math.inf:
            new_theta = math.copysign(bound, new_theta)  # projection onto |theta| <= bound
            outcome = _CLAMPED
    else:
        new_theta, new_xf, outcome = theta, xp, _PREDICTED
    r = region.inner
    if (abs(new_theta) <= r and abs(new_xf) <= r) or region.accepts(
        theta, xf, new_theta, new_xf
    ):
        return new_theta, new_xf, outcome
    return theta, xf, _REJECTED


# --------------------------------------------------------------------------- streaming filter


class BatchOutput(NamedTuple):
    """Per-step outputs of :meth:`DriftObserver.run`.

    ``drift`` is theta-hat after each step (unchanged at skipped and rejected steps);
    ``delayed_model`` is the filter input ``u_k = m_{k-d}`` of each step (NaN where the step
    was skipped or rejected), so the aligned estimate of eq. (26) is
    ``delayed_model + drift``, NaN exactly where there is none.
    """

    drift: FloatArray
    delayed_model: FloatArray


def _as_series(name: str, values: npt.ArrayLike) -> FloatArray:
    try:
        arr = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise ValueError(f"{name} must be a 1-D array of numbers") from None
    if arr.ndim == 0:
        arr = arr.reshape(1)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be a 1-D array of numbers, got shape {arr.shape}")
    return arr


def _model_and_sensor(
    model: npt.ArrayLike, sensor: npt.ArrayLike | None
) -> tuple[FloatArray, FloatArray]:
    """The inputs of :meth:`DriftObserver.run` as float arrays of one length (no sensor: NaN)."""
    m = _as_series("model", model)
    if sensor is None:
        return m, np.full(m.shape, np.nan)
    y = _as_series("sensor", sensor)
    if y.shape != m.shape:
        raise ValueError(f"sensor must have the model's length {m.size}, got {y.size}")
    return m, y


def _isfinite(x: object) -> bool:
    try:
        return math.isfinite(x)  # type: ignore[arg-type]
    except (TypeError, OverflowError):  # not a number; an int beyond the double range
        return False


def _check_number(name: str, x: object) -> None:
    """NaN and +-inf are "no sample"; anything that is not a real number is an error."""
    if isinstance(x, bool) or not isinstance(x, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a real number (NaN for no sample), got {x!r}")


def _stretches(has_y: npt.NDArray[np.bool_]) -> list[tuple[str, int, int]]:
    """Cut a step sequence into ``(kind, start, end)`` stretches of at most ``_CHUNK`` steps.

    Runs of one kind at least ``_LONG_RUN`` long are ``"update"`` (all with a sensor sample)
    or ``"predict"`` (all without); what lies between them is ``"mixed"``.
    """
    n = has_y.size
    change = np.flatnonzero(has_y[1:] != has_y[:-1]) + 1
    r_start = np.concatenate(([0], change))
    r_end = np.concatenate((change, [n]))
    long_runs = (r_end - r_start) >= _LONG_RUN
    out: list[tuple[str, int, int]] = []
    pos = 0
    for s0, s1 in [*zip(r_start[long_runs].tolist(), r_end[long_runs].tolist()), (n, n)]:
        out += [("mixed", c0, min(c0 + _CHUNK, s0)) for c0 in range(pos, s0, _CHUNK)]
        kind = "update" if s0 < n and bool(has_y[s0]) else "predict"
        out += [(kind, c0, min(c0 + _CHUNK, s1)) for c0 in range(s0, s1, _CHUNK)]
        pos = s1
    return out


class DriftObserver:
    """Streaming steady-state drift observer (eq. 5 with the fixed-point gain of eq. 6).

    Each :meth:`step` takes the newest model value ``m_k`` and, if there is one, the sensor
    value ``y_k``. The model value enters a delay line; the filter input is ``u_k = m_{k-d}``.

    Start-up (reproducible by design): before the first step the state is
    ``[initial_drift, s0]`` with ``s0`` the first step's sensor value if finite, else
    ``m_0 + initial_drift`` (``m_0`` if that sum overflows); until ``d`` model samples exist
    the delay line is padded with the first model value. A ``None``, NaN or +-inf sensor
    value means "no sample": the step is a prediction only (5a). A NaN or +-inf model value
    skips the whole step (nothing enters the state or the delay line). Non-finite values are
    counted in :attr:`rejected_model` and :attr:`rejected_sensor`.

    Invariant: the state ``(theta, x_f)`` is finite whatever the input (finite values of any
    size included). A step whose result would not be finite, or would leave the safe region
    (a Lyapunov ellipse of the closed loop inside ``|theta|, |x_f| <= 2^500`` ~ 3e150 ppm,
    see :mod:`._safe_region`), is rejected: the state stays as it was, as if neither
    sample had come, while the model value still enters the delay line (it is a finite
    sample the later steps need). Rejected steps are counted in :attr:`rejected_steps`; they
    give no aligned estimate (:attr:`delayed_model` is NaN after one). From any state the
    drift converges again once input of ordinary size resumes with sensor samples.

    Counters: :attr:`steps` (steps with a finite model value), :attr:`updates` (steps whose
    sensor update was applied), :attr:`rejected_steps`, :attr:`rejected_model`,
    :attr:`rejected_sensor`; :meth:`reset` keeps them.

    Args:
        a: discrete sensor pole at the sample period, ``0 <= a < 1``.
        delay_steps: pure delay ``d`` in steps, ``0 <= d <= max_delay_steps``.
        noise_ratio: ``rho = sigma_w^2 / sigma_v^2 > 0``.
        initial_drift: starting drift estimate (ppm), finite.
        max_delay_steps: depth of the model history kept, so that :meth:`retune` can grow
            ``d`` up to it using history already held. Default ``max(delay_steps, 100)``.
        drift_bound: largest plausible ``|theta|`` (ppm, > 0; default: none). A sensor update
            that would take theta-hat beyond it sets theta-hat to the bound instead (counted
            in :attr:`clamped_steps`): the projection of the estimate onto the known
            constraint ``|theta| <= drift_bound`` (Simon and Chia 2002, "Kalman filtering
            with state equality constraints", estimate projection). The node and replay
            pass the span of ``valid_range``: a drift is sensor minus model, so with both in
            the range it cannot be larger, and the transient of eq. (5b) can overshoot far
            beyond it (about ``sqrt(rho / (2 (1 - a)))`` times a sensor step, for ``a`` near
            1). The initial state is not clamped (``initial_drift`` is validated by the
            caller).
    """

    def __init__(
        self,
        a: float = 0.9,
        delay_steps: int = 8,
        noise_ratio: float = 1.0,
        initial_drift: float = 0.0,
        max_delay_steps: int | None = None,
        drift_bound: float = math.inf,
    ) -> None:
        if max_delay_steps is None:
            if isinstance(delay_steps, (int, np.integer)) and not isinstance(delay_steps, bool):
                max_delay_steps = max(int(delay_steps), DEFAULT_MAX_DELAY_STEPS)
            else:
                max_delay_steps = DEFAULT_MAX_DELAY_STEPS
        if isinstance(max_delay_steps, bool) or not isinstance(
            max_delay_steps, (int, np.integer)
        ) or max_delay_steps < 0:
            raise ValueError(
                f"max_delay_steps must be a non-negative integer, got {max_delay_steps!r}"
            )
        self._max_delay = int(max_delay_steps)
        self._a = validate_a(a)
        self._d = _validate_delay_steps(delay_steps, self._max_delay)
        self._rho = validate_noise_ratio(noise_ratio)
        self._initial_drift = validate_finite("initial_drift", initial_drift)
        bound = as_real("drift_bound", drift_bound)
        if not bound > 0.0:
            raise ValueError(f"drift_bound must be in (0, inf], got {drift_bound!r}")
        self._bound = bound
        self._k1, self._k2, _ = gain_parts(self._a, self._rho)
        self._region = safe_region(self._a, self._k1, self._k2)
        self._n = self._max_delay + 1  # ring length: current sample plus max history
        self._buf: list[float] = [0.0] * self._n
        self._pos = 0
        self.rejected_model = 0
        self.rejected_sensor = 0
        self.rejected_steps = 0
        #: Sensor updates whose theta-hat was set to ``+-drift_bound`` (see the class).
        self.clamped_steps = 0
        self.steps = 0
        self.updates = 0
        self._theta = self._initial_drift
        self.reset()

    # ----------------------------------------------------------------- properties

    @property
    def a(self) -> float:
        """Discrete sensor pole."""
        return self._a

    @property
    def delay_steps(self) -> int:
        """Pure delay ``d`` in steps."""
        return self._d

    @property
    def noise_ratio(self) -> float:
        """``rho = sigma_w^2 / sigma_v^2``."""
        return self._rho

    @property
    def max_delay_steps(self) -> int:
        """Largest delay :meth:`retune` accepts (depth of the model history)."""
        return self._max_delay

    @property
    def drift_bound(self) -> float:
        """Largest ``|theta-hat|`` an update may reach (inf: none)."""
        return self._bound

    @property
    def gain(self) -> tuple[float, float]:
        """Steady-state gain ``(k1, k2)`` in use."""
        return self._k1, self._k2

    @property
    def drift(self) -> float:
        """Current drift estimate theta-hat (ppm)."""
        return self._theta

    @property
    def state(self) -> tuple[float, float]:
        """Current state estimate ``(theta, x_f)``."""
        return self._theta, self._xf

    @property
    def initialized(self) -> bool:
        """True once a step with a finite model value has run."""
        return self._started

    @property
    def delayed_model(self) -> float:
        """Filter input ``u_k = m_{k-d}`` of the last step (NaN before the first and after a
        rejected step)."""
        return self._u

    @property
    def estimate_aligned(self) -> float:
        """Eq. (26): ``m_{k-d} + theta_k``, the estimate for step ``k - d`` (NaN before the
        start and after a rejected step)."""
        return self._u + self._theta

    def estimate(self, model: float) -> float:
        """Causal (real-time) estimate ``m + theta-hat`` for a model value ``m``."""
        return model + self._theta


    # ----------------------------------------------------------------- control

    def reset(self, initial_drift: float | None = None) -> None:
        """Forget the delay line and the start-up state; theta-hat becomes ``initial_drift``.

        ``None`` keeps the current theta-hat (use it after a time jump: the drift is still
        valid, the delay line is not). Counters are kept.
        """
        if initial_drift is not None:
            self._theta = validate_finite("initial_drift", initial_drift)
        self._xf = math.nan
        self._u = math.nan
        self._started = False
        self._pos = 0

    def retune(
        self,
        a: float | None = None,
        delay_steps: int | None = None,
        noise_ratio: float | None = None,
    ) -> None:
        """Change any subset of ``a``, ``delay_steps``, ``noise_ratio``, keeping theta-hat.

        All given values are validated before any is applied: on ``ValueError`` nothing
        changes. The state and the delay-line history are kept, so a larger ``d`` uses model
        history already held (up to :attr:`max_delay_steps`).
        """
        new_a = self._a if a is None else validate_a(a)
        new_d = self._d if delay_steps is None else _validate_delay_steps(
            delay_steps, self._max_delay
        )
        new_rho = self._rho if noise_ratio is None else validate_noise_ratio(noise_ratio)
        k1, k2, _ = gain_parts(new_a, new_rho)
        region = safe_region(new_a, k1, k2)
        self._a, self._d, self._rho = new_a, new_d, new_rho
        self._k1, self._k2, self._region = k1, k2, region

    def _start_state(self, model: float, sensor: float) -> float | None:
        """``x_f`` to start from (see the class), or None: no safe start with these samples.

        The sensor value if finite, else ``m + theta``; a candidate that puts the state
        outside the safe region is passed over. Only if theta-hat itself lies outside (a huge
        ``initial_drift``) is any finite candidate taken, ``m`` last.
        """
        theta = self._theta
        candidates = (sensor, model + theta)
        for xf in candidates:
            if self._region.contains(theta, xf):
                return xf
        if not self._region.contains(theta, 0.0):
            for xf in (*candidates, model):
                if math.isfinite(xf):
                    return xf
        return None

    def _start(self, model: float, xf: float) -> None:
        self._buf = [model] * self._n
        self._pos = 0
        self._xf = xf
        self._started = True

    def step(self, model: float, sensor: float | None = None) -> float:
        """Advance one sample step with model ``m_k`` and optional sensor ``y_k``.

        Returns theta-hat after the step. Implements eq. (5a) and, with a finite sensor
        value, eq. (5b); a step that would break the invariant (see the class) is rejected.
        """
        if not _isfinite(model):
            _check_number("model", model)
            self.rejected_model += 1
            return self._theta
        m = float(model)
        y = math.nan
        if sensor is not None:
            if _isfinite(sensor):
                y = float(sensor)
            else:
                _check_number("sensor", sensor)
                self.rejected_sensor += 1
        if not self._started:
            xf0 = self._start_state(m, y)
            if xf0 is None:  # no safe start: rejected, nothing kept
                self.steps += 1
                self.rejected_steps += 1
                return self._theta
            self._start(m, xf0)
        buf, pos = self._buf, self._pos
        buf[pos] = m
        u = buf[pos - self._d]  # negative index wraps: the ring holds max_delay + 1 values
        self._pos = pos + 1 if pos + 1 < self._n else 0
        self.steps += 1
        theta, xf, outcome = _filter_step(
            self._theta, self._xf, u, y, self._a, self._k1, self._k2, self._region,
            self._bound,
        )
        if outcome == _REJECTED:
            self.rejected_steps += 1
            self._u = math.nan
            return theta
        if outcome >= _UPDATED:
            self.updates += 1
            self.clamped_steps += outcome == _CLAMPED
        self._theta, self._xf, self._u = theta, xf, u
        return theta

    # ----------------------------------------------------------------- vectorised

    def run(
        self, model: npt.ArrayLike, sensor: npt.ArrayLike | None = None
    ) -> BatchOutput:
        """Vectorised equivalent of calling :meth:`step` for each element, in order.

        Continues from the current state and leaves the observer where the loop would
        (state, delay line, counters), so a long signal can be filtered in chunks with flat
        memory. ``sensor`` holds NaN for "no sample" (``None``: no sensor at all). Steps with
        a non-finite model value are skipped, exactly as in :meth:`step`. Stretches of the
        input are solved block-parallel (:mod:`._recurrence`); each is certified to stay
        well inside the safe region, where no step can be rejected, and a stretch that is not
        (extreme values, a diverging filter) runs the scalar step instead. Results equal the
        loop's to rounding error, rejected steps included.
        """
        m, y = _model_and_sensor(model, sensor)
        n = m.size
        theta0 = self._theta
        drift_out = np.empty(n)
        delayed_out = np.full(n, np.nan)
        if n == 0:
            return BatchOutput(drift_out, delayed_out)

        valid_m = np.isfinite(m)
        fin_y = np.isfinite(y)
        self.rejected_model += int(n - np.count_nonzero(valid_m))
        if sensor is not None:  # NaN/inf values given count as rejected, like in step()
            self.rejected_sensor += int(np.count_nonzero(valid_m & ~fin_y))
        if valid_m.all():
            self._run_valid(m, y, fin_y, drift_out, delayed_out)
            return BatchOutput(drift_out, delayed_out)
        idx = np.flatnonzero(valid_m)
        if idx.size == 0:
            drift_out.fill(self._theta)
            return BatchOutput(drift_out, delayed_out)
        theta_c = np.empty(idx.size)
        delayed_c = np.full(idx.size, np.nan)
        self._run_valid(m[idx], y[idx], fin_y[idx], theta_c, delayed_c)
        delayed_out[idx] = delayed_c
        # Skipped steps report theta-hat after the latest processed step.
        latest = np.cumsum(valid_m) - 1  # index into the compacted arrays
        theta_before = theta_c[np.maximum(latest, 0)]
        drift_out[:] = np.where(latest >= 0, theta_before, theta0)
        return BatchOutput(drift_out, delayed_out)

    def _run_valid(
        self, mc: FloatArray, yc: FloatArray, has_y: npt.NDArray[np.bool_],
        theta_c: FloatArray, delayed_c: FloatArray,
    ) -> None:
        """:meth:`run` on the steps with a finite model value ``mc`` (at least one): theta-hat
        into ``theta_c``, ``u_k`` into ``delayed_c`` (NaN-filled; stays NaN where rejected);
        the counters of these steps."""
        nc = mc.size
        # Steps before a safe start are rejected (they keep nothing, as in step()).
        first = 0 if self._started else self._start_from(mc, yc)
        rejected: list[int] = list(range(first))
        theta_c[:first] = self._theta
        if first < nc:
            self._filter(mc[first:], yc[first:], has_y[first:], theta_c[first:],
                         delayed_c[first:], rejected, first)
        self.steps += nc
        self.rejected_steps += len(rejected)
        self.updates += int(np.count_nonzero(has_y)) - int(np.count_nonzero(has_y[rejected]))

    def _start_from(self, mc: FloatArray, yc: FloatArray) -> int:
        """Start at the first of the model/sensor pairs that allows it; its index (or the
        length, if none does)."""
        for i in range(mc.size):  # nearly always the first: no bulk conversion
            mk, yk = float(mc[i]), float(yc[i])
            xf0 = self._start_state(mk, yk if math.isfinite(yk) else math.nan)
            if xf0 is not None:
                self._start(mk, xf0)
                return i
        return mc.size

    def _filter(
        self, mc: FloatArray, yc: FloatArray, has_y: npt.NDArray[np.bool_],
        theta_out: FloatArray, delayed_out: FloatArray, rejected: list[int], offset: int,
    ) -> None:
        """Steps of the started observer on compacted (finite) model values ``mc``.

        Writes theta-hat and ``u_k`` (NaN where rejected) per step; appends rejected steps'
        indices (plus ``offset``); leaves state and delay line as the loop would.
        """
        # Delay line: history (oldest first) followed by these model values.
        n = mc.size
        hist = np.asarray(self._buf[self._pos:] + self._buf[: self._pos], dtype=np.float64)
        ext = np.concatenate((hist, mc))
        d = self._d
        uc = ext[self._n - d : self._n - d + n]
        theta, xf = self._theta, self._xf
        first_new = len(rejected)
        for kind, c0, c1 in _stretches(has_y):
            theta, xf = self._stretch(
                kind, uc[c0:c1], yc[c0:c1], has_y[c0:c1], theta, xf, theta_out[c0:c1],
                rejected, offset + c0,
            )
        # Write back the state exactly as the loop would leave it.
        mine = [i - offset for i in rejected[first_new:]]
        self._theta, self._xf = float(theta), float(xf)
        self._u = math.nan if mine and mine[-1] == n - 1 else float(uc[-1])
        self._buf = ext[-self._n :].tolist()
        self._pos = 0
        delayed_out[:] = uc
        delayed_out[mine] = np.nan

    def _stretch(
        self, kind: str, u: FloatArray, y: FloatArray, has_y: npt.NDArray[np.bool_],
        theta: float, xf: float, out: FloatArray, rejected: list[int], offset: int,
    ) -> tuple[float, float]:
        """Filter one stretch of :func:`_stretches`; writes theta-hat into ``out``.

        The vectorised solvers run only on runs certified safe: the start state and the
        inputs within ``lim = inner / 4`` of the safe region (checked before), every
        theta-hat within ``lim`` (checked after). Then every ``x_f`` lies within
        ``inner / 2`` (eq. 5a makes ``x_f`` a convex combination of ``x_f`` and
        ``theta + u``, eq. 5b one of that and ``y``), so the scalar loop would have accepted
        every step, and the factor 2 covers the two paths' different rounding. Inputs beyond
        ``lim``, and wherever the check after fails, run the scalar step, in blocks, until
        input and state are ordinary again.
        """
        lim = self._region.inner / 4.0
        n = u.size
        with np.errstate(all="ignore"):
            bad = ~(np.abs(u) <= lim)
            if kind != "predict":
                bad |= has_y & ~(np.abs(y) <= lim)
        bad_at = np.flatnonzero(bad)
        pos = 0
        while pos < n:
            i = int(np.searchsorted(bad_at, pos))
            good_end = int(bad_at[i]) if i < bad_at.size else n  # inputs [pos, good_end) ok
            if good_end - pos > _SHORT_RUN and max(abs(theta), abs(xf)) <= lim:
                done, theta, xf = self._solve(kind, u, y, has_y, theta, xf, out, pos,
                                              good_end, lim)
                pos = done
                if pos == n:
                    break
            stop = min(n, pos + _SCALAR_BLOCK)  # covers a short good run ahead, too
            theta, xf = self._loop(u[pos:stop], y[pos:stop], has_y[pos:stop], theta, xf,
                                   out[pos:stop], rejected, offset + pos)
            pos = stop
        return theta, xf

    def _solve(
        self, kind: str, u: FloatArray, y: FloatArray, has_y: npt.NDArray[np.bool_],
        theta: float, xf: float, out: FloatArray, pos: int, end: int, lim: float,
    ) -> tuple[int, float, float]:
        """Vectorised steps ``pos .. end-1``, as far as they are certified (see
        :meth:`_stretch`); returns the step reached and the state there."""
        a, k1, k2 = self._a, self._k1, self._k2
        # theta-hat must also stay within drift_bound, where the scalar step would clamp.
        theta_lim = min(lim, self._bound)
        for _ in range(2):  # the whole run; if it fails its check, the part before
            sl = slice(pos, end)
            with np.errstate(all="ignore"):
                if kind == "mixed":
                    state = _recurrence.switching_run(a, k1, k2, u[sl], y[sl], has_y[sl],
                                                      theta, xf, out[sl])
                else:
                    state = _recurrence.time_invariant_run(a, k1, k2, u[sl], y[sl],
                                                           kind == "update", theta, xf, out[sl])
                beyond = ~(np.abs(out[sl]) <= theta_lim)
            if not beyond.any() and all(abs(v) <= 2.0 * lim for v in state):
                return end, state[0], state[1]
            end = pos + int(np.argmax(beyond)) if beyond.any() else end - 1
            if end - pos <= _SHORT_RUN:
                break
        return pos, theta, xf

    def _loop(
        self, u: FloatArray, y: FloatArray, has_y: npt.NDArray[np.bool_],
        theta: float, xf: float, out: FloatArray, rejected: list[int], offset: int,
    ) -> tuple[float, float]:
        """The scalar step (:func:`_filter_step`) over a stretch; appends rejected indices."""
        a, k1, k2, region, bound = self._a, self._k1, self._k2, self._region, self._bound
        nan = math.nan
        for i, (uk, yk, ok) in enumerate(zip(u.tolist(), y.tolist(), has_y.tolist())):
            theta, xf, outcome = _filter_step(theta, xf, uk, yk if ok else nan, a, k1, k2,
                                              region, bound)
            if outcome == _REJECTED:
                rejected.append(offset + i)
            elif outcome == _CLAMPED:
                self.clamped_steps += 1
            out[i] = theta
        return theta, xf


def filter_batch(
    model: npt.ArrayLike,
    sensor: npt.ArrayLike | None,
    a: float = 0.9,
    delay_steps: int = 8,
    noise_ratio: float = 1.0,
    initial_drift: float = 0.0,
) -> FloatArray:
    """Offline filter: theta-hat at every step, equal to looping :meth:`DriftObserver.step`.

    ``sensor`` uses NaN for "no sample". Vectorised per run of valid samples (see
    :meth:`DriftObserver.run`); the same invariant holds (the result is always finite).
    """
    obs = DriftObserver(
        a=a, delay_steps=delay_steps, noise_ratio=noise_ratio, initial_drift=initial_drift
    )
    return obs.run(model, sensor).drift
