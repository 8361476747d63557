"""Issue 25 §6 ("and it stays fast"): the four speed ratios in one run.

    .venv/bin/python benchmarks/bench_speed.py [--before SRC] [--repeats 5] [--duration 1200]
        [--node-rounds 3] [--node-seconds 5] [--no-node]

1. The grid case against the path before the per-sample filter (``--before SRC``: a source
   tree of that commit, e.g. ``git worktree add --detach /tmp/before 3d2ad42``; without it
   this part is skipped with one line). Each side runs in its own process with its tree on
   ``PYTHONPATH``, alternating, ``--repeats`` times, the fastest of each:

   * the node's step: :class:`~drift_observer.ros.live.LiveObserver` fed as the node feeds it
     (``nox/model`` at 1 kHz, the sensor at 10 Hz, the step timer 0.3 ms after each grid time),
     no ROS: µs per step (the model message that runs it and the timer's tick) and µs per
     model message between steps; the sensor stamped on the grid and 0.3 ms off it; and the
     whole data path (ms per second of input) with the map off and on;
   * ``replay`` of a soi-steps bag sampled on the grid (3 x ``--duration`` s): input
     messages/s (and, not the grid case, of the same bag with synth's 2 ms stamp jitter).

   Goal: after/before ≤ 1.0 (no cost for the grid case).
2. ``MapLearner.run`` per step, µs (goal ≤ 2): fed the steps a map-on replay of an op-map bag
   gives it, in the calls replay makes (thousands of steps each) and one step per call (the
   node).
3. ``replay --drift-map`` against map off on that op-map bag (input messages/s), and with the
   learner a no-op (what the map's other outputs cost): goal on/off ≥ 0.65.
4. The map-on node's CPU at 1 kHz against map off (goal ≤ 1.15): its data path without ROS
   (as in 1, in this process), and the real nodes over loopback DDS,
   ``bench_node.py --map-side-by-side`` (interleaved rounds; ``--no-node`` skips them). The
   first is what the package's code costs; the second adds rclpy's executor and DDS, which
   the map's two more subscriptions and its ``nox/estimate_map`` publisher load too.

The machine is shared: every ratio compares runs made alternately in this one run, the fastest
of each; replay and the learner are timed in CPU time of this process (``time.process_time``:
what other processes take of the cores is not counted), the node's calls on the wall clock
(each call is shorter than a time slice).
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import json
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from unittest import mock

import numpy as np
from bench_map import learner_free

HERE = Path(__file__).resolve()
ROOT = HERE.parent.parent


# ------------------------------------------------------------------ workers (either tree)

def node_steps(grid_sensor: bool, map_on: bool = False,
               seconds: float = 20.0) -> tuple[float, float, float]:
    """µs per step (the model message that runs it plus the timer's tick), µs per model
    message between steps and ms per second of input, of a :class:`LiveObserver` fed as the
    node feeds it (with the map: the operating point at 10 Hz, ``estimate_map`` of every
    model message)."""
    from drift_observer.core.params import Params
    from drift_observer.ros.live import LiveObserver

    live = LiveObserver(Params.create(**{"drift_map.enabled": True}) if map_on else Params())
    t0 = 1_000_000_000_000
    n = round(seconds * 1000)
    t_step = t_other = 0.0
    steps = 0
    clock = time.perf_counter
    for i in range(n):
        t = t0 + i * 1_000_000 + 200_000  # received 0.2 ms after each ms
        m = 400.0 + 80.0 * math.sin(t / 3e9)
        c0 = clock()
        if i % 100 == 0:  # 10 Hz, just before the model message that runs the step
            ts = t0 + i * 1_000_000 if grid_sensor else t + 100_000
            live.on_sensor(ts, m + 10.0 + math.sin(t / 1e9))
            if map_on:
                live.on_speed(ts, 2000.0 + 900.0 * math.sin(t / 7e9))
                live.on_fuel(ts, 25.0 + 18.0 * math.sin(t / 4.3e9))
        live.on_model(t, m)
        if map_on:
            live.estimate_map(m)
        c1 = clock()
        if i % 100 == 0:
            t_step += c1 - c0
            steps += 1
        else:
            t_other += c1 - c0
        if i % 100 == 1:  # the step timer, 0.3 ms after the grid time
            c0 = clock()
            live.tick(t0 + (i - 1) * 1_000_000 + 300_000)
            t_step += clock() - c0
    return (t_step / steps * 1e6, t_other / (n - steps) * 1e6,
            (t_step + t_other) / seconds * 1e3)


def replay_time(bag: str, out: str, map_on: bool = False) -> tuple[float, int]:
    """CPU seconds of ``replay_bag`` (default parameters; the fastest of three) and its input
    messages."""
    from drift_observer.core.params import Params
    from drift_observer.tools.replay import replay_bag

    params = Params.create(**{"drift_map.enabled": True}) if map_on else Params()
    best = math.inf
    for _ in range(3):  # the fastest of three in this process
        c0 = time.process_time()
        r = replay_bag(bag, out, params, overwrite=True)
        best = min(best, time.process_time() - c0)
    return best, int(r.messages_in)


def worker(kind: str, args: list[str]) -> int:
    """``--worker KIND ARGS``: one measurement, printed as a JSON line."""
    if kind == "node":
        out: Any = {"grid": node_steps(True), "off_grid": node_steps(False),
                    "map_off": node_steps(False), "map_on": node_steps(False, True)}
    else:
        out = replay_time(args[0], args[1])
    print(json.dumps(out))
    return 0


def run_worker(src: Path, kind: str, *args: str) -> Any:
    env = {**os.environ, "PYTHONPATH": str(src)}
    done = subprocess.run([sys.executable, str(HERE), "--worker", kind, *args], env=env,
                          capture_output=True, text=True, check=True, cwd=src)
    return json.loads(done.stdout.strip().splitlines()[-1])


# ------------------------------------------------------------------ 1. the grid case

def grid_case(before: Path, after: Path, root: Path, repeats: int, duration: float) -> None:
    from drift_observer.tools.synth import Scenario, write_scenario_bag

    # Three times --duration: a replay of the bag takes long enough to be timed.
    bag = root / "grid"  # no stamp jitter: model and sensor on the grid
    write_scenario_bag(bag, Scenario(scenario="soi-steps", duration=3 * duration, seed=1,
                                     jitter=0.0))
    jit = root / "jittered"  # synth's default 2 ms stamp jitter: every step off the grid
    write_scenario_bag(jit, Scenario(scenario="soi-steps", duration=3 * duration, seed=1))
    sides = {"before": before, "after": after}
    best: dict[str, dict[str, float]] = {s: {} for s in sides}

    def keep(side: str, key: str, value: float) -> None:
        best[side][key] = min(best[side].get(key, math.inf), value)

    msgs = msgs_j = 0
    for rep in range(repeats):
        order = ("before", "after") if rep % 2 == 0 else ("after", "before")
        for side in order:
            r = run_worker(sides[side], "node")
            for where in ("grid", "off_grid"):
                keep(side, f"step_{where}", r[where][0])
                keep(side, f"msg_{where}", r[where][1])
            for where in ("map_off", "map_on"):
                keep(side, where, r[where][2])
            sec, msgs = run_worker(sides[side], "replay", str(bag), str(root / f"out-{side}"))
            keep(side, "replay_s", sec)
            sec, msgs_j = run_worker(sides[side], "replay", str(jit), str(root / f"jit-{side}"))
            keep(side, "jit_s", sec)
    b, a = best["before"], best["after"]
    print(f"1. grid case, {after} against {before} (fastest of {repeats} alternating runs; "
          "goal after/before <= 1.00)")
    print(f"   {'':44}{'before':>10}{'after':>10}{'ratio':>8}")
    rows = [("node step, sensor on the grid (us)", "step_grid"),
            ("node step, sensor 0.3 ms off the grid (us)", "step_off_grid"),
            ("node model message between steps (us)", "msg_grid"),
            ("  the same, sensor off the grid (us)", "msg_off_grid"),
            ("node data path, map off (ms per s of input)", "map_off"),
            ("node data path, map on (ms per s of input)", "map_on")]
    for label, key in rows:
        print(f"   {label:44}{b[key]:10.1f}{a[key]:10.1f}{a[key] / b[key]:8.2f}")
    tb, ta = msgs / b["replay_s"], msgs / a["replay_s"]
    print(f"   {'replay of a grid bag (msg/s, higher is better)':44}{tb:10,.0f}{ta:10,.0f}"
          f"{ta / tb:8.2f}")
    tb, ta = msgs_j / b["jit_s"], msgs_j / a["jit_s"]
    print(f"   {'  not the grid case: 2 ms stamp jitter':44}{tb:10,.0f}{ta:10,.0f}{ta / tb:8.2f}")
    print(f"   node data path map on / off: before {b['map_on'] / b['map_off']:.2f}, after "
          f"{a['map_on'] / a['map_off']:.2f}")


# ------------------------------------------------------------------ 2. and 3. the map

@contextlib.contextmanager
def captured_learner(calls: list[tuple[Any, ...]], first: list[Any]) -> Iterator[None]:
    """Record every ``MapLearner.run`` call (its arrays), and a copy of the learner before
    the first one."""
    from drift_observer.core import drift_map

    real = drift_map.MapLearner.run

    def spy(self: Any, theta: Any, u: Any, y: Any, speed: Any, fuel: Any,
            marks: Any = ()) -> Any:
        if not first:
            first.append(copy.deepcopy(self))
        calls.append(tuple(np.array(x) for x in (theta, u, y, speed, fuel)))
        return real(self, theta, u, y, speed, fuel, marks)

    with mock.patch.object(drift_map.MapLearner, "run", spy):
        yield


@contextlib.contextmanager
def block_timer(spent: list[float]) -> Iterator[None]:
    """Add the time spent in the learner's block math (``_learn_block``: eqs. M2, B1-B4, C)
    to ``spent[0]`` meanwhile."""
    from drift_observer.core.map_learner import MapLearner

    real = MapLearner._learn_block

    def timed(self: Any, *args: Any, **kwargs: Any) -> None:
        c0 = time.process_time()
        real(self, *args, **kwargs)
        spent[0] += time.process_time() - c0

    with mock.patch.object(MapLearner, "_learn_block", timed):
        yield


def learner_cost(learner: Any, calls: list[tuple[Any, ...]], repeats: int,
                 node_steps_n: int = 12_000) -> dict[str, float]:
    """µs per step of ``run`` in replay's calls and one step per call (the first
    ``node_steps_n`` steps), each the fastest of ``repeats`` alternating runs, and of that the
    block math's µs per step."""
    steps = sum(c[0].size for c in calls)
    cat = [np.concatenate([c[i] for c in calls])[:node_steps_n] for i in range(5)]
    modes = {"replay": calls,
             "node": [tuple(col[k:k + 1] for col in cat) for k in range(cat[0].size)]}
    n = {"replay": steps, "node": cat[0].size}
    best = {k: math.inf for k in ("replay", "node", "replay_block", "node_block")}
    for _ in range(repeats):
        for mode, cuts in modes.items():
            lr = copy.deepcopy(learner)
            spent = [0.0]
            with block_timer(spent):
                c0 = time.process_time()
                for c in cuts:
                    lr.run(*c)
                total = time.process_time() - c0
            if total < best[mode]:
                best[mode], best[f"{mode}_block"] = total, spent[0]
    out = {k: v / n[k.split("_")[0]] * 1e6 for k, v in best.items()}
    out["steps"] = steps
    return out


