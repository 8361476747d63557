"""The drift map on the ``op-map`` bench: accuracy against ``m + θ̂``, the learned map, cost.

For each seed: a synthetic ``op-map`` bag (dwells at the grid's nodes, 1-3 s ramps, a drift
that depends on the operating point plus slow ageing, model noise ``--model-noise`` ppm), then
``replay`` with the map off and on (same bag, same parameters, defaults otherwise), and from
the outputs:

* RMSE vs ``nox/truth`` of ``nox/estimate`` (m + θ̂) and ``nox/estimate_map`` in the second
  half of the run (the map has seen every point by then);
* the median absolute error in the 3 s after each change of operating point (from the start
  of each ramp, second half);
* the learned map (``--map-out``) against the true one at the visited nodes, at the end (RMSE,
  ppm; the true drift there includes the ageing up to the end);
* replay throughput (input messages per second) with the map on and off, the fastest of
  ``--repeats`` alternating runs of each (goal: with the map >= 0.8x of without), and, for
  what the learner costs, with the map on but ``MapLearner.run`` replaced by a no-op (the map
  answers θ̂ and learns nothing; everything else, the extra outputs included, as with the map).

    .venv/bin/python benchmarks/bench_map.py [--seeds 0 1 2] [--duration 1200] [--model-noise 1]
        [--repeats 3]
"""

from __future__ import annotations

import argparse
import contextlib
import shutil
import statistics
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from unittest import mock

import numpy as np


def _run(root: Path, seed: int, duration: float, model_noise: float,
         repeats: int = 3) -> dict[str, float]:
    from drift_observer.core.params import Params
    from drift_observer.io.bags import read_scenario, read_series
    from drift_observer.io.map_file import load_map_yaml
    from drift_observer.tools.map_metrics import map_error, true_map
    from drift_observer.tools.replay import replay_bag
    from drift_observer.tools.synth import Scenario, write_scenario_bag

    bag = root / f"op-map-{seed}"
    write_scenario_bag(bag, Scenario(scenario="op-map", duration=duration, seed=seed,
                                     model_noise=model_noise))
    off = Params()
    on = Params.create(**{"drift_map.enabled": True})
    # Alternating runs, the fastest of each (the machine is shared: the least disturbed run).
    t_off = t_on = t_free = float("inf")
    for rep in range(repeats):
        t0 = time.perf_counter()
        r_off = replay_bag(bag, root / f"off-{seed}-{rep}", off)
        t_off = min(t_off, time.perf_counter() - t0)
        t0 = time.perf_counter()
        r_on = replay_bag(bag, root / f"on-{seed}-{rep}", on,
                          map_out=root / f"map-{seed}-{rep}.yaml")
        t_on = min(t_on, time.perf_counter() - t0)
        with learner_free():
            t0 = time.perf_counter()
            replay_bag(bag, root / f"free-{seed}-{rep}", on)
            t_free = min(t_free, time.perf_counter() - t0)
    out = root / f"on-{seed}-{repeats - 1}"
    truth = read_series(out, "nox/truth")
    est = read_series(out, "nox/estimate")
    est_map = read_series(out, "nox/estimate_map")

    def err(s: object) -> tuple[np.ndarray, np.ndarray]:
        t, v = s.t_ns, s.values  # type: ignore[attr-defined]
        i = np.searchsorted(truth.t_ns, t, side="right") - 1
        return t, v - truth.values[np.maximum(i, 0)]

    te, ee = err(est)
    tm, em = err(est_map)
    assert np.array_equal(te, tm)
    sc = read_scenario(bag)
    assert sc is not None
    start = int(sc["start_ns"])
    t_rel = (te - start) / 1e9
    half = t_rel >= duration / 2
    sched = sc["op_schedule"]
    changes = [sched[i][0] for i in range(1, len(sched) - 1)
               if sched[i][1:] == sched[i - 1][1:] and sched[i + 1][1:] != sched[i][1:]]
    post = np.zeros(te.size, dtype=bool)
    for c in changes:
        if c >= duration / 2:
            post |= (t_rel >= c) & (t_rel < c + 3.0)
    tmap = true_map(sc)
    assert tmap is not None
    learned = load_map_yaml(root / f"map-{seed}-{repeats - 1}.yaml")
    merr = map_error(learned, tmap, duration)

    def rms(x: np.ndarray) -> float:
        return float(np.sqrt(np.mean(x * x)))

    return {
        "rmse_obs": rms(ee[half]), "rmse_map": rms(em[half]),
        "post_obs": float(np.median(np.abs(ee[post]))),
        "post_map": float(np.median(np.abs(em[post]))),
        "map_rmse": float("nan") if merr.rmse is None else merr.rmse,
        "nodes": merr.learned, "visited": merr.visited,
        "thr_off": r_off.messages_in / t_off, "thr_on": r_on.messages_in / t_on,
        "thr_free": r_on.messages_in / t_free,
    }


