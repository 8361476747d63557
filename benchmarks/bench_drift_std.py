"""Issue 25 §6 for ``nox/drift_std``: :class:`DriftStd` per step, before/after in one run.

    .venv/bin/python benchmarks/bench_drift_std.py [--before SRC] [--duration 3600]
        [--repeats 3] [--bags DIR]

Three synth soi-steps bags (``--duration`` s each): the sensor on the 10 Hz grid (``--jitter
0``), jittered at 10 Hz (synth's default 2 ms stamp jitter: every step an event step) and at 1 Hz
(``--sensor-rate 1 --sensor-jitter 0.03``). A replay of each records the calls the pipeline
makes to :meth:`DriftStd.run`; the two trees (``--before SRC``, default ``/work/main``, and
this one) then each run in their own process (their tree on ``PYTHONPATH``, alternating,
``--repeats`` times, the fastest of each) over the recorded steps:

* ``run``: in replay's calls (thousands of steps each);
* ``step()``: one :meth:`DriftStd.step` per step (the node);
* ``cuts``: ``run`` over the steps cut at random into calls of 1..300 steps.

Printed: µs per step (CPU time of the worker) before and after and their ratio, and the
largest relative difference of the outputs after vs before (each way of calling) and of
``step()`` and ``cuts`` against ``run`` within the tree.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pickle
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve()
ROOT = HERE.parent.parent
BAGS = {
    "grid 10 Hz": ("--jitter", "0"),
    "jittered 10 Hz": (),
    "1 Hz": ("--sensor-rate", "1", "--sensor-jitter", "0.03"),
}
MODES = ("run", "step", "cuts")


def capture(bag: str, out: str) -> None:
    """Replay ``bag`` and pickle the calls to ``DriftStd.run`` (and its a, ρ, window)."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from band_bench import recording

    from drift_observer.core.params import Params
    from drift_observer.tools.replay import replay_bag

    setup: list[tuple[float, float, int]] = []
    with recording(setup) as calls, tempfile.TemporaryDirectory() as tmp:
        replay_bag(bag, Path(tmp) / "out", Params(), overwrite=True)
    with open(out, "wb") as f:
        pickle.dump({"setup": setup[0], "calls": calls}, f)


def _cuts(calls: list[tuple[Any, ...]], seed: int = 1) -> list[tuple[Any, ...]]:
    """The steps of ``calls`` cut at random into calls of 1..300 steps."""
    theta = np.concatenate([c[1] for c in calls])
    upd = np.concatenate([c[2] for c in calls])
    ev: list[Any] = []
    for c in calls:
        ev += [None] * c[1].size if c[3] is None else c[3]
    rng = np.random.default_rng(seed)
    out: list[tuple[Any, ...]] = []
    i, prev = 0, calls[0][0]
    while i < theta.size:
        j = min(theta.size, i + int(rng.integers(1, 301)))
        out.append((prev, theta[i:j], upd[i:j], ev[i:j]))
        prev, i = float(theta[j - 1]), j
    return out


def worker(cap: str, mode: str, out: str) -> None:
    """Time one way of calling over the captured steps; save the outputs to ``out``."""
    from drift_observer.core.drift_std import DriftStd

    with open(cap, "rb") as f:
        d = pickle.load(f)
    a, rho, window = d["setup"]
    calls = d["calls"] if mode != "cuts" else _cuts(d["calls"])
    ds = DriftStd(a, rho, window)
    res: list[Any] = []
    c0 = time.process_time()
    if mode == "step":
        step = ds.step
        for tb, th, up, ev in calls:
            prev = tb
            for i, t in enumerate(th.tolist()):
                res.append(step(prev, t, bool(up[i]), None if ev is None else ev[i]))
                prev = t
    else:
        for tb, th, up, ev in calls:
            res.append(ds.run(tb, th, up, ev))
    spent = time.process_time() - c0
    vals = np.asarray(res, dtype=np.float64) if mode == "step" else np.concatenate(res)
    np.save(out, vals)
    print(json.dumps({"s": spent, "n": int(vals.size)}))


def run_worker(src: Path, *args: str) -> Any:
    env = {**os.environ, "PYTHONPATH": str(src)}
    done = subprocess.run([sys.executable, str(HERE), "--worker", *args], env=env,
                          capture_output=True, text=True, check=True, cwd=src)
    return json.loads(done.stdout.strip().splitlines()[-1])


