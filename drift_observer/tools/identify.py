"""``drift-observer identify``: fit the sensor's pole ``a`` and pure delay ``tau`` from a bag.

The command line around the per-sample fit of :mod:`drift_observer.tools.identify_fit`
(issue 25 §2-§3, docs/mathematics.md), which owns the fit, its thresholds and exceptions and the
:class:`Identification` it returns (re-exported here). The sensor model is the paper's, eq.
(1)-(2), evaluated at every sensor sample's own log time (:func:`~drift_observer.tools.grid.
load_samples`: the model on the step grid, the samples at their own times, so a 1 Hz or
jittered sensor gives the a and tau of the same process sampled on the grid), with a
continuous delay and a slowly varying drift: a piecewise-linear function of time with knots
every ``drift_window`` seconds, plus, when the recording holds ``engine/speed`` and
``engine/fuel_mass``, a term on the drift map's nodes (``drift_map.*_breakpoints`` of the
params) so that a drift moving with the operating point does not bias ``a``.

The node rounds ``tau`` to whole steps (halves up), so the fitted ``a`` with ``tau`` is what
it runs; the integer scan is reported alongside for transparency. Confidence: standard errors
of ``a`` and ``tau``, the relative residual increase at the neighbouring integer delays, and
an excitation measure. A bag without excitation (no steps) is refused with
:class:`NoExcitationError`. The command ends with the verdict of
:mod:`~drift_observer.tools.fit_verdict` (residual, uncertainty, edges of the search ranges,
excitation, what to do).
"""

from __future__ import annotations

import argparse
import math

from ..errors import InputError
from ..io.params_file import base_params, with_fit
from .fit_verdict import NULL_REASONS as VERDICT_NULLS
from .fit_verdict import SearchRange, judge
from .grid import load_samples
from .identify_fit import (
    A_MAX,
    MAX_A_FIT,
    MAX_A_STDERR,
    MAX_FIT_ELEMENTS,
    MIN_EXCITATION_SNR,
    MIN_R2,
    DelayFit,
    Identification,
    IdentificationError,
    NoExcitationError,
    identify_arrays,
    identify_samples,
)
from .inputs import add_input_arguments, input_bag
from .options import add_topic_arguments
from .param_options import reporting_retired
from .report import add_report_arguments, check_report_output, emit_report

__all__ = [
    "A_MAX",
    "MAX_A_FIT",
    "MAX_A_STDERR",
    "MAX_FIT_ELEMENTS",
    "MIN_EXCITATION_SNR",
    "MIN_R2",
    "DelayFit",
    "Identification",
    "IdentificationError",
    "NoExcitationError",
    "add_arguments",
    "format_report",
    "identify_arrays",
    "run",
]


# --------------------------------------------------------------------------- command line


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``drift-observer identify``."""
    parser.add_argument("input", metavar="IN", help="bag (directory or .mcap), or an "
                        "MDF4/MDF3 or CSV recording (see the channel options)")
    add_topic_arguments(parser)
    add_input_arguments(parser)
    parser.add_argument("--params", metavar="YAML",
                        help="params file of the node (sample period, timeouts, max delay); "
                        "its other values are kept in --out")
    parser.add_argument("--sample-period", type=float, default=None,
                        help="node step period (s) the pole a refers to (default: the params "
                        "file's, else 0.1)")
    parser.add_argument("--sensor-timeout", type=float, default=None,
                        help="sensor samples older than this are not used (s, default: the "
                        "params file's, else 1.0), as in the node")
    parser.add_argument("--max-delay", type=float, default=None,
                        help="largest delay scanned (s, default: the params file's max_delay, "
                        "else 5.0)")
    parser.add_argument("--drift-window", type=float, default=20.0,
                        help="knot spacing of the slowly varying drift offset (s, default: "
                        "%(default)s)")
    parser.add_argument("--no-subsample", action="store_true",
                        help="fit whole-step delays only")
    add_report_arguments(parser, "write a params file for the node/replay: the complete "
                         "parameter set used (--params merged with the fitted a and tau, "
                         "max_delay raised if tau needs it)")


#: Why a JSON field is null (its value is not finite).
NULL_REASONS = {
    "delay_contrast": "unbounded: the fit's residual is zero (noise-free data) or no "
                      "neighbouring delay was scanned",
    "excitation_snr": "unbounded: the fit's residual is zero (noise-free data)",
    "tau_stderr": VERDICT_NULLS["tau_stderr"],
    **{f"verdict.{k}": v for k, v in VERDICT_NULLS.items()},
}


def run(args: argparse.Namespace) -> int:
    """``drift-observer identify``."""
    check_report_output(args, [args.input])
    with reporting_retired():
        base, node_only = base_params(
            args.params, sample_period=args.sample_period, sensor_timeout=args.sensor_timeout
        )
    scan = base.max_delay if args.max_delay is None else args.max_delay
    with input_bag(args, "identify") as bag:
        data = load_samples(bag, base, model_topic=args.model_topic,
                            sensor_topic=args.sensor_topic, truth_topic=None)
    try:
        res = identify_samples(data, base, max_delay=scan, drift_window=args.drift_window,
                               subsample=not args.no_subsample)
    except InputError as exc:  # IdentificationError, too little data: name the bag
        raise InputError(f"{args.input}: {exc}") from None
    try:
        params = with_fit(base, res.a, res.tau, scan)
    except InputError as exc:
        raise InputError(f"{args.input}: the fit is not a valid parameter set: {exc}") from None
    verdict = judge(res, data.grid.model, SearchRange(0.0, A_MAX, scan), args.drift_window)
    payload = {**res.as_dict(), "input": str(args.input), "verdict": verdict.as_dict()}
    text = "\n".join([format_report(res), *verdict.lines()])
    emit_report(args, payload, text, params, node_only, NULL_REASONS)
    return 0


def format_report(res: Identification) -> str:
    """Human-readable summary of an identification."""
    p = res.sample_period
    lines = [
        f"a               {res.a:.4f}  (+- {res.a_stderr:.2g}; time constant "
        f"{res.time_constant:.3f} s at {p:g} s steps)",
        f"tau             {res.tau:.3f} s  ("
        + ("whole steps" if math.isnan(res.tau_stderr) else f"+- {res.tau_stderr:.2g} s")
        + f"; {res.tau / p:.2f} steps; node uses {res.delay_steps} steps = "
        f"{res.delay_steps * p:.3f} s)",
        f"integer fit     d = {res.integer_fit.delay_steps}, a = {res.integer_fit.a:.4f}",
        f"fit             R2 = {res.r2:.4f} (of the non-drift variation), residual "
        f"{res.residual_rms:.3g} ppm RMS over {res.n_samples} samples",
        f"confidence      delay contrast {res.delay_contrast:.3g} (residual increase at "
        f"d +- 1), excitation {res.excitation_snr:.3g}x residual, {res.steps_detected} "
        "step(s) in the model",
        "drift           " + ("global" if res.op_nodes == 0 else
                              f"global + {res.op_nodes} operating-point nodes")
        + f" (knots every {res.drift_window:g} s)",
    ]
    return "\n".join(lines)
