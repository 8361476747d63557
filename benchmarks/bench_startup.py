"""Start-up side by side against 0.1.0: ``--help``, each command's imports, a 10 s replay and
the node's first ``nox/estimate`` (issue 16 item 10).

    .venv/bin/python benchmarks/bench_startup.py [--baseline REV] [--repeats N] [--no-node]

The baseline (default: 0.1.0, commit 506b135, the last of the first release) is unpacked
with ``git archive`` into a temporary folder and run from there with ``PYTHONPATH`` (same
interpreter, same site-packages); this checkout runs the same way. Every figure is the best
of ``N`` fresh processes (the least disturbed by other load; ``--median`` for the median),
measured in interleaved order (baseline, current, baseline, ...) so both see the same
machine load:

* ``--help``: the whole process (``python -c 'main(["--help"])'``), wall time;
* imports of each command: the ``import`` of the command's module inside the process
  (``time.perf_counter`` around it; the interpreter's own start is the same for both);
* replay: the whole ``drift-observer replay`` process over a 10 s soi-steps bag;
* node: from starting the ``drift-observer node`` process to the first ``nox/estimate`` this
  process receives while it publishes ``nox/model`` and ``nox/sensor`` at 50 Hz (DDS on
  loopback, ROS_DOMAIN_ID claimed in 80..89).

Bytecode: both trees run with ``PYTHONDONTWRITEBYTECODE`` removed from the environment, so
the first round writes ``__pycache__`` and later ones load it, as after any ``pip install``
(which compiles the modules); this project's machine sets the variable, and with it
(``--no-pyc``) every start compiles every module of the package, which weighs the larger
current tree by ~0.1 s.

Goals (issue 16): ``--help`` <= 0.3 s, every command's imports <= 0.6 s, the node's first
estimate no later than 0.1.0's. The ratios printed are current / baseline.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BASELINE = "506b135"  # 0.1.0
HELP_GOAL_S = 0.3
IMPORT_GOAL_S = 0.6


def _env(tree: Path, bytecode: bool = True) -> dict[str, str]:
    env = dict(os.environ)
    if bytecode:  # as after any pip install: modules compiled once, not on every start
        env.pop("PYTHONDONTWRITEBYTECODE", None)
    env["PYTHONPATH"] = str(tree)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env.pop("ROS_STATIC_PEERS", None)
    return env


def _wall(cmd: list[str], env: dict[str, str], cwd: Path) -> float:
    t = time.perf_counter()
    subprocess.run(cmd, env=env, cwd=cwd, check=True, stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL, timeout=300)
    return time.perf_counter() - t


def _import_s(module: str, env: dict[str, str], cwd: Path) -> float:
    code = ("import time\nt = time.perf_counter()\n"
            f"import {module}\nprint(time.perf_counter() - t)")
    out = subprocess.run([sys.executable, "-c", code], env=env, cwd=cwd, check=True,
                         capture_output=True, text=True, timeout=300)
    return float(out.stdout.strip().splitlines()[-1])


def _commands(tree: Path, env: dict[str, str]) -> dict[str, str]:
    code = ("import json\nfrom drift_observer.cli import COMMANDS\n"
            "print(json.dumps({c: m for c, (m, _) in COMMANDS.items()}))")
    out = subprocess.run([sys.executable, "-c", code], env=env, cwd=tree, check=True,
                         capture_output=True, text=True, timeout=120)
    doc: dict[str, str] = json.loads(out.stdout)
    return doc


_MAIN = "import sys\nfrom drift_observer.cli import main\nsys.exit(main(sys.argv[1:]))"


def _node_first_estimate(env: dict[str, str], cwd: Path, timeout: float = 60.0) -> float:
    """Seconds from starting the node process to the first nox/estimate received."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from std_msgs.msg import Float64

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("bench_startup", context=ctx)
    got: list[float] = []
    node.create_subscription(Float64, "nox/estimate", lambda m: got.append(time.perf_counter()),
                             10)
    pub_m = node.create_publisher(Float64, "nox/model", 10)
    pub_s = node.create_publisher(Float64, "nox/sensor", 10)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-c", _MAIN, "node"], env=env, cwd=cwd,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        msg = Float64()
        next_pub = t0
        while not got and time.perf_counter() - t0 < timeout:
            now = time.perf_counter()
            if now >= next_pub:
                msg.data = 100.0
                pub_m.publish(msg)
                pub_s.publish(msg)
                next_pub = now + 0.02
            executor.spin_once(timeout_sec=0.005)
        if not got:
            raise RuntimeError("no nox/estimate from the node within "
                               f"{timeout:g} s (exit {proc.poll()})")
        return got[0] - t0
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=ctx)


