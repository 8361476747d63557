"""Issue 25 §6's learner cost, two source trees side by side in one run: ``MapLearner.run``'s µs a
step, before and after a change.

    .venv/bin/python benchmarks/bench_learner.py BEFORE_SRC [AFTER_SRC] [--repeats 10]
        [--duration 1200]

Each tree (``AFTER_SRC`` default: this one) replays the same op-map bag (``synth --scenario
op-map``) with the map on in a process of its own, recording the steps replay gives the learner
and the learner before the first of them. The timing is then done in this one process: the
trees' ``drift_observer/core`` map modules are copied as two packages, and the two learners run
alternately, ``--repeats`` times each, in replay's calls (thousands of steps each) and one step
per call (the node; the first 12 000 steps), the fastest of each in CPU time
(``time.process_time``). The machine is shared: only the ratio of one run means much.
"""

from __future__ import annotations

import argparse
import copy
import math
import os
import pickle
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve()
ROOT = HERE.parent.parent
#: The learner's modules (they import only each other): every ``map_*.py`` a tree has, and
#: these.
MODULES = ("units",)
NODE_STEPS = 12_000


def capture(bag: Path, out: Path) -> None:
    """``--capture``: replay ``bag`` with the map on (the tree on ``PYTHONPATH``), pickle the
    learner before its first call and every call's arrays to ``out``."""
    sys.path.insert(0, str(HERE.parent))
    from bench_speed import captured_learner

    from drift_observer.core.params import Params
    from drift_observer.tools.replay import replay_bag

    calls: list[tuple[Any, ...]] = []
    first: list[Any] = []
    with captured_learner(calls, first):
        replay_bag(bag, out.with_suffix(".out"), Params.create(**{"drift_map.enabled": True}),
                   overwrite=True)
    out.write_bytes(pickle.dumps((first[0], calls)))


def load(tree: Path, pkl: Path, name: str, root: Path) -> tuple[Any, list[tuple[Any, ...]]]:
    """The pickled learner and calls, the learner's classes from ``tree``'s modules copied as
    package ``name``."""
    pkg = root / name
    pkg.mkdir()
    core = tree / "drift_observer" / "core"
    for src in [*sorted(core.glob("map_*.py")), *(core / f"{m}.py" for m in MODULES)]:
        shutil.copy(src, pkg / src.name)
    (pkg / "__init__.py").write_text("")

    class Loader(pickle.Unpickler):
        def find_class(self, module: str, cls: str) -> Any:
            if module.startswith("drift_observer.core."):
                module = f"{name}.{module.rsplit('.', 1)[1]}"
            return super().find_class(module, cls)

    with pkl.open("rb") as f:
        out: tuple[Any, list[tuple[Any, ...]]] = Loader(f).load()
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("before", type=Path, nargs="?", default=None,
                    help="source tree before the change (without it: skipped, one line)")
    ap.add_argument("after", type=Path, nargs="?", default=ROOT,
                    help="source tree after it (default: this one)")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--duration", type=float, default=1200.0, help="op-map bag length (s)")
    ap.add_argument("--capture", nargs=2, type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.capture:
        capture(*args.capture)
        return 0
    if args.before is None:
        print("bench_learner: skipped, give BEFORE (a source tree to time against this one)")
        return 0
    root = Path(tempfile.mkdtemp(prefix="bench_learner."))
    try:
        from drift_observer.tools.synth import Scenario, write_scenario_bag

        bag = root / "op-map"
        write_scenario_bag(bag, Scenario(scenario="op-map", duration=args.duration, seed=0))
        sides = {"before": args.before.resolve(), "after": args.after.resolve()}
        sys.path.insert(0, str(root))
        learners = {}
        for side, tree in sides.items():
            pkl = root / f"{side}.pkl"
            subprocess.run([sys.executable, str(HERE), "x", "--capture", str(bag), str(pkl)],
                           env={**os.environ, "PYTHONPATH": str(tree)}, check=True, cwd=tree)
            learners[side] = load(tree, pkl, f"{side}_core", root)
        time_both(learners, max(1, args.repeats))
    finally:
        shutil.rmtree(root, ignore_errors=True)
    return 0


def time_both(learners: dict[str, tuple[Any, list[tuple[Any, ...]]]], repeats: int) -> None:
    """Print the fastest µs a step of each side, replay's calls and one step per call."""
    calls = learners["before"][1]
    steps = sum(c[0].size for c in calls)
    cat = [np.concatenate([c[i] for c in calls])[:NODE_STEPS] for i in range(5)]
    modes = {"replay": (calls, steps),
             "node": ([tuple(col[k:k + 1] for col in cat) for k in range(cat[0].size)],
                      cat[0].size)}
    best: dict[tuple[str, str], float] = {}
    for rep in range(repeats):
        for side in ("before", "after") if rep % 2 == 0 else ("after", "before"):
            for mode, (cuts, n) in modes.items():
                lr = copy.deepcopy(learners[side][0])
                c0 = time.process_time()
                for c in cuts:
                    lr.run(*c)
                us = (time.process_time() - c0) / n * 1e6
                best[side, mode] = min(best.get((side, mode), math.inf), us)
    print(f"MapLearner.run, us a step (op-map bag, {steps} steps in {len(calls)} calls; fastest "
          f"of {repeats} alternating runs in one process; goal <= 2 us)")
    print(f"   {'':28}{'before':>8}{'after':>8}{'ratio':>8}")
    for label, mode in (("replay's calls", "replay"), ("one step a call (the node)", "node")):
        b, a = best["before", mode], best["after", mode]
        print(f"   {label:28}{b:8.2f}{a:8.2f}{a / b:8.2f}")


if __name__ == "__main__":
    raise SystemExit(main())
