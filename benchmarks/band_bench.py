"""Issue 25 §5 harness: ``nox/drift_std`` on every bench, from cached pipeline inputs.

Owns the fast loop of the band study: each bench (the real-trace ones of :mod:`real_trace` /
:mod:`trace_bench` and ``drift-observer synth``'s scenarios) is run once through the chain a
user runs (``identify`` → ``tune`` → ``replay``, in this process) while every call of
:meth:`DriftStd.run` made by the replay is recorded (θ̂ before, θ̂ after each step, the update
flags and the per-sample filter's :class:`StepEvent` list). The recording, the published
``nox/drift_std`` and the truth the band is scored against (θ d steps back for the real
traces, ``nox/true_drift`` on the synthetic ones) are cached (pickle, one file a bench), so any
band estimator with DriftStd's ``run`` is evaluated on exactly the pipeline's inputs in seconds.

The table is the §5 table of :mod:`real_trace` (its :func:`real_trace.coverage` criteria):
coverage at ±2σ after 60 s, RMS band / RMS error, the worst tenth; columns: the published
``nox/drift_std`` of the replay (the band of the checkout that filled the cache), DriftStd of
this checkout fed the recorded inputs with each event's sample times (``StepEvent.offsets``,
filled in from the bench) and without them (updates at the grid time), and with ``--oracle``
the ORACLE band (:mod:`band_oracle`: the same filter's error variance with the bench's true
noise terms) and the oracle scaled with hindsight to 95 % coverage (the best band of its
shape).

    PYTHONPATH=. .venv/bin/python benchmarks/band_bench.py --cache DIR [--quick] [--oracle]
        [--seed N]

``--seed N`` draws the real-trace benches' drift, model error and true node map anew
(``make_bench``): benches a band change was not chosen on (their keys end in ``-sN``).
"""

from __future__ import annotations

import argparse
import pickle
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import real_trace as rt
import trace_bench as tb
from trace_bench import FloatArray

from drift_observer.core import drift_std as ds_mod

WINDOW = 1000  # drift_std_window 100 s at 0.1 s (the default)
SKIP_S = 60.0
SYNTH = ("soi-steps", "eudc", "op-map")


@dataclass
class BandCase:
    """One bench: the replay's DriftStd inputs, its published band and the truth."""

    name: str
    sensor: str
    a: float
    rho: float
    calls: list[tuple[float, FloatArray, Any, Any]]
    drift: FloatArray  # nox/drift on the scored grid
    published: FloatArray  # nox/drift_std on that grid
    truth: FloatArray  # what the band is scored against
    skip: int
    steps: Any = None  # grid index of each recorded step (None: the last ones)
    info: dict[str, Any] = field(default_factory=dict)  # the bench's true terms


@contextmanager
def recording(
    setup: list[tuple[float, float, int]] | None = None,
) -> Iterator[list[tuple[float, FloatArray, Any, Any]]]:
    """Record every :meth:`DriftStd.run` call (inputs copied) while in the block; ``setup``
    (if given) gets the ``(a, noise_ratio, window)`` of the first call's DriftStd."""
    calls: list[tuple[float, FloatArray, Any, Any]] = []
    orig = ds_mod.DriftStd.run

    def run(self: Any, theta_before: float, theta: FloatArray, updated: Any,
            events: Any = None) -> FloatArray:
        if setup is not None and not setup:
            setup.append((self._a, self._rho, self.window))
        calls.append((float(theta_before), np.array(theta), np.array(updated),
                      None if events is None else list(events)))
        return orig(self, theta_before, theta, updated, events)

    ds_mod.DriftStd.run = run  # type: ignore[method-assign]
    try:
        yield calls
    finally:
        ds_mod.DriftStd.run = orig  # type: ignore[method-assign]


def chain(bag: Path, work: Path, extra: list[str]) -> tuple[dict[str, Any], dict[str, Any],
                                                          Path, list[Any]]:
    """identify → tune → replay (recorded); (identify, tune, output bag, recorded calls)."""
    ident = rt.cli_json(["identify", str(bag), "--out", str(work / "id.yaml")])
    tune = rt.cli_json(["tune", str(bag), "--params", str(work / "id.yaml"),
                        "--out", str(work / "tuned.yaml")])
    out = work / ("out" if not extra else "out_rho")
    with recording() as calls:
        rt.cli_json(["replay", str(bag), str(out), "--params", str(work / "tuned.yaml"),
                     "--force", *extra])
    return ident, tune, out, calls


