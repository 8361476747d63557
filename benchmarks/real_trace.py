"""Real-trace benches of issue 25: the package as a user runs it against exact references.

For each recording of ``../shared/data/bosch-gengine1``, drift kind (global, op), model error
(white, AR(1)) and sensor timing (:mod:`trace_bench`, which documents the benches), the bench
is written as a bag and run through ``drift-observer identify`` → ``tune --params`` →
``replay --params --drift-map`` (the CLI entry point, in this process), and scored against the
truth after the first 60 s:

* §1: RMSE of ``nox/estimate`` divided by that of the exact per-sample Kalman filter
  (:func:`reference_kf.best_per_sample`: true a and delay, best noise ratio), and the same for
  ``model + nox/drift`` of the same step (the estimate uses the state one step late); a last
  row per bench replays the 1 Hz jittered sensor at the noise ratio tuned for the 10 Hz grid,
  with the steady-state start and with a vague one (``initial_drift_ratio`` 1e6);
* §2/§3: identify's a and τ against the truth (0.85, 0.6 s);
* §4 (10 Hz grid sensor): RMSE of ``nox/estimate_map``, of ``m + θ̂`` and of the joint-KF map
  reference (:func:`reference_kf.best_joint_map`);
* §5: ``nox/drift_std`` at ±2σ against the drift the sensor saw (θ d steps back): coverage,
  RMS band / RMS error, and the worst tenth of the run's coverage.

    PYTHONPATH=. .venv/bin/python benchmarks/real_trace.py [--quick] [--data DIR] [--json]
        [--rates HZ ...]

``--quick``: recording 61 only, white model error only (about a quarter of the full run).
Skips with one line (exit 0) when the data folder is absent.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

sys.path.insert(0, str(Path(__file__).resolve().parent))

import reference_kf as ref
import trace_bench as tb
from trace_bench import Bench, FloatArray

SKIP_S = 60.0
#: ``initial_drift_ratio`` of the "vague start" row: the start left to the samples, as the
#: reference's prior (:data:`reference_kf.P0`).
VAGUE = 1e6
K0 = round(SKIP_S / tb.PERIOD)


def cli_json(argv: list[str]) -> dict[str, Any]:
    """Run ``drift-observer ARGV --json`` in this process; its JSON output."""
    from drift_observer.cli import main

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = main([*argv, "--json"])
    if code != 0:
        raise RuntimeError(f"drift-observer {' '.join(argv)}: exit {code}")
    out: dict[str, Any] = json.loads(buf.getvalue())
    return out


def on_grid(path: Path, topic: str, n: int) -> FloatArray:
    """A topic of a replay's output bag on the step grid (NaN where it has no message)."""
    from drift_observer.io.bags import read_series

    s = read_series(path, topic)
    k = (s.t_ns - tb.START_NS) // tb.PERIOD_NS
    out = np.full(n, np.nan)
    keep = (k >= 0) & (k < n) & ((s.t_ns - tb.START_NS) % tb.PERIOD_NS == 0)
    out[k[keep]] = s.values[keep]
    return out


def rmse(est: FloatArray, truth: FloatArray) -> float:
    """RMSE after the first ``SKIP_S`` (steps where ``est`` is finite)."""
    e = (est - truth)[K0:]
    return float(np.sqrt(np.nanmean(e ** 2)))


def coverage(drift: FloatArray, std: FloatArray, theta: FloatArray) -> dict[str, float]:
    """``nox/drift_std`` at ±2σ against θ d steps back (the drift the sensor saw)."""
    d = tb.DELAY_STEPS
    seen = np.concatenate((np.full(d, theta[0]), theta[: theta.size - d]))
    err = drift - seen
    ok = np.flatnonzero(np.isfinite(err) & np.isfinite(std))
    ok = ok[ok >= K0]
    inside = np.abs(err[ok]) <= 2.0 * std[ok]
    tenths = [float(np.mean(t)) for t in np.array_split(inside, 10)]
    return {"coverage": float(np.mean(inside)),
            "band_to_error": float(np.sqrt(np.mean(std[ok] ** 2) / np.mean(err[ok] ** 2))),
            "worst_tenth": min(tenths)}


