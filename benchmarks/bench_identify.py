"""identify on the real-trace benches (issue 25 §2-§3): the CLI against the fit core's variants.

Owns the comparison, on the benches of :mod:`trace_bench` (recordings of
``../shared/data/bosch-gengine1``, drift global or op, model error white or AR(1), the four
sensor timings), of ``drift-observer identify`` run through the CLI on the bench's bag (column
"today": the package's identify, now the per-sample fit of
:mod:`drift_observer.tools.identify_fit`, with the operating-point term since the bags hold
``engine/speed`` and ``engine/fuel_mass``) with that fit core called directly on the same
samples (:func:`drift_observer.tools.grid.load_samples`) with a global drift only
("proto-global") and with the operating-point drift ("proto-op"). Truth: a 0.85, τ 0.6 s.
Goals (issue 25): a ±0.01 and τ ±0.1 s for every timing; on op-drift benches a ±0.005 and
τ ±0.05 s.

    PYTHONPATH=. .venv/bin/python benchmarks/bench_identify.py [--full] [--chain]

Default: recording 61, white model error (8 benches); ``--full``: both recordings, white and
AR(1) error (32). ``--chain``: also run ``tune`` → ``replay`` on today's fit and on the
prototype's (op) fit and print the RMSE of ``nox/estimate`` over the exact per-sample
reference (:func:`real_trace.score`). Skips with one line when the data are absent.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

# Small matrices: BLAS threads only contend (set before numpy loads).
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import reference_kf as ref
import trace_bench as tb
from real_trace import K0, cli_json, on_grid, run_chain, score

from drift_observer.tools import identify_fit as proto


def tau_to_steps(tau: float, period: float) -> int:
    """The node's whole-step delay (DESIGN §2: halves up, robust to rounding)."""
    from drift_observer.core.estimator import tau_to_steps as steps

    return steps(tau, period)


def load_samples(bag: Path) -> dict[str, Any]:
    """The bag as the per-sample fit reads it (:func:`drift_observer.tools.grid.load_samples`,
    default params): model, speed and fuel mass on the step grid, the sensor at its own log
    times on the grid's time axis (``model[k]`` at ``k·P``)."""
    from drift_observer.tools.grid import load_samples as load

    data = load(bag, truth_topic=None)
    return {"model": data.grid.model, "sensor": data.samples.values,
            "times": data.sample_times, "speed": data.speed, "fuel": data.fuel,
            "period": data.grid.sample_period}


def fit_proto(data: dict[str, Any], op: bool) -> dict[str, float]:
    """The fit core on the bag's samples (with or without the operating-point term)."""
    t0 = time.perf_counter()
    r = proto.identify_arrays(data["model"], data["sensor"], data["period"],
                              sensor_times=data["times"],
                              speed=data["speed"] if op else None,
                              fuel_mass=data["fuel"] if op else None)
    return {"a": r.a, "tau": r.tau, "a_se": r.a_stderr, "tau_se": r.tau_stderr,
            "rms": r.residual_rms, "s": time.perf_counter() - t0}


def run_bench(bench: tb.Bench, work: Path) -> dict[str, Any]:
    """Today's identify (CLI) and the prototype (global and op drift) on one bench's bag."""
    bag = work / "in"
    tb.write_bag(bench, bag)
    t0 = time.perf_counter()
    today = cli_json(["identify", str(bag)])
    t_today = time.perf_counter() - t0
    data = load_samples(bag)
    return {"bench": bench.name, "sensor": bench.timing.name,
            "today": {"a": float(today["a"]), "tau": float(today["tau"]), "s": t_today},
            "global": fit_proto(data, op=False), "op": fit_proto(data, op=True)}


def proto_chain(bench: tb.Bench, work: Path, a: float, tau: float) -> dict[str, Any]:
    """``tune`` → ``replay`` of the bench's bag from the prototype's ``a`` and ``tau``: what
    :func:`real_trace.score` reads (today's ``identify`` replaced by the prototype)."""
    from drift_observer.core.params import Params
    from drift_observer.io.params_file import with_fit, write_params_file

    bag = work / "in"
    write_params_file(work / "proto.yaml", with_fit(Params(), a, tau, 5.0))
    tune = cli_json(["tune", str(bag), "--params", str(work / "proto.yaml"),
                     "--out", str(work / "proto_tuned.yaml")])
    out = work / "proto_out"
    cli_json(["replay", str(bag), str(out), "--params", str(work / "proto_tuned.yaml"),
              "--drift-map", "--map-out", str(work / "proto_map.yaml"), "--force"])
    n = bench.model.size
    return {"a": a, "tau": tau, "rho": float(tune["noise_ratio"]),
            **{k: on_grid(out, f"nox/{k}", n) for k in ("estimate", "drift", "drift_std")}}


