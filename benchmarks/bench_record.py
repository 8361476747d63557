"""``drift-observer record`` at 1 kHz: messages lost on reliable QoS, and memory over time.

    .venv/bin/python benchmarks/bench_record.py [--seconds 60] [--rate 1000] [--topics 2]

A scaled run of the hour the issue asks about: this process publishes ``--topics`` Float64
topics (``nox/model``, ``nox/sensor``, ...) at ``--rate`` Hz each, reliable, keep last 1000,
each message carrying its sequence number; ``drift-observer record`` (a separate process)
records them. The recorder's RSS is sampled every second from /proc; a least-squares line
through the samples after a 10 s warm-up gives the growth per minute and its extrapolation to
one hour. Afterwards the bag is read back: every message must be there, in order, with its
value (lost = published - recorded). DDS stays on loopback in a domain of its own (claimed
in 60..79, like bench_node).
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
TOPIC_NAMES = ("nox/model", "nox/sensor", "engine/speed", "engine/fuel_mass")


def rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError("no VmRSS")


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--rate", type=float, default=1000.0, help="messages per second per topic")
    ap.add_argument("--topics", type=int, default=2, choices=range(1, len(TOPIC_NAMES) + 1))
    args = ap.parse_args()

    from drift_observer.io.domain_lock import claim_domain

    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ.pop("ROS_STATIC_PEERS", None)
    os.environ["ROS_DOMAIN_ID"] = str(claim_domain(60, 79))
    import rclpy
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64

    from drift_observer.io.bags import open_bag

    topics = TOPIC_NAMES[: args.topics]
    out = Path(tempfile.mkdtemp(prefix="bench_record.")) / "rec"
    rec = subprocess.Popen([sys.executable, "-m", "drift_observer.cli", "record", str(out),
                            "--topics", *topics], stdout=subprocess.DEVNULL,
                           stderr=subprocess.PIPE, text=True, env=dict(os.environ))
    rclpy.init()
    node = rclpy.create_node("bench_record_publisher")
    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                     reliability=ReliabilityPolicy.RELIABLE)
    pubs = [node.create_publisher(Float64, t, qos) for t in topics]
    try:
        deadline = time.monotonic() + 60.0
        while any(p.get_subscription_count() == 0 for p in pubs):
            if rec.poll() is not None or time.monotonic() > deadline:
                raise SystemExit("the recorder did not subscribe")
            time.sleep(0.05)
        time.sleep(1.0)
        n = int(args.seconds * args.rate)
        period = 1.0 / args.rate
        samples: list[tuple[float, int]] = []
        msg = Float64()
        cpu0 = cpu_seconds(rec.pid)
        t0 = time.perf_counter()
        next_sample = t0
        for i in range(n):
            due = t0 + i * period
            now = time.perf_counter()
            if due > now:
                time.sleep(due - now)
            msg.data = float(i)
            for p in pubs:
                p.publish(msg)
            if now >= next_sample:
                samples.append((now - t0, rss_kib(rec.pid)))
                next_sample += 1.0
        sent_s = time.perf_counter() - t0
        time.sleep(2.0)  # what is in flight
        samples.append((time.perf_counter() - t0, rss_kib(rec.pid)))
        cpu = cpu_seconds(rec.pid) - cpu0
        rec.send_signal(signal.SIGINT)
        _, err = rec.communicate(timeout=60)
    finally:
        node.destroy_node()
        rclpy.shutdown()
        if rec.poll() is None:
            rec.kill()
            rec.wait()
    if rec.returncode != 0:
        print(err, file=sys.stderr)
        return 1
    lost = 0
    with open_bag(out) as bag:
        for t in topics:
            v = bag.series(t).values
            lost += n - v.size
            exact = v.size == n and v.tobytes() == np.arange(n, dtype=np.float64).tobytes()
            print(f"{t}: published {n}, recorded {v.size}, values in order and exact: "
                  f"{'yes' if exact else 'NO'}")
    size = sum(f.stat().st_size for f in out.iterdir())
    ts = np.array([s[0] for s in samples])
    rss = np.array([s[1] for s in samples], dtype=float)
    keep = ts >= min(10.0, ts[-1] / 2)
    slope = float(np.polyfit(ts[keep], rss[keep], 1)[0]) if keep.sum() >= 3 else float("nan")
    hour_growth = slope * (3600.0 - ts[-1]) / 1024.0
    total = n * len(topics)
    print(f"rate: {total / sent_s:.0f} msg/s published for {sent_s:.1f} s "
          f"({len(topics)} topic(s) x {args.rate:g} Hz); lost on reliable QoS: {lost} of "
          f"{total}")
    print(f"recorder RSS: {rss[0] / 1024:.1f} MiB at start, {rss.max() / 1024:.1f} MiB peak, "
          f"{rss[-1] / 1024:.1f} MiB at the end; slope after warm-up {slope * 60:+.1f} KiB/min "
          f"-> {hour_growth:+.1f} MiB more over an hour")
    print(f"recorder CPU: {cpu / sent_s * 100:.0f}% of one core; bag {size / 1e6:.1f} MB "
          f"({size / total:.0f} B/message)")
    for f in sorted(out.iterdir()):
        f.unlink()
    out.rmdir()
    out.parent.rmdir()
    return 0 if lost == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
