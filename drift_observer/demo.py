"""``drift-observer demo``: the whole job on a built-in synthetic bench, end to end.

1. ``synth``: a bench bag with ground truth (default: the EUDC segment, Fig. 8);
2. ``identify`` and ``tune``: a, tau and noise_ratio from the bag alone (no truth used);
3. live: the node with ``use_sim_time``, ``play --clock`` of the bag into it, the node's
   outputs recorded from the ROS graph by ``record --use-sim-time`` (loopback DDS, a domain
   of this run's own);
4. offline ``replay`` of the same bag with the same parameters;
5. accuracy of both against the truth, their agreement, and ``plot``;
6. the operating-point drift map (docs/drift-map.md) on an ``op-map`` bench: learned offline
   (``replay --drift-map --map-out``) and live (the node with ``-p drift_map.enabled:=true``),
   the map estimate against ``m + θ̂`` in the RMSE table, and a plot with the learned and the
   true map.

Every step is the user-facing command, run as a subprocess, so the demo shows exactly what a
user would type.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import queue
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from .core.params import Params
from .core.topics import recorded_name
from .errors import CliError
from .io.bags import BagWriter, Series, open_bag, read_scenario, read_series
from .io.params_file import load_params_yaml

OUTPUTS = ("nox/estimate", "nox/drift", "nox/estimate_aligned")
#: Live (sim time, play --clock) and replay of one bag are equal to rounding (docs/node.md):
#: a larger difference, or a missing message, fails the demo.
EXACT_PPM = 1e-9


def _compare_exact(what: str, unit: str, got: npt.NDArray[np.float64],
                   ref: npt.NDArray[np.float64], missing_last: bool = False) -> str:
    """Print the live vs replay comparison of ``what``; return why it is not exact ("" if
    it is). ``missing_last``: the node may not reach replay's last step."""
    n = min(got.size, ref.size)
    diff = float(np.max(np.abs(got[:n] - ref[:n]))) if n else math.inf
    print(f"live vs offline replay, {what}: max |diff| {diff:.3g} ppm over {n} {unit} "
          f"(replay: {ref.size})")
    low = ref.size - 1 if missing_last else ref.size
    if not low <= got.size <= ref.size:
        return f"{what}: live has {got.size} {unit}, replay {ref.size}"
    if not diff < EXACT_PPM:  # also NaN
        return f"{what}: max |diff| {diff:.3g} ppm (exact means < {EXACT_PPM:g} ppm)"
    return ""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``drift-observer demo``."""
    parser.add_argument("--out", type=Path, default=Path("demo_out"),
                        help="folder it writes into, replacing what an earlier demo wrote "
                        "there (default %(default)s): bench/ (the synthetic bench bag), "
                        "params.yaml (a, tau, noise_ratio identified and tuned from it), "
                        "replayed/ (the offline replay), live/ (the live node's outputs, as "
                        "recorded from the ROS graph), demo.png (the paper's Figs. 7/8); for the "
                        "drift map: op_map/, op_map_replayed/, drift_map.yaml, drift_map.png")
    parser.add_argument("--scenario", choices=("eudc", "soi-steps"), default="eudc")
    parser.add_argument("--duration", type=float, default=240.0, help="bench seconds")
    parser.add_argument("--seed", type=int, default=1)
    # play keeps a clock lead between a clock update and each message: at most ~330 distinct
    # stamps a second (docs/tools.md), about 215 measured on a 2-core machine; the bench has
    # 110 a second of bag, so 2x leaves play's own shortfall warning (below 0.8x) silent.
    parser.add_argument("--rate", type=float, default=2.0,
                        help="playback speed-up of the live run (default %(default)s)")
    parser.add_argument("--offline-only", action="store_true",
                        help="skip the live ROS part (no DDS, no live/)")
    parser.add_argument("--no-map", action="store_true",
                        help="skip the drift map part (op-map bench; none of its files)")
    # The op-map bench has ~50 stamps a second of bag: 3.5x stays below play's ~215 a second.
    parser.add_argument("--map-rate", type=float, default=3.5,
                        help="playback speed-up of the drift map's live run (default "
                             "%(default)s)")


def _cli(*args: str, capture: bool = False, env: dict[str, str] | None = None) -> str:
    cmd = [sys.executable, "-m", "drift_observer.cli", *args]
    print(f"$ drift-observer {shlex.join(args)}", flush=True)
    res = subprocess.run(cmd, env=env, text=True, capture_output=capture, check=False)
    if res.returncode != 0:
        detail = (res.stderr or "").strip().splitlines()
        raise CliError(f"step failed: drift-observer {shlex.join(args)}"
                       + (f": {detail[-1]}" if detail else ""))
    if capture and res.stderr:
        sys.stderr.write(res.stderr)
    return res.stdout if capture else ""


def _ros_env() -> dict[str, str]:
    env = dict(os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env.pop("ROS_STATIC_PEERS", None)
    from .io.domain_lock import claim_domain

    env["ROS_DOMAIN_ID"] = str(claim_domain(50, 59))  # tests use 1..49; held while we run
    env["PYTHONUNBUFFERED"] = "1"
    return env


class _Processes:
    """The commands a live run starts in the background, each stopped at the end (SIGINT,
    then a kill after 10 s), the last started first."""

    def __init__(self, env: dict[str, str]) -> None:
        self.env = env
        self.procs: list[subprocess.Popen[str]] = []

    def start(self, args: list[str], **kw: Any) -> subprocess.Popen[str]:
        """``drift-observer ARGS`` in the background (printed as a user would type it)."""
        print(f"$ drift-observer {shlex.join(args)} &", flush=True)
        proc = subprocess.Popen([sys.executable, "-m", "drift_observer.cli", *args],
                                env=self.env, text=True, **kw)
        self.procs.append(proc)
        return proc

    def stop_all(self) -> None:
        for proc in reversed(self.procs):
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
                try:
                    proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()


def _stdout_lines(proc: subprocess.Popen[str]) -> queue.Queue[str]:
    """``proc``'s output lines as they come (read by a daemon thread)."""
    lines: queue.Queue[str] = queue.Queue()

    def read_lines() -> None:
        for x in proc.stdout or ():
            lines.put(x)
    threading.Thread(target=read_lines, daemon=True).start()
    return lines