def map_cases(root: Path, repeats: int, duration: float) -> None:
    from drift_observer.core.params import Params
    from drift_observer.tools.replay import replay_bag
    from drift_observer.tools.synth import Scenario, write_scenario_bag

    bag = root / "op-map"
    write_scenario_bag(bag, Scenario(scenario="op-map", duration=duration, seed=0))
    off = Params()
    on = Params.create(**{"drift_map.enabled": True})
    calls: list[tuple[Any, ...]] = []
    first: list[Any] = []
    with captured_learner(calls, first):
        r = replay_bag(bag, root / "capture", on, overwrite=True)
    msgs = r.messages_in
    t = {"off": math.inf, "on": math.inf, "free": math.inf}
    for rep in range(repeats):
        order = ("off", "on", "free") if rep % 2 == 0 else ("free", "on", "off")
        for mode in order:
            with learner_free() if mode == "free" else contextlib.nullcontext():
                c0 = time.process_time()
                replay_bag(bag, root / f"{mode}", off if mode == "off" else on, overwrite=True)
                t[mode] = min(t[mode], time.process_time() - c0)
    c = learner_cost(first[0], calls, repeats)
    print(f"2. MapLearner.run per step (op-map bag, {c['steps']:.0f} steps in {len(calls)} calls; "
          "goal <= 2 us)")
    for label, mode in (("replay's calls", "replay"), ("one step a call (the node)", "node")):
        us, block = c[mode], c[f"{mode}_block"]
        print(f"   {label}: {us:.2f} us a step ({us / 2.0:.2f}x of the goal); of it the "
              f"block math (_learn_block) {block:.2f} us, the rest {us - block:.2f} us")
    print(f"3. replay of the op-map bag ({duration:g} s, {msgs:,} messages in; fastest of "
          f"{repeats} alternating runs)")
    thr = {k: msgs / v for k, v in t.items()}
    print(f"   map off {thr['off']:,.0f} msg/s, map on {thr['on']:,.0f} msg/s, learner a no-op "
          f"{thr['free']:,.0f} msg/s")
    print(f"   map on / off: {thr['on'] / thr['off']:.2f}x (goal >= 0.65); learner a no-op / "
          f"off: {thr['free'] / thr['off']:.2f}x")


