"""``nox/drift_std`` under coloured model error (issue 25 §5): today's DriftStd against proto_band.

For every bench the package is run as a user runs it (``identify`` → ``tune`` → ``replay``,
the CLI entry points in this process) and its output ``nox/drift`` is read on the step grid.
The drift_std estimators are then fed the inputs the pipeline gives them
(:meth:`DriftStd.run`: θ̂ before the first step, θ̂ after each step, whether the sensor
updated it — a step updated θ̂ exactly when ``nox/drift`` moved: the steady-state filter's θ̂ is
constant over a prediction) and scored against the true drift:

* coverage: share of steps with ``|θ̂ - θ| <= 2σ`` (after the first 60 s);
* band/err: RMS of σ over RMS of ``θ̂ - θ`` (1 = the band has the error's size);
* worst tenth: the lowest coverage of the ten consecutive tenths of the run.

Benches:

* real-trace (:mod:`trace_bench`, :mod:`real_trace`): recordings 53 and 61 of
  ``../shared/data/bosch-gengine1``, global and op drift, white and AR(1) model error, the four
  sensor timings, plus the 1 Hz jittered sensor at the 10 Hz noise ratio; the truth is θ d steps
  back (the drift the sensor saw), as in real_trace.py. Skipped with one line without the data.
* synthetic: ``drift-observer synth --scenario soi-steps / eudc / op-map`` (seed 0), the truth
  ``nox/true_drift`` held at the step times (as replay scores it).

Goals (issue 25 §5): coverage 90-98 %, band/err 0.9-1.4, worst tenth >= 80 % on every bench.
The replay outputs are cached (``--cache``, default a temporary folder), so a second run with
the same folder only evaluates.

    PYTHONPATH=. .venv/bin/python benchmarks/study_band.py [--quick] [--cache DIR] [--json]

``--quick``: recording 61 and soi-steps only.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

sys.path.insert(0, str(Path(__file__).resolve().parent))

import proto_band
import real_trace as rt
import trace_bench as tb
from trace_bench import FloatArray

from drift_observer.core.drift_std import DriftStd

SKIP_S = 60.0
WINDOW = 1000  # drift_std_window 100 s at 0.1 s (the default)
SYNTH = ("soi-steps", "eudc", "op-map")


@dataclass(frozen=True)
class Case:
    """One bench's replay: θ̂ on the grid, the published std, the truth it is scored against."""

    name: str
    sensor: str
    a: float
    rho: float
    drift: FloatArray
    published_std: FloatArray
    truth: FloatArray
    skip: int  # steps not scored at the start

    def to_npz(self, path: Path) -> None:
        np.savez(path, name=self.name, sensor=self.sensor, a=self.a, rho=self.rho,
                 drift=self.drift, published_std=self.published_std, truth=self.truth,
                 skip=self.skip)

    @classmethod
    def from_npz(cls, path: Path) -> Case:
        z = np.load(path)
        return cls(str(z["name"]), str(z["sensor"]), float(z["a"]), float(z["rho"]),
                   z["drift"], z["published_std"], z["truth"], int(z["skip"]))


def steps_of(
    drift: FloatArray, initial: float = 0.0
) -> tuple[float, FloatArray, npt.NDArray[np.bool_]]:
    """``(theta_before, theta, updated)`` of :meth:`DriftStd.run` from ``nox/drift``; θ̂
    before the first step is ``initial`` (the parameter ``initial_drift``, 0 on the benches)."""
    first = int(np.flatnonzero(np.isfinite(drift))[0])
    th = drift[first:]
    prev = np.concatenate(([initial], th[:-1]))
    upd: npt.NDArray[np.bool_] = th != prev
    return initial, th, upd


def score(drift: FloatArray, std: FloatArray, truth: FloatArray, skip: int) -> dict[str, float]:
    """Coverage at ±2σ, band/err RMS and the worst tenth (module docstring)."""
    err = drift - truth
    ok = np.flatnonzero(np.isfinite(err) & np.isfinite(std))
    ok = ok[ok >= skip]
    inside = np.abs(err[ok]) <= 2.0 * std[ok]
    tenths = [float(np.mean(t)) for t in np.array_split(inside, 10)]
    return {"coverage": float(np.mean(inside)),
            "band_to_error": float(np.sqrt(np.mean(std[ok] ** 2) / np.mean(err[ok] ** 2))),
            "worst_tenth": min(tenths)}