def real_cases(data: Path, cache: Path, quick: bool, seed: int = 0) -> Iterator[BandCase]:
    """The real-trace benches (``real_trace`` §5 rows), cached; ``seed``: ``make_bench``'s
    (the drift, model error and true node map drawn; 0 is the table of the docs)."""
    files = tb.FILES[1:] if quick else tb.FILES
    for f in files:
        trace = tb.load_trace(data / f)
        for drift in ("global", "op"):
            for error in ("white", "ar1"):
                rho10: float | None = None
                for i, timing in enumerate(tb.TIMINGS):
                    bench = tb.make_bench(trace, drift, error, timing, seed=seed)
                    runs: list[tuple[str, float | None]] = [(timing.name, None)]
                    if timing.rate == 1.0 and timing.jitter > 0.0 and rho10 is not None:
                        runs.append(("1 Hz jit., 10 Hz rho", rho10))
                    for label, rho in runs:
                        key = f"{trace.name}-{drift}-{error}-{i}-{'t' if rho is None else 'r'}"
                        key += f"-s{seed}" if seed else ""
                        case = cached(cache / f"{key}.pkl",
                                      lambda b=bench, k=key, lab=label, r=rho:
                                      real_case(b, cache / k, lab, r))
                        if i == 0 and rho is None:
                            rho10 = case.rho
                        yield case


def real_case(bench: tb.Bench, work: Path, label: str, rho: float | None) -> BandCase:
    work.mkdir(parents=True, exist_ok=True)
    bag = work / "in"
    if not bag.exists():
        tb.write_bag(bench, bag)
    extra = [] if rho is None else ["--noise-ratio", repr(rho)]
    ident, tune, out, calls = chain(bag, work, extra)
    n = bench.model.size
    d = tb.DELAY_STEPS
    seen = np.concatenate((np.full(d, bench.theta[0]), bench.theta[: n - d]))
    drift = rt.on_grid(out, "nox/drift", n)
    info = {"kind": "real", "sensor_ns": bench.sensor_ns, "sensor_var": tb.SENSOR_NOISE ** 2,
            "error": bench.name.split()[-1], "theta": bench.theta, "d": d,
            "model": bench.model, "truth_nox": bench.truth, "drift_kind": bench.name.split()[1]}
    return BandCase(bench.name, label, float(ident["a"]),
                    float(tune["noise_ratio"]) if rho is None else rho, calls, drift,
                    rt.on_grid(out, "nox/drift_std", n), seen, rt.K0,
                    np.flatnonzero(np.isfinite(drift)), info)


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


def synth_cases(cache: Path, quick: bool) -> Iterator[BandCase]:
    """The synthetic benches (``SYNTH``), cached."""
    for scen in SYNTH[:1] if quick else SYNTH:
        yield cached(cache / f"synth-{scen}.pkl",
                     lambda s=scen: synth_case(cache / f"synth-{s}", s))


def synth_case(work: Path, scen: str) -> BandCase:

    work.mkdir(parents=True, exist_ok=True)
    bag = work / "in"
    if not bag.exists():
        synth_bag(bag, scen)
    ident, tune, res, calls = chain(bag, work, [])
    drift, std_grid, truth, period = replayed_band(bag, res)
    return BandCase(f"synth {scen}", "10 Hz (synth)", float(ident["a"]),
                    float(tune["noise_ratio"]), calls, drift, std_grid, truth,
                    round(SKIP_S / period), np.arange(drift.size), {"kind": "synth"})


def cached(path: Path, make: Callable[[], BandCase]) -> BandCase:
    if path.exists():
        with path.open("rb") as fh:
            case: BandCase = _Unpickler(fh).load()
        return case
    case = make()
    with path.open("wb") as fh:
        pickle.dump(case, fh)
    return case


class _Unpickler(pickle.Unpickler):
    """A cache written by this file run as a script names its classes ``__main__``."""

    def find_class(self, module: str, name: str) -> Any:
        if module == "__main__" and name == "BandCase":
            return BandCase
        return super().find_class(module, name)


def all_cases(cache: Path, quick: bool = False, seed: int = 0) -> list[BandCase]:
    """Every bench (real ones skipped with one line without the data; ``seed``: the real
    ones' :func:`real_cases`)."""
    cache.mkdir(parents=True, exist_ok=True)
    data = tb.find_data()
    out: list[BandCase] = []
    if all((data / f).is_file() for f in tb.FILES):
        out += list(real_cases(data, cache, quick, seed))
    else:
        print(f"band_bench: real-trace benches skipped, the data are not at {data}")
    out += list(synth_cases(cache, quick))
    return out


# ----------------------------------------------------------------------------- evaluation


