"""Live-node benchmark: model-message -> estimate-message latency against a bare rclpy relay,
and loss and CPU at 1 kHz model input.

    .venv/bin/python benchmarks/bench_node.py [--domain N] [--rounds R] [--seconds S]
    .venv/bin/python benchmarks/bench_node.py --map-side-by-side [--rounds R] [--seconds S]

Both the node under test (``drift-observer node``) and a minimal rclpy relay (subscribe
``nox/model``, publish the same value on ``nox/estimate``, same QoS, same executor) run as
separate processes in their own namespaces; this process publishes to one and then the other
in interleaved rounds, so both see the same machine load. Latency is measured on this
process's monotonic clock from publish to receipt of the answer (the value carries a sequence
number). DDS stays on loopback (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST) in a domain of its own.

``--map-side-by-side`` (issue 16 item 8): two nodes, one with the drift map off and one with it
on, both fed the same bench: ``nox/model`` at 1 kHz (best effort), ``nox/sensor``,
``engine/speed`` and ``engine/fuel_mass`` at 10 Hz (the operating point wanders over the
default grid, so the map learns), in ``R`` interleaved rounds of ``S`` seconds. Per round: the
share of model messages without an ``nox/estimate`` (loss) and each node's CPU; printed per
round, with the medians and the CPU ratio on/off (goals: loss <= 0.1 %, CPU <= 1.15x, issue 25
§6), and the map-on node's ``nox/estimate_map`` count (so the map was answering). In the same
rounds two bare rclpy relays, one publishing ``nox/estimate`` and one both outputs (each value
serialized once and published twice, as the node does), give the bound: what the second 1 kHz
output costs rclpy and DDS alone, and the ratio a map-on node would have if it did nothing else
more; a third relay with both outputs and the map's two inputs and its service adds what those
entities cost the executor.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
#: The nodes run from the first PYTHONPATH entry if there is one (another source tree, as
#: side_by_side.py and bench_speed.py --after run them), else from this checkout.
SRC = Path(os.environ["PYTHONPATH"].split(os.pathsep)[0]) if os.environ.get("PYTHONPATH") \
    else ROOT


def relay_main(outputs: int = 0, map_inputs: bool = False) -> int:
    """The reference: a bare rclpy relay node with the node's QoS and executor; with
    ``outputs`` 1 or 2 it publishes each value on ``nox/estimate`` (and ``nox/estimate_map``)
    as the node does (serialized Float64, no publisher event callbacks). ``map_inputs``: it
    also has what the map adds to the node's executor, the ``engine/speed`` and
    ``engine/fuel_mass`` subscriptions (their values kept) and a ``~/reset_drift_map``
    Trigger service."""
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from std_msgs.msg import Float64
    from std_srvs.srv import Trigger

    from drift_observer.ros.endpoints import NO_PUB_EVENTS, float64_cdr
    from drift_observer.ros.node import input_qos

    rclpy.init(args=sys.argv)
    node = rclpy.create_node("relay")
    if outputs == 0:
        pub = node.create_publisher(Float64, "nox/estimate", 10)
        out = Float64()

        def cb(msg: Float64) -> None:
            out.data = msg.data
            pub.publish(out)
    else:
        pubs = [node.create_publisher(Float64, t, 10, event_callbacks=NO_PUB_EVENTS)
                for t in ("nox/estimate", "nox/estimate_map")[:outputs]]

        def cb(msg: Float64) -> None:
            raw = float64_cdr(msg.data)
            for p in pubs:
                p.publish(raw)

    node.create_subscription(Float64, "nox/model", cb, input_qos())
    if map_inputs:
        op = {"engine/speed": 0.0, "engine/fuel_mass": 0.0}
        for topic in op:
            def keep(msg: Float64, k: str = topic) -> None:
                op[k] = msg.data

            node.create_subscription(Float64, topic, keep, input_qos())

        def reset(_req: Any, resp: Any) -> Any:
            resp.success = True
            return resp

        node.create_service(Trigger, "~/reset_drift_map", reset)
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    with contextlib.suppress(KeyboardInterrupt, ExternalShutdownException):
        ex.spin()
    return 0


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _teardown(node: Any, procs: dict[str, subprocess.Popen[bytes]]) -> None:
    """The driver node and rclpy down, then the processes this benchmark started."""
    import rclpy

    node.destroy_node()
    rclpy.try_shutdown()
    for p in procs.values():
        p.terminate()
    for p in procs.values():
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()


def side_by_side(rounds: int, seconds: float, env: dict[str, str]) -> int:
    """The ``--map-side-by-side`` run (module docstring)."""
    import math

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64, Float64MultiArray

    names = {"off": "/bench_map_off", "on": "/bench_map_on"}
    procs = {
        name: subprocess.Popen(
            [sys.executable, "-m", "drift_observer.cli", "node", "--ros-args",
             "-r", f"__ns:={ns}", "--log-level", "warn",
             "-p", f"drift_map.enabled:={'true' if name == 'on' else 'false'}"],
            env=env, cwd=SRC, stdout=subprocess.DEVNULL)
        for name, ns in names.items()}
    # The bound: bare relays, one publishing nox/estimate, one both outputs (2 serialized
    # publishes a message, as the map-on node): what the second output costs rclpy and DDS;
    # and one with both outputs and the map's two inputs and service too (relay3).
    relays = {"relay1": "/bench_relay1", "relay2": "/bench_relay2", "relay3": "/bench_relay3"}
    for name, ns in relays.items():
        procs[name] = subprocess.Popen(
            [sys.executable, str(Path(__file__).resolve()), "--relay",
             "--relay-outputs", "1" if name == "relay1" else "2",
             *(["--relay-map-inputs"] if name == "relay3" else []),
             "--ros-args", "-r", f"__ns:={ns}"],
            env=env, cwd=SRC, stdout=subprocess.DEVNULL)
    names.update(relays)
    rclpy.init()
    node = rclpy.create_node("bench_driver")
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    best = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
    pubs: dict[str, dict[str, Any]] = {}
    count = {name: {"estimate": 0, "estimate_map": 0} for name in names}
    for name, ns in names.items():
        pubs[name] = {t: node.create_publisher(Float64, f"{ns}/{t}", best)
                      for t in ("nox/model", "nox/sensor", "engine/speed", "engine/fuel_mass")}
        for topic in ("estimate", "estimate_map"):
            def cb(_msg: Float64, c: dict[str, int] = count[name], k: str = topic) -> None:
                c[k] += 1

            node.create_subscription(Float64, f"{ns}/nox/{topic}", cb, 1000)
    last_map: list[list[float]] = [[]]

    def on_map(msg: Float64MultiArray) -> None:
        last_map[0] = list(msg.data)

    node.create_subscription(Float64MultiArray, f"{names['on']}/nox/drift_map", on_map, 10)
    rows: list[tuple[str, float, float, int, float]] = []
    t_bench = 0.0  # bench time (s), continued over the rounds

    def bench(t: float) -> tuple[float, float, float, float]:
        """(model, sensor, speed rpm, fuel mg/stroke) at bench time ``t``: the sensor shows
        the truth with a 0.3 s delay; a drift that depends on the operating point."""
        speed = 2000.0 + 900.0 * math.sin(t / 7.0)
        fuel = 25.0 + 18.0 * math.sin(t / 4.3)
        truth = 400.0 + 80.0 * math.sin(t / 3.0)
        drift = 10.0 + 0.004 * (speed - 2000.0) + 0.2 * (fuel - 25.0)
        return truth - drift, 400.0 + 80.0 * math.sin((t - 0.3) / 3.0), speed, fuel

    try:
        end = time.monotonic() + 30
        # (the map-off node does not subscribe to the operating point)
        while any(p.get_subscription_count() == 0 for name, d in pubs.items()
                  for t, p in d.items()
                  if name == "on" or (name == "relay3" and t != "nox/sensor")
                  or (name == "off" and t.startswith("nox/"))
                  or t == "nox/model"):
            if time.monotonic() > end:
                raise SystemExit("bench: the nodes did not come up within 30 s")
            ex.spin_once(timeout_sec=0.05)
        msg = Float64()
        for rnd in range(rounds + 1):  # round 0 warms them up (not counted)
            order = ["off", "on", "relay1", "relay2", "relay3"]
            for name in order if rnd % 2 else order[::-1]:
                c0 = dict(count[name])
                pid = procs[name].pid
                cpu0, w0 = cpu_seconds(pid), time.perf_counter()
                n = round(seconds * 1000)
                t0 = time.perf_counter()
                for i in range(n):
                    target = t0 + i / 1000.0
                    while (now := time.perf_counter()) < target:
                        ex.spin_once(timeout_sec=max(0.0, min(target - now, 0.001)))
                    m, y, sp, fu = bench(t_bench + i / 1000.0)
                    msg.data = m
                    pubs[name]["nox/model"].publish(msg)
                    if i % 100 == 0:
                        for topic, v in (("nox/sensor", y), ("engine/speed", sp),
                                         ("engine/fuel_mass", fu)):
                            msg.data = v
                            pubs[name][topic].publish(msg)
                drain = time.perf_counter() + 0.5
                while time.perf_counter() < drain:
                    ex.spin_once(timeout_sec=0.01)
                used = cpu_seconds(pid) - cpu0
                cpu = used / (time.perf_counter() - w0) * 100
                got = count[name]["estimate"] - c0["estimate"]
                got_map = count[name]["estimate_map"] - c0["estimate_map"]
                if rnd:
                    rows.append((name, 100.0 * max(0.0, 1 - got / n), cpu, got_map,
                                 used / max(got, 1) * 1e6))
            t_bench += seconds
    finally:
        _teardown(node, procs)
    print(f"drift map side by side: {rounds} interleaved rounds of {seconds:g} s, nox/model at "
          f"1 kHz, sensor and operating point at 10 Hz ({os.cpu_count()} CPUs, loopback)")
    print(f"{'round':>5} {'map':>6} {'loss %':>7} {'CPU %':>7} {'estimate_map msgs':>18} "
          f"{'CPU us/estimate':>16}")
    for i, (name, loss, cpu, gm, per_est) in enumerate(rows):
        print(f"{i // 5 + 1:5d} {name:>6} {loss:7.2f} {cpu:7.1f} {gm:18d} {per_est:16.1f}")
    med = {name: (statistics.median(r[1] for r in rows if r[0] == name),
                  statistics.median(r[2] for r in rows if r[0] == name),
                  statistics.median(r[4] for r in rows if r[0] == name)) for name in names}
    ratios = [on[2] / off[2] for off, on in zip((r for r in rows if r[0] == "off"),
                                                  (r for r in rows if r[0] == "on"))]
    learned = sum(1 for v in last_map[0] if math.isfinite(v))
    print(f"map-on node: {learned} of {len(last_map[0])} nodes learned at the end (nox/drift_map)")
    print(f"median loss: map off {med['off'][0]:.2f} %, map on {med['on'][0]:.2f} % "
          f"(goal <= 0.1 %)")
    print(f"median CPU: map off {med['off'][1]:.1f} %, map on {med['on'][1]:.1f} % of a core; "
          f"ratio on/off per round {', '.join(f'{r:.2f}' for r in ratios)}, median "
          f"{statistics.median(ratios):.2f} (goal <= 1.15x)")
    per = [on[4] / off[4] for off, on in zip((r for r in rows if r[0] == "off"),
                                               (r for r in rows if r[0] == "on"))]
    print(f"CPU per nox/estimate received (what a lossy round does not understate): ratio "
          f"on/off per round {', '.join(f'{r:.2f}' for r in per)}, median "
          f"{statistics.median(per):.2f}")
    extra = med["relay2"][2] - med["relay1"][2]
    print(f"the bound: a bare relay's CPU per message, one output {med['relay1'][2]:.1f} us, both "
          f"outputs {med['relay2'][2]:.1f} us (medians; loss {med['relay1'][0]:.2f} / "
          f"{med['relay2'][0]:.2f} %): the second output costs {extra:.1f} us, so a map-on node "
          f"that did nothing else more than the map-off one ({med['off'][2]:.1f} us) would be at "
          f"{(med['off'][2] + extra) / med['off'][2]:.2f}x")
    extra3 = med["relay3"][2] - med["relay1"][2]
    print(f"with the map's two inputs and its service as well (relay3, {med['relay3'][2]:.1f} us, "
          f"loss {med['relay3'][0]:.2f} %): {extra3:.1f} us more than one output, so a map-on "
          f"node that did nothing else more would be at "
          f"{(med['off'][2] + extra3) / med['off'][2]:.2f}x; per round relay3/relay1 "
          + ", ".join(f"{b[4] / a[4]:.2f}" for a, b in zip(
              (r for r in rows if r[0] == "relay1"), (r for r in rows if r[0] == "relay3"))))
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--domain", type=int, default=None,
                    help="ROS_DOMAIN_ID for this run (default: the first free one in 60..79)")
    ap.add_argument("--rounds", type=int, default=6, help="interleaved latency rounds")
    ap.add_argument("--per-round", type=int, default=150, help="messages per round")
    ap.add_argument("--seconds", type=float, default=5.0, help="duration of the 1 kHz run")
    ap.add_argument("--node-param", action="append", default=[], metavar="NAME:=VALUE",
                    help="a parameter of the node under test (repeatable), e.g. "
                         "drift_map.enabled:=true")
    ap.add_argument("--map-side-by-side", action="store_true",
                    help="the map-off and the map-on node side by side (module docstring)")
    ap.add_argument("--relay", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--relay-outputs", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--relay-map-inputs", action="store_true", help=argparse.SUPPRESS)
    args, _ros_args = ap.parse_known_args()
    if args.relay:
        return relay_main(args.relay_outputs, args.relay_map_inputs)

    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ.pop("ROS_STATIC_PEERS", None)
    if args.domain is None:
        from drift_observer.io.domain_lock import claim_domain

        args.domain = claim_domain(60, 79)
    os.environ["ROS_DOMAIN_ID"] = str(args.domain)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    if args.map_side_by_side:
        return side_by_side(args.rounds, args.seconds, env)

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64

    procs = {
        "node": subprocess.Popen(
            [sys.executable, "-m", "drift_observer.cli", "node", "--ros-args",
             "-r", "__ns:=/bench_dut", "--log-level", "warn",
             # The values are sequence numbers, not NOx: all of them plausible.
             "-p", "valid_range:=[-1.0e9, 1.0e9]",
             *(x for p in args.node_param for x in ("-p", p))],
            env=env, cwd=SRC, stdout=subprocess.DEVNULL),
        "relay": subprocess.Popen(
            [sys.executable, str(Path(__file__).resolve()), "--relay", "--ros-args",
             "-r", "__ns:=/bench_relay"],
            env=env, cwd=SRC, stdout=subprocess.DEVNULL),
    }
    rclpy.init()
    node = rclpy.create_node("bench_driver")
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    pubs = {}
    recv: dict[str, dict[int, float]] = {"node": {}, "relay": {}}
    qos_pub = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
    for name, ns in (("node", "/bench_dut"), ("relay", "/bench_relay")):
        pubs[name] = node.create_publisher(Float64, f"{ns}/nox/model", qos_pub)

        def cb(msg: Float64, store: dict[int, float] = recv[name]) -> None:
            store[round(msg.data)] = time.perf_counter()

        node.create_subscription(Float64, f"{ns}/nox/estimate", cb, 1000)
    try:
        end = time.monotonic() + 30
        while any(p.get_subscription_count() == 0 for p in pubs.values()) or any(
            node.count_publishers(f"{ns}/nox/estimate") == 0
            for ns in ("/bench_dut", "/bench_relay")
        ):
            if time.monotonic() > end:
                raise SystemExit("bench: processes did not come up within 30 s")
            ex.spin_once(timeout_sec=0.05)

        def send(name: str, seq0: int, n: int, rate: float) -> dict[int, float]:
            sent: dict[int, float] = {}
            msg = Float64()
            t0 = time.perf_counter()
            for i in range(n):
                target = t0 + i / rate
                while (now := time.perf_counter()) < target:
                    ex.spin_once(timeout_sec=max(0.0, min(target - now, 0.001)))
                msg.data = float(seq0 + i)
                sent[seq0 + i] = time.perf_counter()
                pubs[name].publish(msg)
            drain = time.perf_counter() + 0.5
            while time.perf_counter() < drain:
                ex.spin_once(timeout_sec=0.01)
            return sent

        # Warm-up, then interleaved latency rounds at 100 Hz.
        seq = 1
        for name in ("node", "relay"):
            send(name, seq, 50, 100.0)
            seq += 50
        lat: dict[str, list[float]] = {"node": [], "relay": []}
        for _ in range(args.rounds):
            for name in ("node", "relay"):
                sent = send(name, seq, args.per_round, 100.0)
                seq += args.per_round
                lat[name] += [(recv[name][k] - t) * 1e6 for k, t in sent.items()
                              if k in recv[name]]

        # 1 kHz: loss (estimates not received) and CPU of each process.
        load = {}
        for name in ("node", "relay"):
            pid = procs[name].pid
            c0, w0 = cpu_seconds(pid), time.perf_counter()
            n = round(args.seconds * 1000)
            sent = send(name, seq, n, 1000.0)
            seq += n
            cpu = (cpu_seconds(pid) - c0) / (time.perf_counter() - w0) * 100
            got = sum(1 for k in sent if k in recv[name])
            load[name] = (100.0 * (1 - got / n), cpu)
    finally:
        _teardown(node, procs)

    def q(xs: list[float], f: float) -> float:
        return statistics.quantiles(xs, n=100)[round(f * 100) - 1] if len(xs) > 2 else float("nan")

    print(f"drift_observer node benchmark (ROS_DOMAIN_ID={args.domain}, loopback, "
          f"{os.cpu_count()} CPUs)")
    print(f"{'':28}{'node':>12}{'relay':>12}{'ratio':>8}")
    med = {k: statistics.median(v) for k, v in lat.items()}
    p90 = {k: q(v, 0.9) for k, v in lat.items()}
    print(f"{'latency median (us)':28}{med['node']:12.0f}{med['relay']:12.0f}"
          f"{med['node'] / med['relay']:8.2f}")
    print(f"{'latency p90 (us)':28}{p90['node']:12.0f}{p90['relay']:12.0f}"
          f"{p90['node'] / p90['relay']:8.2f}")
    print(f"{'samples':28}{len(lat['node']):12d}{len(lat['relay']):12d}")
    print(f"{'loss at 1 kHz (%)':28}{load['node'][0]:12.2f}{load['relay'][0]:12.2f}")
    print(f"{'CPU at 1 kHz (% of a core)':28}{load['node'][1]:12.1f}{load['relay'][1]:12.1f}")
    goal = med["node"] / med["relay"] <= 1.5
    print(f"median latency ratio {med['node'] / med['relay']:.2f} "
          f"({'meets' if goal else 'misses'} the <= 1.5x goal)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