def _wait_recording(lines: queue.Queue[str], node: subprocess.Popen[str],
                    recorder: subprocess.Popen[str], outputs: tuple[str, ...]) -> None:
    """Until the recorder has subscribed to every one of ``outputs`` (it says "recording
    /TOPIC [...]" once it has subscribed to a topic the node publishes: then nothing the
    node publishes is missed); 30 s at most."""
    waiting = {recorded_name(t) for t in outputs}
    deadline = time.monotonic() + 30.0
    while waiting:
        if node.poll() is not None or recorder.poll() is not None:
            raise CliError("the node or the recorder did not start")
        try:
            line = lines.get(timeout=max(deadline - time.monotonic(), 0.01))
        except queue.Empty:
            raise CliError("the node did not start (no outputs to record)") from None
        if line.startswith("recording /"):
            waiting.discard(line.split()[1])


def _record_live(bag: Path, node_args: list[str], rate: float, duration_s: float,
                 env: dict[str, str], outputs: tuple[str, ...] = OUTPUTS,
                 play_topics: tuple[str, ...] = ("nox/model", "nox/sensor"),
                 ) -> dict[str, Series]:
    """Node (sim time, ``node_args`` after ``--ros-args``) + ``record --use-sim-time`` + play
    --clock; returns the node's ``outputs`` as recorded (stamped in sim time)."""
    ros_args = [*node_args, "-p", "use_sim_time:=true", "-p", "qos_reliability:=reliable"]
    rec_bag = Path(tempfile.mkdtemp(prefix="live_", dir=bag.parent)) / "recorded"
    procs = _Processes(env)
    try:
        recorder = procs.start(["record", str(rec_bag), "--use-sim-time", "--topics",
                                *outputs], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
        lines = _stdout_lines(recorder)
        node = procs.start(["node", "--ros-args", *ros_args], stdout=subprocess.DEVNULL)
        _wait_recording(lines, node, recorder, outputs)
        play = procs.start(["play", str(bag), "--clock", "--rate", f"{rate:g}", "--topics",
                            *play_topics, "--wait-subscribers", "1", "--delay", "1"],
                           stdout=subprocess.DEVNULL)
        try:
            play.wait(timeout=60.0 + 3.0 * duration_s / rate)
        except subprocess.TimeoutExpired:
            raise CliError("play did not finish in time") from None
        if play.returncode != 0:
            raise CliError(f"play exited with {play.returncode}")
        time.sleep(1.0)  # the last outputs in flight
        recorder.send_signal(signal.SIGINT)
        if recorder.wait(timeout=30) != 0:
            raise CliError(f"record exited with {recorder.returncode}")
        with open_bag(rec_bag) as b:
            return {t: b.series(t) for t in outputs}
    finally:
        procs.stop_all()
        shutil.rmtree(rec_bag.parent, ignore_errors=True)


def _rmse(err: npt.NDArray[np.float64]) -> float:
    err = err[np.isfinite(err)]
    return float(np.sqrt(np.mean(err**2))) if err.size else float("nan")


def _live_metrics(bag: Path, live: dict[str, Series], tau_steps_s: float,
                  skip_s: float) -> dict[str, float]:
    truth = read_series(bag, "nox/truth")
    t0 = int(truth.t_ns[0] + skip_s * 1e9)

    def err(s: Series, shift_s: float = 0.0) -> npt.NDArray[np.float64]:
        keep = s.t_ns >= t0  # also drops what arrived before the recorder had a clock
        at = s.t_ns[keep] - round(shift_s * 1e9)
        ref = np.interp(at.astype(np.float64), truth.t_ns.astype(np.float64), truth.values)
        out: npt.NDArray[np.float64] = s.values[keep] - ref
        return out

    return {
        "estimate_rmse": _rmse(err(live["nox/estimate"])),
        "aligned_rmse": _rmse(err(live["nox/estimate_aligned"], tau_steps_s)),
        "model_rmse": _rmse(err(read_series(bag, "nox/model"))),
        "sensor_rmse": _rmse(err(read_series(bag, "nox/sensor"))),
        "messages": float(sum(s.t_ns.size for s in live.values())),
    }


def run(args: argparse.Namespace) -> int:
    """``drift-observer demo``."""
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    bag, replayed, live_bag = out / "bench", out / "replayed", out / "live"
    params, plot = out / "params.yaml", out / "demo.png"
    started = time.monotonic()

    print("\n== 1. a synthetic bench ==", flush=True)
    _cli("synth", str(bag), "--scenario", args.scenario, "--duration", f"{args.duration:g}",
         "--seed", str(args.seed), "--force")
    scenario = read_scenario(bag) or {}
    values = _identify_and_tune(bag, params, scenario)

    print("\n== 3. offline replay ==", flush=True)
    skip = float(scenario.get("warmup", 10.0)) + 20.0  # sensor warm-up, then convergence
    res = json.loads(_cli("replay", str(bag), str(replayed), "--params", str(params),
                          "--metrics-skip", f"{skip:g}", "--force", "--json", capture=True))

    live: dict[str, Series] | None = None
    if not args.offline_only:
        live = _live_run(bag, params, live_bag, args.rate, args.duration)

    print("\n== 5. plot ==", flush=True)
    _cli("plot", str(replayed), str(plot), "--force")

    not_exact = [_report(res, values, bag, replayed, live, skip, out)]
    print(f"plot: {plot.resolve()}")
    if not args.no_map:
        not_exact.append(_map_demo(out, args.seed, args.map_rate, args.offline_only))
    print(f"demo took {time.monotonic() - started:.0f} s")
    failed = [x for x in not_exact if x]
    if failed:
        raise CliError("live and replay are not equal: " + "; ".join(failed))
    return 0


def _identify_and_tune(bag: Path, params: Path, scenario: dict[str, Any]) -> dict[str, Any]:
    """2.: ``identify`` and ``tune`` write ``params`` from the bag alone; its values."""
    print("\n== 2. parameters from the data (identify, tune) ==", flush=True)
    ident = json.loads(_cli("identify", str(bag), "--json", "--out", str(params),
                            capture=True))
    tuned = json.loads(_cli("tune", str(bag), "--params", str(params), "--json",
                            "--out", str(params), capture=True))
    values = load_params_yaml(params)
    true_a, true_tau = scenario.get("a"), scenario.get("tau")
    print(f"identified a = {ident['a']:.4f} (synth: {true_a}), tau = {ident['tau']:.3f} s "
          f"(synth: {true_tau} s of continuous-time delay; the discrete model of eq. 1 sees "
          "about half a step more)")
    lo, hi = tuned["flat_range"]
    colour = tuned.get("model_error") or {}
    how = ("for the least estimate error under the coloured model error tune found "
           f"(innovation likelihood: {tuned['likelihood_noise_ratio']:.3g}, flat"
           if colour.get("coloured") else "by innovation likelihood (flat")
    line = (f"tuned noise_ratio = {tuned['noise_ratio']:.3g} {how} within 1 log-likelihood "
            f"unit over {lo:.2g} .. {hi:.2g})")
    if tuned.get("truth_optimal") is not None:
        line += f"; truth-optimal {tuned['truth_optimal']:.3g} (not used)"
    print(line)
    return values


def _live_run(bag: Path, params: Path, live_bag: Path, rate: float,
              duration_s: float) -> dict[str, Series]:
    """4.: the node on ``params`` fed by ``play --clock``; its outputs also kept in
    ``live_bag``."""
    print("\n== 4. live: node (sim time) + play --clock ==", flush=True)
    live = _record_live(bag, ["--params-file", str(params)], rate, duration_s, _ros_env())
    with BagWriter(live_bag, overwrite=True) as w:
        for topic in OUTPUTS:
            w.add_topic(topic)
        w.write(live)
    print(f"recorded {sum(s.t_ns.size for s in live.values())} output messages "
          f"into {live_bag}")
    return live


def _report(res: dict[str, Any], values: dict[str, Any], bag: Path, replayed: Path,
            live: dict[str, Series] | None, skip: float, out: Path) -> str:
    """The result: RMSE against the truth of replay (and of live, run with the parameters
    ``values``), the final drift. Returns why live's nox/drift is not replay's, step by step
    ("" if it is, or without live)."""
    print("\n== result ==")
    metrics = res["metrics"]
    rows = [("model alone", metrics["model"]["rmse"]),
            ("sensor alone", metrics["sensor"]["rmse"]),
            ("estimate m + drift (real time), replay", metrics["estimate"]["rmse"]),
            ("aligned estimate (eq. 26), replay", metrics["aligned"]["rmse"])]
    not_exact = ""
    if live is not None:
        par = Params.create(**values)
        d_s = par.delay_steps * par.sample_period  # the aligned estimate's look-back
        lm = _live_metrics(bag, live, d_s, skip)
        rows += [("estimate m + drift (real time), live", lm["estimate_rmse"]),
                 ("aligned estimate (eq. 26), live", lm["aligned_rmse"])]
        # Step by step; the node may not reach the last step.
        not_exact = _compare_exact("nox/drift step by step", "steps", live["nox/drift"].values,
                                   read_series(replayed, "nox/drift").values, True)
    print("RMSE against the ground truth (ppm):")
    for name, v in rows:
        print(f"  {name:<42} {v:8.2f}")
    true_final = res.get("true_final_drift")
    print(f"final drift {res['final_drift']:.2f} ppm"
          + (f" (true {true_final:.2f} ppm)" if true_final is not None else "")
          + f"; outputs in {out}/")
    return not_exact


#: The drift map part: bench length (s) and model rate (Hz: above the 10 Hz steps, and few
#: messages, since play --clock paces every message with its clock gaps).
MAP_DURATION_S = 240.0
MAP_MODEL_RATE = 20.0
MAP_OUTPUTS = ("nox/estimate", "nox/estimate_map", "nox/drift")


def _half_rmse(s: Series, truth: Series) -> float:
    """RMSE against the truth (zero-order hold) over the second half of the run."""
    half = truth.t_ns[0] + (truth.t_ns[-1] - truth.t_ns[0]) // 2
    keep = s.t_ns >= half
    i = np.searchsorted(truth.t_ns, s.t_ns[keep], side="right") - 1
    ok = i >= 0
    return _rmse(s.values[keep][ok] - truth.values[i[ok]])


def _map_demo(out: Path, seed: int, rate: float, offline_only: bool) -> str:
    """6.: the drift map on an op-map bench, offline and live (see the module docstring).
    Returns why live and replay's map estimates are not equal ("" if they are)."""
    bag, replayed = out / "op_map", out / "op_map_replayed"
    map_file, plot = out / "drift_map.yaml", out / "drift_map.png"
    print("\n== 6. the operating-point drift map on an op-map bench ==", flush=True)
    _cli("synth", str(bag), "--scenario", "op-map", "--duration", f"{MAP_DURATION_S:g}",
         "--model-rate", f"{MAP_MODEL_RATE:g}", "--seed", str(seed), "--force")
    res = json.loads(_cli("replay", str(bag), str(replayed), "--drift-map", "--map-out",
                          str(map_file), "--force", "--json", capture=True))
    _cli("plot", str(replayed), str(plot), "--force")
    truth = read_series(bag, "nox/truth")
    rows = [("estimate m + drift, replay", _half_rmse(read_series(replayed, "nox/estimate"),
                                                      truth)),
            ("map estimate m + Θ(n, m_f), replay",
             _half_rmse(read_series(replayed, "nox/estimate_map"), truth))]
    live: dict[str, Series] | None = None
    if not offline_only:
        live = _record_live(bag, ["-p", "drift_map.enabled:=true"], rate, MAP_DURATION_S,
                            _ros_env(), outputs=MAP_OUTPUTS,
                            play_topics=("nox/model", "nox/sensor", "engine/speed",
                                         "engine/fuel_mass"))
        rows += [("estimate m + drift, live", _half_rmse(live["nox/estimate"], truth)),
                 ("map estimate m + Θ(n, m_f), live",
                  _half_rmse(live["nox/estimate_map"], truth))]
    print("RMSE against the ground truth, second half of the run (ppm):")
    for name, v in rows:
        print(f"  {name:<42} {v:8.2f}")
    not_exact = ""
    if live is not None:
        not_exact = _compare_exact("nox/estimate_map message by message", "messages",
                                   live["nox/estimate_map"].values,
                                   read_series(replayed, "nox/estimate_map").values)
    dm = res["drift_map"]
    err = dm.get("error_vs_true_map") or {}
    line = (f"learned map: {dm['learned_nodes']} of "
            f"{len(dm['speed_breakpoints']) * len(dm['fuel_breakpoints'])} nodes")
    if err.get("rmse") is not None:
        line += f", RMSE {err['rmse']:.2f} ppm against the true map at the visited nodes"
    print(line + f"; map file {map_file}, plot {plot.resolve()}")
    return not_exact