def rel_diff(x: np.ndarray, y: np.ndarray) -> float:
    """The largest ``|x - y| / max(|x|, |y|)`` (NaN in both: equal; NaN in one: inf)."""
    if x.shape != y.shape:
        return math.inf
    nx, ny = np.isnan(x), np.isnan(y)
    if bool(np.any(nx != ny)):
        return math.inf
    k = ~nx
    den = np.maximum(np.abs(x[k]), np.abs(y[k]))
    d = np.abs(x[k] - y[k])
    with np.errstate(invalid="ignore", divide="ignore"):
        r = np.where(den > 0.0, d / den, 0.0)
    return float(r.max()) if r.size else 0.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", default=None,
                    help="source tree before (PYTHONPATH; without it: skipped, one line)")
    ap.add_argument("--duration", type=float, default=3600.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--bags", default=None, help="directory to keep the bags in (reused)")
    ap.add_argument("--bag", action="append", default=[], metavar="LABEL=PATH",
                    help="another bag to time (e.g. a real-trace bench's, trace_bench.write_bag)")
    ap.add_argument("--no-synth", action="store_true", help="only the --bag bags")
    ap.add_argument("--worker", nargs=3, metavar=("CAPTURE", "MODE", "OUT"), default=None)
    ap.add_argument("--capture", nargs=2, metavar=("BAG", "OUT"), default=None)
    args = ap.parse_args()
    if args.worker:
        worker(*args.worker)
        return 0
    if args.capture:
        capture(*args.capture)
        return 0
    if args.before is None:
        print("bench_drift_std: skipped, give --before (a source tree to time against this one)")
        return 0
    sides = {"before": Path(args.before).resolve(), "after": ROOT}
    with tempfile.TemporaryDirectory() as tmp:
        bags = Path(args.bags) if args.bags else Path(tmp)
        bags.mkdir(parents=True, exist_ok=True)
        rows = []
        todo: list[tuple[str, tuple[str, ...] | None, Path]] = [] if args.no_synth else [
            (name, extra, bags / f"bench{k}-{args.duration:g}.mcap")
            for k, (name, extra) in enumerate(BAGS.items())]
        todo += [(b.split("=", 1)[0], None, Path(b.split("=", 1)[1])) for b in args.bag]
        for k, (name, extra, bag) in enumerate(todo):
            if extra is not None and not bag.exists():
                subprocess.run([sys.executable, "-m", "drift_observer.cli", "synth",
                                "--scenario", "soi-steps", "--duration", str(args.duration),
                                *extra, str(bag)], check=True, capture_output=True,
                               env={**os.environ, "PYTHONPATH": str(ROOT)})
            cap = str(Path(tmp) / f"cap{k}.pkl")
            subprocess.run([sys.executable, str(HERE), "--capture", str(bag), cap], check=True,
                           env={**os.environ, "PYTHONPATH": str(ROOT)})
            best = {(s, m): math.inf for s in sides for m in MODES}
            for rep in range(args.repeats):
                order = list(sides) if rep % 2 == 0 else list(sides)[::-1]
                for side in order:
                    for mode in MODES:
                        r = run_worker(sides[side], cap, mode,
                                       str(Path(tmp) / f"{side}-{k}-{mode}.npy"))
                        best[side, mode] = min(best[side, mode], r["s"] / r["n"] * 1e6)
            vals = {(s, m): np.load(Path(tmp) / f"{s}-{k}-{m}.npy") for s in sides for m in MODES}
            rows.append((name, best, vals))
        synth = "" if args.no_synth else f", synth bags of {args.duration:g} s"
        print(f"DriftStd per step, µs (fastest of {args.repeats} alternating runs{synth}; "
              f"before = {sides['before']})")
        print(f"  {'bag':22}{'call':8}{'before':>9}{'after':>9}{'after/before':>14}"
              f"{'rel diff vs before':>20}{'vs run (after)':>16}")
        for name, best, vals in rows:
            for mode in MODES:
                b, a = best["before", mode], best["after", mode]
                d = rel_diff(vals["after", mode], vals["before", mode])
                dr = rel_diff(vals["after", mode], vals["after", "run"])
                print(f"  {name:22}{mode:8}{b:9.2f}{a:9.2f}{a / b:14.2f}{d:20.1e}{dr:16.1e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