def evaluate(case: Case) -> dict[str, Any]:
    """Today's DriftStd and the prototype on one case."""
    th0, th, upd = steps_of(case.drift)
    pad = case.drift.size - th.size
    today = DriftStd(case.a, case.rho, WINDOW).run(th0, th, upd)
    proto = proto_band.BandStd(case.a, case.rho, WINDOW).run(th0, th, upd)
    full = {k: np.concatenate((np.full(pad, np.nan), v)) for k, v in
            (("today", today), ("proto", proto))}
    pub = case.published_std
    both = np.isfinite(pub) & np.isfinite(full["today"]) & (pub > 0.0)
    repro = float(np.max(np.abs(pub[both] - full["today"][both]) / pub[both])) if both.any() \
        else float("nan")
    return {"bench": case.name, "sensor": case.sensor, "a": case.a, "rho": case.rho,
            "repro": repro,
            "today": score(case.drift, full["today"], case.truth, case.skip),
            "proto": score(case.drift, full["proto"], case.truth, case.skip)}


# ----------------------------------------------------------------------------- collection


def real_cases(data: Path, cache: Path, quick: bool) -> list[Case]:
    """The real-trace benches (module docstring), replayed once per cache folder."""
    out: list[Case] = []
    files = tb.FILES[1:] if quick else tb.FILES
    for f in files:
        trace = tb.load_trace(data / f)
        for drift in ("global", "op"):
            for error in ("white", "ar1"):
                rho10: float | None = None
                for i, timing in enumerate(tb.TIMINGS):
                    bench = tb.make_bench(trace, drift, error, timing)
                    d = tb.DELAY_STEPS
                    seen = np.concatenate((np.full(d, bench.theta[0]),
                                           bench.theta[: bench.theta.size - d]))
                    runs: list[tuple[str, float | None]] = [(timing.name, None)]
                    if timing.rate == 1.0 and timing.jitter > 0.0 and rho10 is not None:
                        runs.append(("1 Hz jit., 10 Hz rho", rho10))
                    for label, rho in runs:
                        key = f"{trace.name}-{drift}-{error}-{i}-{'t' if rho is None else 'r'}"
                        path = cache / f"{key}.npz"
                        if not path.exists():
                            work = cache / key
                            work.mkdir(exist_ok=True)
                            ch = rt.run_chain(bench, work, rho_override=rho)
                            Case(bench.name, label, ch["a"], ch["rho"], ch["drift"],
                                 ch["drift_std"], seen, rt.K0).to_npz(path)
                        case = Case.from_npz(path)
                        if i == 0 and rho is None:
                            rho10 = case.rho
                        out.append(case)
    return out


def synth_bag(bag: Path, scenario: str) -> None:
    """``drift-observer synth --scenario SCENARIO --seed 0`` into ``bag`` (in this process)."""
    import contextlib
    import io

    from drift_observer.cli import main as cli_main

    with contextlib.redirect_stdout(io.StringIO()):
        code = cli_main(["synth", str(bag), "--scenario", scenario, "--seed", "0", "--force"])
    if code != 0:
        raise RuntimeError(f"drift-observer synth --scenario {scenario}: exit {code}")


def replayed_band(bag: Path, res: Path) -> tuple[FloatArray, FloatArray, FloatArray, float]:
    """A synthetic bag's replay ``res``: ``nox/drift`` per step, ``nox/drift_std`` on the same
    steps (NaN where none), the bag's true drift held at each step, and the step period (s)."""
    from drift_observer.core.topics import TRUE_DRIFT_TOPIC
    from drift_observer.io.bags import read_series

    drift = read_series(res, "nox/drift")
    std = read_series(res, "nox/drift_std")
    true = read_series(bag, TRUE_DRIFT_TOPIC)
    idx = np.searchsorted(true.t_ns, drift.t_ns, side="right") - 1
    truth: FloatArray = np.where(idx >= 0, true.values[np.maximum(idx, 0)], np.nan)
    pos = np.searchsorted(drift.t_ns, std.t_ns)
    std_grid: FloatArray = np.full(drift.t_ns.size, np.nan)
    std_grid[pos] = std.values
    return drift.values, std_grid, truth, float(np.median(np.diff(drift.t_ns))) / 1e9