def identify_tune(bench: Bench, work: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """identify → tune of the bench's bag (written to ``work/in`` if absent): their JSON; the
    tuned parameters are ``work/tuned.yaml``."""
    bag = work / "in"
    if not bag.exists():
        tb.write_bag(bench, bag)
    ident = cli_json(["identify", str(bag), "--out", str(work / "id.yaml")])
    tune = cli_json(["tune", str(bag), "--params", str(work / "id.yaml"),
                     "--out", str(work / "tuned.yaml")])
    return ident, tune


def replay_map(bench: Bench, work: Path, params: Path, out: Path,
               extra: list[str]) -> dict[str, Any]:
    """replay --drift-map of ``work/in`` with ``params``: the outputs on the grid and the
    learned nodes (the map is written to ``work/map.yaml``)."""
    cli_json(["replay", str(work / "in"), str(out), "--params", str(params),
              "--drift-map", "--map-out", str(work / "map.yaml"), "--force", *extra])
    n = bench.model.size
    res: dict[str, Any] = {name: on_grid(out, f"nox/{name}", n)
                           for name in ("estimate", "drift", "drift_std", "estimate_map")}
    res["learned_mask"] = learned_nodes(work / "map.yaml")
    return res


def with_parameter(src: Path, dst: Path, name: str, value: float) -> Path:
    """``dst``: the params file ``src`` (a tool's ``--out``) with ``name: value`` added, read
    and written as the tools read and write them."""
    from drift_observer.io.params_file import load_params_yaml, write_params_yaml
    from drift_observer.tools.report import PARAMS_SECTION

    write_params_yaml(dst, {**load_params_yaml(src), name: value}, PARAMS_SECTION)
    return dst


def run_chain(bench: Bench, work: Path, rho_override: float | None = None,
              initial_ratio: float = 0.0) -> dict[str, Any]:
    """identify → tune → replay of the bench's bag; the outputs on the grid and the fits.
    ``initial_ratio``: the replay's ``initial_drift_ratio`` (0: the steady-state start)."""
    ident, tune = identify_tune(bench, work)
    out = work / ("out" if rho_override is None else "out_rho")
    extra = [] if rho_override is None else ["--noise-ratio", repr(rho_override)]
    params = work / "tuned.yaml"
    if initial_ratio:
        out = out.with_name(out.name + "_vague")
        params = with_parameter(params, work / "tuned_vague.yaml", "initial_drift_ratio",
                                initial_ratio)
    res: dict[str, Any] = {"a": float(ident["a"]), "tau": float(ident["tau"]),
                           "rho": float(tune["noise_ratio"]) if rho_override is None
                           else rho_override}
    res.update(replay_map(bench, work, params, out, extra))
    return res


def learned_nodes(path: Path) -> npt.NDArray[np.bool_]:
    """Nodes of a map file (``replay --map-out``) that have learned (speed-major)."""
    import yaml

    doc = yaml.safe_load(path.read_text())
    out: npt.NDArray[np.bool_] = np.isfinite(np.asarray(doc["values"], dtype=float)).ravel()
    return out


def score(bench: Bench, chain: dict[str, Any]) -> dict[str, Any]:
    """§1, §2 and §5 figures of one bench (module docstring)."""
    rho_ref, rmse_ref = ref.best_per_sample(bench.model, bench.truth, bench.sensor_ns,
                                            bench.sensor, a=tb.A_TRUE, d=tb.DELAY_STEPS,
                                            period_ns=tb.PERIOD_NS, k0=K0)
    r_est = rmse(chain["estimate"], bench.truth)
    r_same = rmse(bench.model + chain["drift"], bench.truth)
    return {"bench": bench.name, "sensor": bench.timing.name, "a": chain["a"],
            "tau": chain["tau"], "rho": chain["rho"], "rho_ref": rho_ref, "rmse_ref": rmse_ref,
            "rmse_estimate": r_est, "rmse_same_step": r_same,
            "estimate_ratio": r_est / rmse_ref, "same_step_ratio": r_same / rmse_ref,
            **coverage(chain["drift"], chain["drift_std"], bench.theta)}


def joint_reference(bench: Bench, rho_ref: float) -> tuple[float, float, float]:
    """The joint-KF map reference of a 10 Hz grid bench: ``(q_theta, q_node, rmse)``."""
    y = tb.sensor_on_grid(bench)
    return ref.best_joint_map(bench.model, bench.truth, y, bench.weights, a=tb.A_TRUE,
                              d=tb.DELAY_STEPS, k0=K0, node_prior=25.0 ** 2,
                              r=tb.SENSOR_NOISE ** 2, q_theta0=rho_ref * tb.SENSOR_NOISE ** 2)


def map_row(bench: Bench, chain: dict[str, Any], rho_ref: float,
            joint: tuple[float, float, float] | None = None) -> dict[str, Any]:
    """§4 figures of one 10 Hz grid bench: map, m + θ̂ and the joint-KF reference (``joint``
    of :func:`joint_reference`, computed when None)."""
    q_t, q_n, r_joint = joint_reference(bench, rho_ref) if joint is None else joint
    r_map = rmse(chain["estimate_map"], bench.truth)
    r_obs = rmse(chain["estimate"], bench.truth)
    visited = bench.weights.mean(axis=0) >= 0.02  # share of the interpolation weight
    learned = f"{int(np.count_nonzero(visited & chain['learned_mask']))}/{int(visited.sum())}"
    touched = bench.weights.max(axis=0) >= 0.05  # ever weighed at >= 5 %
    reached = f"{int(np.count_nonzero(touched & chain['learned_mask']))}/{int(touched.sum())}"
    return {"bench": bench.name, "rmse_map": r_map, "rmse_obs": r_obs, "rmse_joint": r_joint,
            "q_theta": q_t, "q_node": q_n, "map_to_obs": r_map / r_obs,
            "map_to_joint": r_map / r_joint, "joint_to_obs": r_joint / r_obs,
            "learned": learned, "reached": reached}


def run_group(trace: tb.Trace, drift: str, error: str, tmp: Path,
              timings: tuple[tb.Timing, ...] = tb.TIMINGS) -> dict[str, list[Any]]:
    """Every timing of one (recording, drift, error), plus the 1 Hz at the 10 Hz noise ratio
    (``timings[0]`` is the 10 Hz grid sensor)."""
    rows: list[dict[str, Any]] = []
    maps: list[dict[str, Any]] = []
    rho10 = None
    for i, timing in enumerate(timings):
        bench = tb.make_bench(trace, drift, error, timing)
        work = tmp / f"{trace.name}-{drift}-{error}-{i}"
        work.mkdir()
        chain = run_chain(bench, work)
        rows.append(score(bench, chain))
        if i == 0:
            rho10 = chain["rho"]
            maps.append(map_row(bench, chain, rows[-1]["rho_ref"]))
        if timing.rate == 1.0 and timing.jitter > 0.0 and rho10 is not None:
            row = score(bench, run_chain(bench, work, rho_override=rho10))
            row["sensor"] = "1 Hz jit., 10 Hz rho"
            rows.append(row)
            row = score(bench, run_chain(bench, work, rho_override=rho10,
                                         initial_ratio=VAGUE))
            row["sensor"] = "  same, vague start"
            rows.append(row)
    return {"rows": rows, "maps": maps}


def print_map_table(maps: list[dict[str, Any]]) -> None:
    """The table of §4 (module docstring)."""
    print("\n§4 drift map, 10 Hz grid sensor: RMSE of nox/estimate_map, m + θ̂ (nox/estimate) "
          "and the joint KF over [θ, nodes]; nodes learned of those with >= 2 % of the weight, "
          "and of those ever weighed >= 5 %")
    print(f"{'bench':<19} {'map':>6} {'m+θ̂':>6} {'joint':>6} {'map/m+θ̂':>9} {'map/joint':>9} "
          f"{'joint/m+θ̂':>10} {'learned/visited':>15} {'of >= 5 %':>9}")
    for m in maps:
        print(f"{m['bench']:<19} {m['rmse_map']:6.2f} {m['rmse_obs']:6.2f} "
              f"{m['rmse_joint']:6.2f} {m['map_to_obs']:9.3f} {m['map_to_joint']:9.3f} "
              f"{m['joint_to_obs']:10.3f} {m['learned']:>15} {m['reached']:>9}")


def print_tables(rows: list[dict[str, Any]], maps: list[dict[str, Any]]) -> None:
    """The tables of §1-§5 (module docstring)."""
    print(f"real-trace benches (gengine1; a {tb.A_TRUE}, tau {tb.TAU_TRUE} s, sensor noise "
          f"{tb.SENSOR_NOISE} ppm; model error white {tb.WHITE_ERROR} ppm or AR(1) "
          f"{tb.AR_ERROR} ppm, r(1 s) 0.36; RMSE after {SKIP_S:.0f} s)")
    print("\n§1-§3 identify -> tune -> replay against the exact per-sample KF (true a, delay, "
          "best rho)")
    print(f"{'bench':<19} {'sensor':<21} {'a':>6} {'tau':>5} {'rho':>8} {'rho ref':>8} "
          f"{'RMSE ref':>8} {'estimate':>8} {'m+drift':>8}")
    for r in rows:
        print(f"{r['bench']:<19} {r['sensor']:<21} {r['a']:6.3f} {r['tau']:5.2f} "
              f"{r['rho']:8.1e} {r['rho_ref']:8.1e} {r['rmse_ref']:8.2f} "
              f"{r['estimate_ratio']:7.3f}x {r['same_step_ratio']:7.3f}x")
    print("\n§1 summary: nox/estimate RMSE / reference, mean and worst over the benches "
          "(m + nox/drift of the same step in brackets)")
    for name in dict.fromkeys(r["sensor"] for r in rows):
        est = [r["estimate_ratio"] for r in rows if r["sensor"] == name]
        same = [r["same_step_ratio"] for r in rows if r["sensor"] == name]
        print(f"  {name:<21} mean {np.mean(est):6.3f}x  worst {max(est):6.3f}x   "
              f"({np.mean(same):6.3f}x, {max(same):6.3f}x)")
    print_map_table(maps)
    print("\n§5 nox/drift_std at ±2σ against θ d steps back")
    print(f"{'bench':<19} {'sensor':<21} {'coverage':>8} {'band/err':>8} {'worst 10th':>10}")
    for r in rows:
        print(f"{r['bench']:<19} {r['sensor']:<21} {100 * r['coverage']:7.1f}% "
              f"{r['band_to_error']:8.2f} {100 * r['worst_tenth']:9.1f}%")


def main() -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--data", type=Path, default=tb.find_data())
    ap.add_argument("--quick", action="store_true", help="recording 61, white error only")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--rates", type=float, nargs="*", default=[], metavar="HZ",
                    help="also these sensor rates, 50 ms phase, ±30 ms jitter (e.g. 2 5)")
    args = ap.parse_args()
    timings = tb.TIMINGS + tuple(tb.Timing(f"{r:g} Hz +50ms ±30ms", r, 0.05, 0.03)
                                 for r in args.rates)
    if not all((args.data / f).is_file() for f in tb.FILES):
        print(f"real_trace: skipped, the data are not at {args.data}")
        return 0
    files = tb.FILES[1:] if args.quick else tb.FILES
    errors = ("white",) if args.quick else ("white", "ar1")
    rows: list[dict[str, Any]] = []
    maps: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="real_trace.") as tmp:
        for f in files:
            trace = tb.load_trace(args.data / f)
            for drift in ("global", "op"):
                for error in errors:
                    got = run_group(trace, drift, error, Path(tmp), timings)
                    rows += got["rows"]
                    maps += got["maps"]
    if args.json:
        print(json.dumps({"rows": rows, "maps": maps}, indent=1))
    else:
        print_tables(rows, maps)
    return 0


if __name__ == "__main__":
    sys.exit(main())