def _median(xs: list[float]) -> float:
    return statistics.median(xs)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", default=BASELINE, help="git revision (default: 0.1.0)")
    ap.add_argument("--repeats", type=int, default=3, help="processes per figure (default 3)")
    ap.add_argument("--no-node", action="store_true", help="skip the node's first estimate")
    ap.add_argument("--node-repeats", type=int, default=0,
                    help="more interleaved node starts (default 0: --repeats); the node's time "
                         "is bimodal (DDS discovery comes in rounds about 0.12 s apart), so it "
                         "needs more samples than the imports; best and median are printed")
    ap.add_argument("--median", action="store_true", help="medians instead of the best runs")
    ap.add_argument("--no-pyc", action="store_true",
                    help="keep PYTHONDONTWRITEBYTECODE from the environment (every module is "
                         "then compiled on every start, the package's own included)")
    args = ap.parse_args()
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    sys.path.insert(0, str(ROOT))
    from drift_observer.io.domain_lock import claim_domain

    os.environ["ROS_DOMAIN_ID"] = str(claim_domain(80, 89))
    with tempfile.TemporaryDirectory(prefix="bench_startup_") as tmp:
        base = Path(tmp) / "baseline"
        base.mkdir()
        archive = subprocess.run(["git", "-C", str(ROOT), "archive", args.baseline],
                                 check=True, capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", str(base)], input=archive, check=True)
        trees = {"0.1.0" if args.baseline == BASELINE else args.baseline: base, "current": ROOT}
        envs = {k: _env(v, not args.no_pyc) for k, v in trees.items()}
        names = list(trees)
        bag = Path(tmp) / "bench10"
        subprocess.run([sys.executable, "-c", _MAIN, "synth", str(bag), "--scenario",
                        "soi-steps", "--duration", "10", "--seed", "1"], env=envs["current"],
                       cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
        cmds = {k: _commands(trees[k], envs[k]) for k in names}
        common = [c for c in cmds["current"] if c in cmds[names[0]]]
        new = [c for c in cmds["current"] if c not in cmds[names[0]]]
        res: dict[str, dict[str, list[float]]] = {k: {} for k in names}
        for _ in range(args.repeats):
            for k in names:
                cwd, env = trees[k], envs[k]
                res[k].setdefault("--help", []).append(
                    _wall([sys.executable, "-c", _MAIN, "--help"], env, cwd))
                for c in cmds[k]:
                    res[k].setdefault(c, []).append(_import_s(cmds[k][c], env, cwd))
                out = Path(tmp) / f"out_{k}"
                res[k].setdefault("replay 10 s bag", []).append(
                    _wall([sys.executable, "-c", _MAIN, "replay", str(bag), str(out),
                           "--force"], env, cwd))
                if not args.no_node:
                    res[k].setdefault("node: first estimate", []).append(
                        _node_first_estimate(env, cwd))
        for _ in range(max(0, args.node_repeats - args.repeats) if not args.no_node else 0):
            for k in names:
                res[k]["node: first estimate"].append(_node_first_estimate(envs[k], trees[k]))
        pick = _median if args.median else min
        med = {k: {m: pick(v) for m, v in res[k].items()} for k in names}
    b, c = names
    how = "median" if args.median else "best"
    print(f"start-up, {how} of {args.repeats} processes each; {b} = {args.baseline}, current "
          "= this checkout")
    print(f"  {'':<26} {b:>9} {c:>9} {'ratio':>7}  goal")
    rows = ["--help", *common, "replay 10 s bag"]
    if not args.no_node:
        rows.append("node: first estimate")
    ok = True
    for r in rows:
        label = r if r in ("--help", "replay 10 s bag", "node: first estimate") \
            else f"import {r}"
        goal = ""
        if r == "--help":
            goal = f"<= {HELP_GOAL_S} s"
            ok &= med[c][r] <= HELP_GOAL_S
        elif r == "node: first estimate":
            goal = f"<= {b}"
            ok &= med[c][r] <= med[b][r]
        elif r != "replay 10 s bag":
            goal = f"<= {IMPORT_GOAL_S} s"
            ok &= med[c][r] <= IMPORT_GOAL_S
        print(f"  {label:<26} {med[b][r]:8.3f}s {med[c][r]:8.3f}s "
              f"{med[c][r] / med[b][r]:6.2f}x  {goal}")
    if not args.no_node:
        xs = {k: res[k]["node: first estimate"] for k in names}
        fast = {k: sum(1 for x in v if x < min(v) + 0.06) for k, v in xs.items()}
        print(f"  node, {len(xs[c])} starts each: median {_median(xs[b]):.3f} s / "
              f"{_median(xs[c]):.3f} s ({_median(xs[c]) / _median(xs[b]):.2f}x); within 60 ms "
              f"of the best: {fast[b]} / {fast[c]}")
    for r in new:
        print(f"  {'import ' + r:<26} {'-':>9} {med[c][r]:8.3f}s {'':>7}  <= {IMPORT_GOAL_S} s"
              f" (new since {b})")
        ok &= med[c][r] <= IMPORT_GOAL_S
    print("goals " + ("met" if ok else "NOT met"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