@contextlib.contextmanager
def learner_free() -> Iterator[None]:
    """``MapLearner.run`` as a no-op meanwhile: the map answers θ̂, learns nothing (what replay
    with the map costs besides the learner)."""
    from drift_observer.core import drift_map

    def free(self: Any, theta: np.ndarray, u: Any, y: Any, speed: Any, fuel: Any,
             marks: Any = ()) -> Any:
        return theta.copy(), [drift_map.map_array(self.map) for _ in marks]

    with mock.patch.object(drift_map.MapLearner, "run", free):
        yield


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--duration", type=float, default=1200.0)
    ap.add_argument("--model-noise", type=float, default=1.0)
    ap.add_argument("--repeats", type=int, default=3, help="timed replays per mode (3)")
    ap.add_argument("--keep", type=Path, help="build the bags here and keep them")
    args = ap.parse_args()
    root = args.keep or Path(tempfile.mkdtemp(prefix="bench_map."))
    root.mkdir(parents=True, exist_ok=True)
    rows = []
    try:
        print(f"op-map, {args.duration:g} s, model noise {args.model_noise:g} ppm, "
              f"seeds {args.seeds}")
        print(f"{'seed':>4} | {'RMSE 2nd half, ppm':^21} | {'median |err| 3 s after change':^29} |"
              f" {'map vs true':^17} | {'replay msg/s':^21}")
        print(f"{'':>4} | {'m+θ̂':>7} {'map':>6} {'ratio':>6} | {'m+θ̂':>9} {'map':>8} "
              f"{'ratio':>8} | {'RMSE':>6} {'nodes':>9} | {'map off':>10} {'on':>10}")
        for seed in args.seeds:
            r = _run(root, seed, args.duration, args.model_noise, max(1, args.repeats))
            rows.append(r)
            print(f"{seed:>4} | {r['rmse_obs']:7.2f} {r['rmse_map']:6.2f} "
                  f"{r['rmse_map'] / r['rmse_obs']:6.2f} | {r['post_obs']:9.2f} "
                  f"{r['post_map']:8.2f} {r['post_map'] / r['post_obs']:8.2f} | "
                  f"{r['map_rmse']:6.2f} {r['nodes']:>4}/{r['visited']:<4} | "
                  f"{r['thr_off']:10,.0f} {r['thr_on']:10,.0f}")

        def med(k: str) -> float:
            return statistics.median(r[k] for r in rows)

        print(f"{'med':>4} | {med('rmse_obs'):7.2f} {med('rmse_map'):6.2f} "
              f"{med('rmse_map') / med('rmse_obs'):6.2f} | {med('post_obs'):9.2f} "
              f"{med('post_map'):8.2f} {med('post_map') / med('post_obs'):8.2f} | "
              f"{med('map_rmse'):6.2f} {'':>9} | {med('thr_off'):10,.0f} {med('thr_on'):10,.0f}")
        print(f"replay throughput with the map: {med('thr_on') / med('thr_off'):.2f}x of "
              "without (goal >= 0.8x)")
        print(f"the same with the learner a no-op (the map's other costs): "
              f"{med('thr_free') / med('thr_off'):.2f}x")
    finally:
        if args.keep is None:
            shutil.rmtree(root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
