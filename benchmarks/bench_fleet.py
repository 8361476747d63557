"""``drift-observer fleet`` on Dask: throughput with 1 and 2 workers, the per-task overhead
against a plain in-process loop over replay, and the client's memory from 40 to 400
recordings. Printed as ratios from one run.

* A fleet of ``--recordings`` (default 40) synthetic recordings (soi-steps, ``--duration``
  s each, default 9000 s: about 2.2 million messages, >= 1 s of replay each), four different
  benches copied round-robin.
* ``loop``: ``bag_input`` + ``replay_bag`` over the recordings in this process, one after the
  other (what a shell loop over ``replay`` does, without its process start-ups).
* ``1 worker`` / ``2 workers``: :func:`~drift_observer.tools.fleet.run_fleet` on a
  LocalCluster of that many single-threaded worker processes, started and warmed up
  beforehand (its start-up is printed separately). The time compared is the tasks' (from the
  first submitted to the last result, ``FleetSummary.tasks_s``); the whole call, with
  summary.json and fleet.png (matplotlib: a fixed 1-3 s), is printed beside it. Goals:
  1 worker within 1.15x of the loop; 2 workers >= 1.7x the throughput of 1 on 2 cores.
* ``--rounds`` (default 3) rounds of loop, 1 worker, 2 workers, one after the other, both
  clusters up throughout: each round's ratios come from minutes of the same machine state,
  and the medians of the rounds are the figures (on a shared 2-core machine one pass of the
  loop alone varied by 30 % between two passes).
* ``client RSS``: peak RSS of the client process (``ru_maxrss`` of a fresh process that runs
  ``run_fleet`` with its own 2-worker cluster) for 40 and for 400 short recordings (10 s
  each). Flat: about equal.

    .venv/bin/python benchmarks/bench_fleet.py [--recordings 40] [--duration 9000] [--rounds 3]

The machine this runs on may be shared: the figures are what this run measured.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _make(folder: Path, n: int, duration: float) -> list[Path]:
    from drift_observer.tools.synth import Scenario, write_scenario_bag

    folder.mkdir(parents=True, exist_ok=True)
    seeds = []
    for k in range(min(4, n)):
        p = folder / f"src{k}.mcap"
        write_scenario_bag(p, Scenario(scenario="soi-steps", duration=duration, seed=k,
                                       a=(0.85, 0.9, 0.93, 0.95)[k]))
        seeds.append(p)
    out = []
    for i in range(n):
        dst = folder / f"bench{i % 4}" / f"r{i:04d}.mcap"
        dst.parent.mkdir(exist_ok=True)
        shutil.copy(seeds[i % len(seeds)], dst)
        out.append(dst)
    for p in seeds:
        p.unlink()
    return out


def _loop(recs: list[Path], work: Path) -> float:
    from drift_observer.core.params import Params
    from drift_observer.tools.convert import RecordingOptions, bag_input
    from drift_observer.tools.replay import replay_bag

    t0 = time.perf_counter()
    for r in recs:
        with bag_input(r, RecordingOptions(), tmpdir=work, warnings=None) as bag:
            replay_bag(bag, work / "out.replay", Params(), overwrite=True)
        shutil.rmtree(work / "out.replay", ignore_errors=True)
    return time.perf_counter() - t0


def _cluster(workers: int) -> tuple[object, object, float]:
    import logging

    import dask
    from distributed import Client, LocalCluster

    from drift_observer.tools.fleet import LOCAL_CONFIG, worker_versions

    logging.getLogger("distributed").setLevel(logging.ERROR)  # the clusters' closing INFO
    t0 = time.perf_counter()
    with dask.config.set(LOCAL_CONFIG):
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               host="127.0.0.1", dashboard_address=None,
                               scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
                               silence_logs=logging.CRITICAL)
    client = Client(cluster)
    client.run(worker_versions)  # imports the replay code on every worker
    return cluster, client, time.perf_counter() - t0


def _fleet(root: Path, out: Path, client: object) -> tuple[float, float]:
    """One fleet over ``root`` on the running ``client``: (tasks_s, whole run_fleet s)."""
    from drift_observer.tools.fleet import FleetOptions, run_fleet

    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    s = run_fleet([root], out, FleetOptions(), client=client)
    took = time.perf_counter() - t0
    assert s.failed == 0, s.document["rows"][:3]
    return s.tasks_s, took


def _client_rss(root: str, out: str) -> None:
    """(Child process) run a fleet on its own 2-worker cluster; print this process's peak
    RSS (the client's; the workers are other processes)."""
    import psutil

    from drift_observer.tools.fleet import FleetOptions, run_fleet

    t0 = time.perf_counter()
    s = run_fleet([root], out, FleetOptions(workers=2))
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    now = psutil.Process().memory_info().rss / 2**20
    print(json.dumps({"rss_mib": rss, "rss_end_mib": now, "rows": s.total,
                      "failed": s.failed, "elapsed_s": time.perf_counter() - t0}))


def _rss_for(n: int, work: Path) -> dict[str, float]:
    root = work / f"short{n}"
    _make(root, n, 10.0)
    r = subprocess.run([sys.executable, __file__, "--client-rss", str(root),
                        str(work / f"out-short{n}")], capture_output=True, text=True,
                       check=True)
    doc: dict[str, float] = json.loads(r.stdout.strip().splitlines()[-1])
    return doc


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--recordings", type=int, default=40)
    ap.add_argument("--duration", type=float, default=9000.0)
    ap.add_argument("--rounds", type=int, default=3,
                    help="rounds of loop, 1 worker, 2 workers (interleaved; medians printed)")
    ap.add_argument("--client-rss", nargs=2, metavar=("ROOT", "OUT"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.client_rss:
        _client_rss(*args.client_rss)
        return 0
    with open("/proc/loadavg") as f:
        load = f.read().split()[:3]
    print(f"cores {os.cpu_count()}, load average {' '.join(load)} at the start")
    with tempfile.TemporaryDirectory(prefix="bench_fleet_") as tmp:
        work = Path(tmp)
        recs = _make(work / "fleet", args.recordings, args.duration)
        msgs = 0
        from drift_observer.io.bags import open_bag

        with open_bag(recs[0]) as b:
            msgs = b.message_count
        print(f"fleet: {len(recs)} recordings of {args.duration:g} s ({msgs} messages each)")
        c1, cl1, s1 = _cluster(1)
        c2, cl2, s2 = _cluster(2)
        print(f"cluster start-up (warmed up)     : 1 worker {s1:.1f} s, 2 workers {s2:.1f} s")
        loops, ones, twos, ones_all, twos_all = [], [], [], [], []
        try:
            for r in range(args.rounds):
                loops.append(_loop(recs, work))
                t1, w1 = _fleet(work / "fleet", work / "out1", cl1)
                t2, w2 = _fleet(work / "fleet", work / "out2", cl2)
                ones.append(t1)
                twos.append(t2)
                ones_all.append(w1)
                twos_all.append(w2)
                print(f"round {r + 1}: loop {loops[-1]:6.2f} s, 1 worker {t1:6.2f} s "
                      f"(run_fleet {w1:.2f} s), 2 workers {t2:6.2f} s (run_fleet {w2:.2f} s)"
                      f"  -> 1 worker / loop {t1 / loops[-1]:.3f}, 2 / 1 {t1 / t2:.3f}",
                      flush=True)
        finally:
            for c in (cl1, cl2, c1, c2):
                c.close()  # type: ignore[attr-defined]
        r1 = statistics.median(o / lp for o, lp in zip(ones, loops))
        r2 = statistics.median(o / t for o, t in zip(ones, twos))
        r1w = statistics.median(o / lp for o, lp in zip(ones_all, loops))
        r2w = statistics.median(o / t for o, t in zip(ones_all, twos_all))
        print(f"ratio 1 worker / loop            : {r1:7.3f}  (median of {args.rounds} rounds; "
              f"goal <= 1.15; with the summary and plot {r1w:.3f})")
        print(f"throughput 2 workers / 1 worker  : {r2:7.3f}  (median of {args.rounds} rounds; "
              f"goal >= 1.7 on 2 idle cores; with the summary and plot {r2w:.3f})")
        over = statistics.median((o - lp) / len(recs) * 1e3 for o, lp in zip(ones, loops))
        print(f"per-task overhead, 1 worker      : {over:7.1f} ms (median)")
        small = _rss_for(40, work)
        big = _rss_for(400, work)
        for n, d in ((40, small), (400, big)):
            print(f"client RSS, {n:3d} recordings      : peak {d['rss_mib']:7.1f} MiB, at the "
                  f"end {d['rss_end_mib']:7.1f} MiB ({d['elapsed_s']:.1f} s incl. start-up)")
        print(f"ratio RSS 400 / 40               : {big['rss_mib'] / small['rss_mib']:7.3f}"
              "  (flat: about 1)")
    with open("/proc/loadavg") as f:
        print(f"load average {' '.join(f.read().split()[:3])} at the end")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