def replay_band(case: BandCase, make: Callable[[float, float, int], Any]) -> FloatArray:
    """The band of ``make(a, rho, window)`` fed the recorded calls, on the case's grid."""
    est = make(case.a, case.rho, WINDOW)
    parts = [est.run(th0, th, upd, ev) for th0, th, upd, ev in case.calls]
    flat = np.concatenate(parts) if parts else np.empty(0)
    out = np.full(case.drift.size, np.nan)
    fin = np.flatnonzero(np.isfinite(case.drift))
    m = min(flat.size, fin.size)
    out[fin[fin.size - m:]] = flat[flat.size - m:]
    return out


def score(case: BandCase, std: FloatArray) -> dict[str, float]:
    """real_trace.coverage's three figures of ``std`` on this case."""
    err = case.drift - case.truth
    ok = np.flatnonzero(np.isfinite(err) & np.isfinite(std))
    ok = ok[ok >= case.skip]
    inside = np.abs(err[ok]) <= 2.0 * std[ok]
    tenths = [float(np.mean(t)) for t in np.array_split(inside, 10)]
    return {"coverage": float(np.mean(inside)),
            "band_to_error": float(np.sqrt(np.mean(std[ok] ** 2) / np.mean(err[ok] ** 2))),
            "worst_tenth": min(tenths)}


def meets(s: dict[str, float]) -> bool:
    return (0.90 <= s["coverage"] <= 0.98 and 0.9 <= s["band_to_error"] <= 1.4
            and s["worst_tenth"] >= 0.8)


def print_table(cases: list[BandCase], columns: dict[str, Callable[[BandCase], FloatArray]]
                ) -> None:
    """The §5 table, one column group per band."""
    head = f"{'bench':<17} {'sensor':<21}"
    for k in columns:
        head += f" | {k[:19]:>19}"
    print("§5 nox/drift_std at ±2σ: coverage, band/err, worst tenth (* = all goals met)")
    print(head)
    met = dict.fromkeys(columns, 0)
    for c in cases:
        line = f"{c.name:<17} {c.sensor:<21}"
        for k, f in columns.items():
            s = score(c, f(c))
            ok = meets(s)
            met[k] += ok
            line += (f" | {100 * s['coverage']:5.1f}% {s['band_to_error']:5.2f} "
                     f"{100 * s['worst_tenth']:5.1f}%{'*' if ok else ' '}")
        print(line, flush=True)
    print("goals met: " + ", ".join(f"{k} {v}/{len(cases)}" for k, v in met.items()))


def main() -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--cache", type=Path, required=True)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--oracle", action="store_true", help="add the oracle band")
    ap.add_argument("--collect", action="store_true", help="only fill the cache")
    ap.add_argument("--seed", type=int, default=0,
                    help="the real-trace benches' draw (make_bench); 0: the docs' table")
    args = ap.parse_args()
    cases = all_cases(args.cache, args.quick, args.seed)
    if args.collect:
        return 0
    cols: dict[str, Callable[[BandCase], FloatArray]] = {
        "published": lambda c: c.published,
        "DriftStd": lambda c: replay_band(with_offsets(c), ds_mod.DriftStd),
        "DriftStd, grid times": lambda c: replay_band(c, ds_mod.DriftStd),
    }
    if args.oracle:
        import band_oracle

        cols["oracle"] = band_oracle.oracle_band
        cols["oracle scaled to 95 %"] = lambda c: band_oracle.scaled_to_coverage(
            c, band_oracle.oracle_band(c))[1]
    print_table(cases, cols)
    return 0



def with_offsets(case: BandCase) -> BandCase:
    """The case with each event's sample times (``StepEvent.offsets``, periods after the step's
    start) filled in from the bench's own sample times (real-trace benches)."""
    if case.info.get("kind") != "real":
        return case
    per = tb.PERIOD_NS
    t = np.asarray(case.info["sensor_ns"])
    k = -(-t // per)
    offs: dict[int, list[float]] = {}
    for ti, ki in zip(t.tolist(), k.tolist()):
        offs.setdefault(ki, []).append((ti - (ki - 1) * per) / per)
    fin = np.flatnonzero(np.isfinite(case.drift))
    n_rec = sum(c[1].size for c in case.calls)
    grid = fin[fin.size - n_rec:]
    calls = []
    pos = 0
    for th0, th, upd, ev in case.calls:
        if ev is not None:
            new = []
            for i, e in enumerate(ev):
                if e is not None:
                    o = offs.get(int(grid[pos + i]), [])
                    e = ds_mod.StepEvent(e.z, e.p00, tuple(o)) if len(o) == len(e.z) else e
                new.append(e)
            ev = new
        calls.append((th0, th, upd, ev))
        pos += th.size
    return BandCase(case.name, case.sensor, case.a, case.rho, calls, case.drift,
                    case.published, case.truth, case.skip, case.steps, case.info)


if __name__ == "__main__":
    sys.exit(main())