def synth_cases(cache: Path, quick: bool) -> list[Case]:
    """The synthetic benches (module docstring), replayed once per cache folder."""
    out: list[Case] = []
    for scen in SYNTH[:1] if quick else SYNTH:
        path = cache / f"synth-{scen}.npz"
        if not path.exists():
            work = cache / f"synth-{scen}"
            work.mkdir(exist_ok=True)
            bag = work / "in"
            if not bag.exists():
                synth_bag(bag, scen)
            ident = rt.cli_json(["identify", str(bag), "--out", str(work / "id.yaml")])
            tune = rt.cli_json(["tune", str(bag), "--params", str(work / "id.yaml"),
                                "--out", str(work / "tuned.yaml")])
            res = work / "out"
            rt.cli_json(["replay", str(bag), str(res), "--params", str(work / "tuned.yaml"),
                         "--force"])
            drift, std_grid, truth, period = replayed_band(bag, res)
            Case(f"synth {scen}", "10 Hz (synth)", float(ident["a"]),
                 float(tune["noise_ratio"]), drift, std_grid, truth,
                 round(SKIP_S / period)).to_npz(path)
        out.append(Case.from_npz(path))
    return out


# ----------------------------------------------------------------------------- output


def print_table(rows: list[dict[str, Any]]) -> None:
    """Per bench: coverage, band/err and worst tenth, today and the prototype."""
    print("nox/drift_std at ±2σ: today's DriftStd | proto_band.BandStd "
          "(goals: coverage 90-98 %, band/err 0.9-1.4, worst tenth >= 80 %)")
    print(f"{'bench':<19} {'sensor':<21} {'cov':>6} {'b/e':>5} {'w10':>6} | "
          f"{'cov':>6} {'b/e':>5} {'w10':>6}  {'ok':>3}")
    for r in rows:
        t, p = r["today"], r["proto"]
        ok = (0.90 <= p["coverage"] <= 0.98 and 0.9 <= p["band_to_error"] <= 1.4
              and p["worst_tenth"] >= 0.8)
        print(f"{r['bench']:<19} {r['sensor']:<21} {100 * t['coverage']:5.1f}% "
              f"{t['band_to_error']:5.2f} {100 * t['worst_tenth']:5.1f}% | "
              f"{100 * p['coverage']:5.1f}% {p['band_to_error']:5.2f} "
              f"{100 * p['worst_tenth']:5.1f}%  {'yes' if ok else 'NO':>3}")
    for k in ("today", "proto"):
        cov = [r[k]["coverage"] for r in rows]
        be = [r[k]["band_to_error"] for r in rows]
        w10 = [r[k]["worst_tenth"] for r in rows]
        print(f"  {k:<6} coverage {100 * min(cov):.1f}-{100 * max(cov):.1f} %, band/err "
              f"{min(be):.2f}-{max(be):.2f}, worst tenth >= {100 * min(w10):.1f} %")
    worst = max(r["repro"] for r in rows)
    print(f"  (today's DriftStd fed from nox/drift reproduces the published nox/drift_std "
          f"to {worst:.1e} relative)")


def main() -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--data", type=Path, default=tb.find_data())
    ap.add_argument("--cache", type=Path, default=None, help="folder of the replay outputs")
    ap.add_argument("--quick", action="store_true", help="recording 61 and soi-steps only")
    ap.add_argument("--no-real", action="store_true", help="synthetic benches only")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="study_band.") as tmp:
        cache = args.cache if args.cache is not None else Path(tmp)
        cache.mkdir(parents=True, exist_ok=True)
        cases: list[Case] = []
        if args.no_real:
            pass
        elif all((args.data / f).is_file() for f in tb.FILES):
            cases += real_cases(args.data, cache, args.quick)
        else:
            print(f"study_band: real-trace benches skipped, the data are not at {args.data}")
        cases += synth_cases(cache, args.quick)
        rows = [evaluate(c) for c in cases]
    if args.json:
        print(json.dumps(rows, indent=1))
    else:
        print_table(rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