def chain_ratios(bench: tb.Bench, work: Path, row: dict[str, Any]) -> None:
    """Add the chain's ``nox/estimate`` RMSE / reference of today's and the prototype's fit."""
    today = score(bench, run_chain(bench, work))
    mine = score(bench, proto_chain(bench, work, row["op"]["a"], row["op"]["tau"]))
    row["chain"] = {"today": today["estimate_ratio"], "proto": mine["estimate_ratio"],
                    "rho_today": today["rho"], "rho_proto": mine["rho"]}
    for key in ("today", "op"):  # the exact per-sample KF run with the fitted a and delay
        fit = row[key]
        _, r = ref.best_per_sample(bench.model, bench.truth, bench.sensor_ns, bench.sensor,
                                   a=fit["a"], d=tau_to_steps(fit["tau"], tb.PERIOD),
                                   period_ns=tb.PERIOD_NS, k0=K0)
        row["chain"][f"kf_{key}"] = r / today["rmse_ref"]


def verdict(row: dict[str, Any], key: str) -> str:
    """``ok`` if the fit ``key`` meets the goal of its bench (module docstring)."""
    f = row[key]
    tol_a, tol_t = (0.005, 0.05) if " op " in f" {row['bench']} " else (0.01, 0.1)
    ok = abs(f["a"] - tb.A_TRUE) <= tol_a and abs(f["tau"] - tb.TAU_TRUE) <= tol_t
    return "ok" if ok else "MISS"


def print_table(rows: list[dict[str, Any]]) -> None:
    """One line per bench: a and τ of today's identify and of the prototype."""
    print(f"identify on the real-trace benches (truth a {tb.A_TRUE}, tau {tb.TAU_TRUE} s); "
          "goal a +-0.01, tau +-0.1 s (op benches: +-0.005, +-0.05 s)")
    print(f"{'bench':<17} {'sensor':<18} {'today a':>7} {'tau':>5}      "
          f"{'proto-global a':>14} {'tau':>5}      {'proto-op a':>10} {'+-':>6} {'tau':>5} "
          f"{'+-':>5}      {'s today':>7} {'s op':>5}")
    for r in rows:
        t, g, o = r["today"], r["global"], r["op"]
        print(f"{r['bench']:<17} {r['sensor']:<18} {t['a']:7.4f} {t['tau']:5.3f} "
              f"{verdict(r, 'today'):>4} {g['a']:14.4f} {g['tau']:5.3f} {verdict(r, 'global'):>4} "
              f"{o['a']:10.4f} {o['a_se']:6.4f} {o['tau']:5.3f} {o['tau_se']:5.3f} "
              f"{verdict(r, 'op'):>4} {t['s']:7.1f} {o['s']:5.1f}")
    if all("chain" in r for r in rows):
        print("\nRMSE / exact per-sample KF (true a, delay, best rho): identify -> tune -> "
              "replay (today's package) from today's fit and from the prototype's; and the "
              "exact per-sample KF (best rho) run with each fit's a and delay")
        print(f"{'bench':<17} {'sensor':<18} {'today':>7} {'proto':>7} {'rho today':>9} "
              f"{'rho proto':>9} {'KF today':>8} {'KF proto':>8}")
        for r in rows:
            c = r["chain"]
            print(f"{r['bench']:<17} {r['sensor']:<18} {c['today']:6.3f}x {c['proto']:6.3f}x "
                  f"{c['rho_today']:9.2e} {c['rho_proto']:9.2e} {c['kf_today']:7.3f}x "
                  f"{c['kf_op']:7.3f}x")
    for key in ("today", "global", "op"):
        err_a = np.array([abs(r[key]["a"] - tb.A_TRUE) for r in rows])
        err_t = np.array([abs(r[key]["tau"] - tb.TAU_TRUE) for r in rows])
        hits = sum(verdict(r, key) == "ok" for r in rows)
        print(f"  {key:<7} worst |a err| {err_a.max():.4f}  worst |tau err| {err_t.max():.3f} s"
              f"  goals met {hits}/{len(rows)}")


def main() -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--data", type=Path, default=tb.find_data())
    ap.add_argument("--full", action="store_true", help="both recordings, white and AR(1)")
    ap.add_argument("--chain", action="store_true", help="also tune -> replay (see above)")
    args = ap.parse_args()
    if not all((args.data / f).is_file() for f in tb.FILES):
        print(f"bench_identify: skipped, the data are not at {args.data}")
        return 0
    files = tb.FILES if args.full else tb.FILES[1:]
    errors = ("white", "ar1") if args.full else ("white",)
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="bench_identify.") as tmp:
        for f in files:
            trace = tb.load_trace(args.data / f)
            for drift in ("global", "op"):
                for error in errors:
                    for i, timing in enumerate(tb.TIMINGS):
                        bench = tb.make_bench(trace, drift, error, timing)
                        work = Path(tmp) / f"{trace.name}-{drift}-{error}-{i}"
                        work.mkdir()
                        rows.append(run_bench(bench, work))
                        if args.chain:
                            chain_ratios(bench, work, rows[-1])
                        print(f"# done {bench.name} {timing.name}", file=sys.stderr, flush=True)
    print_table(rows)
    return 0



if __name__ == "__main__":
    sys.exit(main())