# ------------------------------------------------------------------ 4. the node's CPU

def node_cpu(src: Path, rounds: int, seconds: float, repeats: int) -> None:
    best = {True: math.inf, False: math.inf}
    for rep in range(repeats):
        for map_on in (False, True) if rep % 2 == 0 else (True, False):
            best[map_on] = min(best[map_on], node_steps(False, map_on)[2])
    print("4. the node at 1 kHz, map on / off (goal <= 1.15)")
    print(f"   its data path without ROS (LiveObserver, this process): map off {best[False]:.1f}, "
          f"map on {best[True]:.1f} ms per s of input: {best[True] / best[False]:.2f}x")
    if rounds <= 0:
        print("   the nodes' CPU: skipped (--no-node)")
        return
    env = {**os.environ, "PYTHONPATH": str(src), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    done = subprocess.run(
        [sys.executable, str(HERE.parent / "bench_node.py"), "--map-side-by-side",
         "--rounds", str(rounds), "--seconds", str(seconds)],
        env=env, capture_output=True, text=True, check=False, cwd=src)
    lines = done.stdout.splitlines()
    cpu = [ln for ln in lines if ln.startswith("median CPU")]
    print(f"   the nodes' CPU (bench_node.py --map-side-by-side, {rounds} rounds of {seconds:g} s"
          f", real nodes over loopback DDS):")
    if done.returncode or not cpu:
        print(f"   (bench_node failed: exit {done.returncode} "
              f"{done.stderr.strip().splitlines()[-1:]})")
        return
    loss = [ln for ln in lines if ln.startswith("median loss")]
    loss += [ln for ln in lines if ln.startswith("CPU per nox/estimate")]
    m = re.search(r"median (\d+\.\d+) \(goal", cpu[0])
    print(f"   {cpu[0]}")
    for ln in loss:
        print(f"   {ln}")
    if m:
        print(f"   the nodes' CPU map on / off: {float(m.group(1)):.2f}x (goal <= 1.15)")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", type=Path, help="source tree before the per-sample filter")
    ap.add_argument("--after", type=Path, default=ROOT,
                    help="source tree of part 1's 'after' and of part 4's nodes (default: this "
                         "one; parts 2-4 in this process import the package on PYTHONPATH)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--duration", type=float, default=1200.0, help="bag length (s)")
    ap.add_argument("--node-rounds", type=int, default=3)
    ap.add_argument("--node-seconds", type=float, default=5.0)
    ap.add_argument("--no-node", action="store_true", help="part 4 without the ROS nodes")
    ap.add_argument("--worker", nargs="+", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        return worker(args.worker[0], args.worker[1:])
    root = Path(tempfile.mkdtemp(prefix="bench_speed."))
    try:
        if args.before is None:
            print("1. grid case: skipped (no --before SRC to compare with)")
        else:
            grid_case(args.before.resolve(), args.after.resolve(), root, max(1, args.repeats),
                      args.duration)
        map_cases(root, max(1, args.repeats), args.duration)
        node_cpu(args.after.resolve(), 0 if args.no_node else args.node_rounds, args.node_seconds,
                 max(1, args.repeats))
    finally:
        shutil.rmtree(root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
