"""The verdict on a fit of the sensor's ``a`` and ``tau`` (issue 26 item 10): can it be used?

It judges any fit that gives ``a``, ``tau``, their standard errors and its residual
(:class:`FitResult`: ``identify``'s :class:`~drift_observer.tools.identify.Identification`,
or a new fit's result), against the data it was fitted to (the model signal on the step
grid) and the ranges it searched (:class:`SearchRange`):

* the residual (ppm RMS): about the sensor noise when the model explains the sensor;
* the uncertainty of ``a`` and ``tau`` (1 sigma, from the Jacobian at the optimum), and
  whether ``tau``'s could move the node's whole-step delay (eq. 1: ``d = round(tau/T)``);
* whether a value sits at the edge of its search range (the optimum may lie beyond it);
* whether the recording excites the model enough: the steps in the model signal and its
  excursions faster than the drift window (what the drift offset cannot absorb) against
  the residual.

Each finding that is not good says what to do. :func:`judge` gives a :class:`Verdict`:
``lines()`` for the text report, ``as_dict()`` for ``--json``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from ..core.units import FloatArray

__all__ = [
    "MAX_A_STDERR_OK",
    "MIN_EXCURSION_SNR",
    "MIN_STEPS",
    "NULL_REASONS",
    "FitResult",
    "SearchRange",
    "Verdict",
    "count_steps",
    "judge",
]

#: Fewest steps in the model for a well-excited fit (one step fits a and tau, a second one
#: checks them).
MIN_STEPS = 2
#: Model excursions (faster than the drift window, RMS) over the fit's residual RMS below
#: which the recording excites the sensor too little.
MIN_EXCURSION_SNR = 3.0
#: Largest standard error of ``a`` called good (the node's estimate moves little with it).
MAX_A_STDERR_OK = 0.01
#: Why a field of :meth:`Verdict.as_dict` is null in JSON (its value is not finite).
NULL_REASONS = {
    "tau_stderr": "a whole-step fit (--no-subsample) has no sub-sample delay to be uncertain",
    "excitation.excursion_snr": "unbounded: the fit's residual is zero (noise-free data)",
}


class FitResult(Protocol):
    """What :func:`judge` needs of a fit of ``a`` and ``tau``."""

    @property
    def a(self) -> float: ...
    @property
    def tau(self) -> float: ...
    @property
    def sample_period(self) -> float: ...
    @property
    def residual_rms(self) -> float: ...
    @property
    def a_stderr(self) -> float: ...
    @property
    def tau_stderr(self) -> float: ...


@dataclass(frozen=True)
class SearchRange:
    """The ranges the fit searched: ``a`` in ``[a_lo, a_hi]``, ``tau`` in ``[0, max_delay]`` s
    (``max_delay_option``: how the user widens it)."""

    a_lo: float
    a_hi: float
    max_delay: float
    max_delay_option: str = "--max-delay"


@dataclass(frozen=True)
class Verdict:
    """The verdict on one fit (see the module docstring); ``advice``: what to do, one
    sentence per finding that is not good (empty when the fit is good)."""

    good: bool
    residual_rms: float
    a_stderr: float
    tau_stderr: float
    at_edge: tuple[str, ...]
    steps: int
    excursion_rms: float
    excursion_snr: float
    excited: bool
    advice: tuple[str, ...]

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready (non-finite values become null through the report's JSON)."""
        return {"status": "good" if self.good else "check", "residual_rms": self.residual_rms,
                "a_stderr": self.a_stderr, "tau_stderr": self.tau_stderr,
                "at_edge": list(self.at_edge),
                "excitation": {"steps": self.steps, "excursion_rms": self.excursion_rms,
                               "excursion_snr": self.excursion_snr, "enough": self.excited},
                "advice": list(self.advice)}

    def lines(self) -> list[str]:
        """The verdict as the last lines of the text report."""
        tau_se = ("n/a (whole-step fit)" if math.isnan(self.tau_stderr)
                  else f"{self.tau_stderr:.2g} s")
        out = [
            f"verdict         {'good' if self.good else 'check the findings below'}",
            f"  residual      {self.residual_rms:.3g} ppm RMS",
            f"  uncertainty   a +- {self.a_stderr:.2g}, tau +- {tau_se} (1 sigma, from the "
            "Jacobian at the optimum)",
            "  search range  " + ("no value at an edge" if not self.at_edge
                                  else "; ".join(self.at_edge)),
            f"  excitation    {self.steps} step(s) in the model, excursions "
            f"{self.excursion_rms:.3g} ppm RMS = {self.excursion_snr:.3g}x the residual: "
            + ("enough" if self.excited else "too little"),
        ]
        out += [f"  what to do    {a}" for a in self.advice]
        return out


