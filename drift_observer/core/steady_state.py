"""The paper's steady state in closed form: gain, covariance and innovation variance.

The fixed point of the Riccati recursion, eqs. (6a)-(6c), of the drift observer (Guardiola et
al., RIAI 2015), solved without iteration (:func:`gain_parts`; the paper's eqs. (19)-(21) and
(23a) are not that fixed point, see :mod:`.estimator`), and the argument checks of the filter's
parameters ``a``, ``noise_ratio`` and ``tau`` that it shares with
:class:`~.estimator.DriftObserver`.
"""

from __future__ import annotations

import math

import numpy as np

from .units import FloatArray

__all__ = [
    "as_real",
    "gain_parts",
    "innovation_variance",
    "steady_state_covariance",
    "steady_state_gain",
    "tau_to_steps",
    "validate_a",
    "validate_finite",
    "validate_noise_ratio",
]


# --------------------------------------------------------------------------- validation


def as_real(name: str, value: object) -> float:
    """``value`` as a float if it is a real number (not a bool) within the double range."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a real number, got {value!r}")
    try:
        return float(value)
    except OverflowError:  # an int beyond the double range
        raise ValueError(f"{name} is out of the range of a double, got {value!r}") from None


def validate_a(a: object) -> float:
    """Return ``a`` as float if it is a valid discrete sensor pole, ``0 <= a < 1``."""
    x = as_real("a", a)
    if not (0.0 <= x < 1.0):
        raise ValueError(f"a must be in [0, 1), got {a!r}")
    return x


def validate_noise_ratio(noise_ratio: object) -> float:
    """Return ``noise_ratio`` (rho = sigma_w^2/sigma_v^2) as float if finite and ``> 0``."""
    x = as_real("noise_ratio", noise_ratio)
    if not (0.0 < x < math.inf):
        raise ValueError(f"noise_ratio must be in (0, inf), got {noise_ratio!r}")
    return x


def validate_finite(name: str, value: object) -> float:
    """``value`` as a float if it is a finite real number; else ``ValueError``."""
    x = as_real(name, value)
    if not math.isfinite(x):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return x


def tau_to_steps(tau: float, sample_period: float) -> int:
    """Pure delay ``tau`` (s) as a whole number of steps of ``sample_period`` (s).

    Rounds to nearest with halves up (the paper's tau = 0.75 s at 10 Hz is 8 steps; Python's
    ``round`` would give banker's rounding) and is robust to floating-point error in the
    quotient (``0.6 / 0.1`` is 5.999..., which is 6 steps).
    """
    tau = as_real("tau", tau)
    sample_period = as_real("sample_period", sample_period)
    if not (0.0 < sample_period < math.inf):
        raise ValueError(f"sample_period must be in (0, inf), got {sample_period!r}")
    if not (0.0 <= tau < math.inf):
        raise ValueError(f"tau must be in [0, inf), got {tau!r}")
    ratio = tau / sample_period
    if not ratio < 2.0**62:  # also catches an overflow to inf
        raise ValueError(
            f"tau / sample_period must be below 2^62 steps, got {tau!r} / {sample_period!r}"
        )
    # Slack for the quotient's rounding error (1e-9 relative, at most 1e-3 steps: a relative
    # slack alone would add whole steps to quotients above 1e9).
    return math.floor(ratio + 0.5 + min(1e-9 * max(1.0, ratio), 1e-3))


# --------------------------------------------------------------------------- closed form


def gain_parts(a: float, rho: float) -> tuple[float, float, float]:
    """Return ``(k1, k2, u)`` with ``u = sqrt(1 - k2)``, computed without cancellation.

    Fixed point of eq. (6) with sigma_v^2 = 1. From (12b)-(12f) (these steps of the paper are
    right): ``k1 = sqrt(rho) u`` (22a), ``p2 = k1``, ``p4 = k2``,
    ``(1-a) p1 + a p2 = p2 / u^2`` and ``q = k2 / (1 - k2)``. Substituting them into eq. (9),
    ``q = (1-a)((1-a) p1 + a p2) + a(1-a) p2 + a^2 p4``, and multiplying by ``u^2`` gives the
    quartic

        a^2 u^4 - a(1-a) s u^3 - (1 + a^2) u^2 - (1-a) s u + 1 = 0,    s = sqrt(rho),

    which factors as ``(a u^2 + c u + 1)(a u^2 + c' u + 1)`` with ``c + c' = -(1-a) s`` and
    ``c c' = -(1+a)^2``. With ``beta = -c' > 0`` the larger root of
    ``t^2 - (1-a) s t - (1+a)^2 = 0``, the admissible root (in (0, 1]) is the small root of
    ``a u^2 - beta u + 1 = 0``, ``u = 2 / (beta + sqrt(beta^2 - 4a))``. The other factor has no
    positive root. Every difference below is rewritten as a sum of positive terms:
    ``beta = 1 + a + delta`` and ``beta^2 - 4a = (1-a)^2 + 2(1+a) delta + delta^2``.
    """
    s = math.sqrt(rho)
    x = (1.0 - a) * s
    two_b = 2.0 * (1.0 + a)
    root = math.hypot(x, two_b)
    delta = 0.5 * (x + x * (x / (root + two_b)))  # beta - (1 + a) >= 0, no overflow
    disc = math.sqrt((1.0 - a) ** 2 + delta * (two_b + delta))  # sqrt(beta^2 - 4a)
    denom = 1.0 + a + delta + disc  # beta + sqrt(beta^2 - 4a)
    u = 2.0 / denom
    # 1 - u = (beta + disc - 2) / denom, with beta + disc - 2 written without cancellation.
    one_minus_u = (delta + delta * (two_b + delta) / (disc + (1.0 - a))) / denom
    k2 = one_minus_u * (1.0 + u)
    return s * u, k2, u


def steady_state_gain(a: float, noise_ratio: float) -> tuple[float, float]:
    """Steady-state Kalman gain ``(k1, k2)``: the fixed point of the Riccati recursion (6).

    Closed form, no iteration (derivation in :func:`gain_parts`); ``k1 = sqrt(rho (1 - k2))``
    (eq. 22a) holds. It depends on ``a`` and ``noise_ratio`` = sigma_w^2/sigma_v^2 only.
    Example (the paper's Fig. 6 case): ``steady_state_gain(0.9, 1.0)`` is
    ``(0.832120..., 0.307576...)``.

    Raises:
        ValueError: ``a`` outside [0, 1) or ``noise_ratio`` outside (0, inf).
    """
    k1, k2, _ = gain_parts(validate_a(a), validate_noise_ratio(noise_ratio))
    return k1, k2


def _validate_sigma_v2(sigma_v2: float) -> float:
    """``sigma_v2`` as a float in ``(0, inf)``, else the one :class:`ValueError` naming it."""
    sv2 = as_real("sigma_v2", sigma_v2)
    if not (0.0 < sv2 < math.inf):
        raise ValueError(f"sigma_v2 must be in (0, inf), got {sigma_v2!r}")
    return sv2


def steady_state_covariance(
    a: float, noise_ratio: float, sigma_v2: float = 1.0
) -> FloatArray:
    """Posterior state covariance ``P`` of eq. (6c) at the fixed point, as a 2x2 array.

    With sigma_v^2 = 1: ``p4 = k2`` (23c, correct), ``p2 = p3 = k1`` (and not (23b)), and

        p1 = k1 (1/(1 - k2) - a) / (1 - a) = k1 (1 + a k2 / (1 - a)) / (1 - k2),

    which replaces the paper's (23a). The whole matrix scales with ``sigma_v2``.
    """
    a = validate_a(a)
    rho = validate_noise_ratio(noise_ratio)
    sv2 = _validate_sigma_v2(sigma_v2)
    k1, k2, u = gain_parts(a, rho)
    p1 = k1 * (1.0 + a * k2 / (1.0 - a)) / (u * u)
    cov = [[sv2 * p1, sv2 * k1], [sv2 * k1, sv2 * k2]]  # Python floats: no overflow warning
    if not all(math.isfinite(v) for row in cov for v in row):
        raise ValueError(f"sigma_v2 {sigma_v2!r} is too large: the covariance overflows")
    return np.array(cov, dtype=np.float64)


def innovation_variance(a: float, noise_ratio: float, sigma_v2: float = 1.0) -> float:
    """Steady-state innovation variance ``C P^- C^T + r = sigma_v2 / (1 - k2)`` (eq. 12f)."""
    a = validate_a(a)
    rho = validate_noise_ratio(noise_ratio)
    sv2 = _validate_sigma_v2(sigma_v2)
    _, _, u = gain_parts(a, rho)
    s = sv2 / (u * u)
    if not math.isfinite(s):
        raise ValueError(f"sigma_v2 {sigma_v2!r} is too large: the variance overflows")
    return s