def count_steps(m: npt.ArrayLike) -> int:
    """Step-like jumps of the model: one-sample changes far above the signal's typical
    change (a step spread over two samples counts once)."""
    m = np.asarray(m, dtype=np.float64)
    dm = np.abs(np.diff(m))
    dm = dm[np.isfinite(dm)]
    if dm.size == 0:
        return 0
    scale = float(np.median(dm)) * 1.4826
    span = float(np.ptp(m[np.isfinite(m)]))
    thresh = max(8.0 * scale, 0.05 * span, 1e-9 * (1.0 + span))
    big = dm > thresh
    if not big.any():
        return 0
    return int(np.count_nonzero(big[1:] & ~big[:-1]) + int(big[0]))


def excursion_rms(model: npt.ArrayLike, window_steps: int) -> float:
    """RMS of the model's excursions faster than ``window_steps`` (the model minus its
    centred moving mean over that window, where both are defined), in the model's unit."""
    m = np.asarray(model, dtype=np.float64)
    m = m[np.isfinite(m)]
    w = max(1, min(int(window_steps), m.size))
    if m.size < 2 or w < 2:
        return 0.0
    mean = np.convolve(m, np.ones(w) / w, mode="valid")
    lo = (w - 1) // 2
    dev: FloatArray = m[lo: lo + mean.size] - mean
    return float(np.sqrt(np.mean(dev * dev)))


def _edges(fit: FitResult, search: SearchRange) -> tuple[list[str], list[str]]:
    """The values at an edge of their search range, and what to do about each."""
    edges: list[str] = []
    advice: list[str] = []
    tol_a = 1e-4 * (search.a_hi - search.a_lo)
    if fit.a <= search.a_lo + tol_a:
        edges.append(f"a = {fit.a:.4f} at the lower edge ({search.a_lo:g})")
        advice.append("a at its lower edge: the sensor settles within one step; a shorter "
                      "sample period resolves its lag")
    elif fit.a >= search.a_hi - tol_a:
        edges.append(f"a = {fit.a:.4f} at the upper edge ({search.a_hi:g})")
        advice.append("a at its upper edge: the lag is as slow as the drift; check the "
                      "topics and use a longer --drift-window")
    half = 0.5 * fit.sample_period
    if search.max_delay > 0 and fit.tau >= search.max_delay - half:
        edges.append(f"tau = {fit.tau:.3g} s at the upper edge ({search.max_delay:g} s)")
        advice.append(f"tau at its upper edge: the delay may be longer; raise "
                      f"{search.max_delay_option} (e.g. to {2 * search.max_delay:g} s)")
    elif fit.tau < half:
        edges.append(f"tau = {fit.tau:.3g} s at the lower edge (0 s)")
        advice.append("tau at its lower edge: a sensor has some delay; check that model "
                      "and sensor share one clock (a shifted time stamp hides the delay)")
    return edges, advice


def judge(fit: FitResult, model: npt.ArrayLike, search: SearchRange,
          drift_window: float) -> Verdict:
    """The verdict on ``fit``, fitted to ``model`` (the model signal on the fit's step grid,
    NaN = no value) with a drift offset of knots every ``drift_window`` s, over ``search``.
    """
    edges, advice = _edges(fit, search)
    steps = count_steps(model)
    exc = excursion_rms(model, round(drift_window / fit.sample_period))
    snr = exc / fit.residual_rms if fit.residual_rms > 0 else math.inf
    excited = steps >= MIN_STEPS and snr >= MIN_EXCURSION_SNR
    if not excited:
        advice.append(
            f"too little excitation ({steps} step(s), excursions {snr:.2g}x the residual; "
            f"needs {MIN_STEPS} steps and {MIN_EXCURSION_SNR:g}x): record a step test, "
            f"steps of at least {MIN_EXCURSION_SNR * 2 * fit.residual_rms:.3g} ppm in the "
            f"model, each held longer than {drift_window:g} s / 4, or fit a longer recording")
    if not fit.a_stderr <= MAX_A_STDERR_OK:  # NaN too
        advice.append(f"a is uncertain (+- {fit.a_stderr:.2g}, good is <= "
                      f"{MAX_A_STDERR_OK:g}): more or larger steps narrow it")
    if fit.tau_stderr > 0.5 * fit.sample_period:
        advice.append(f"tau is uncertain (+- {fit.tau_stderr:.2g} s, more than half a step "
                      f"of {fit.sample_period:g} s): the node's whole-step delay may be off "
                      "by one; more steps, or sharper ones, narrow it")
    return Verdict(good=not advice, residual_rms=fit.residual_rms, a_stderr=fit.a_stderr,
                   tau_stderr=fit.tau_stderr, at_edge=tuple(edges), steps=steps,
                   excursion_rms=exc, excursion_snr=snr, excited=excited,
                   advice=tuple(advice))
