"""Issue 25 §4 alone: the drift map on the 8 real-trace benches, in minutes.

Owns the fast loop over the §4 table of :mod:`real_trace` (10 Hz grid sensor; 2 recordings x
{global, op} drift x {white, ar1} model error): the same identify → tune → replay
--drift-map chain and the same scoring (:func:`real_trace.identify_tune`,
:func:`real_trace.replay_map`, :func:`real_trace.map_row`), with what does not depend on the
map learner kept in ``--cache`` between runs: the bag, identify's and tune's results, the
per-sample reference's ρ and the joint-KF reference (:func:`real_trace.joint_reference`).
Only the replay runs again, so a change of the learner is measured in about a minute.

    PYTHONPATH=. .venv/bin/python benchmarks/map_study.py [--cache DIR] [--set NAME=VALUE ...]
        [--seed N] [--json]

``--set drift_map.init_weight=0.05`` (any number of them) adds parameters to the tuned params
file of every bench before the replay (the learner's settings under study). ``--seed N``
draws the benches' drift, model error and true node map anew (``make_bench``'s seed; cache
keys end in ``-sN``): the held-out check of a change chosen on seed 0. Skips with one line
(exit 0) when the data folder is absent.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))

import real_trace as rt
import reference_kf as ref
import trace_bench as tb
from trace_bench import Bench


def fixed_part(bench: Bench, work: Path) -> dict[str, Any]:
    """identify, tune and the two references of a bench (cached in ``work/fixed.json``)."""
    cache = work / "fixed.json"
    if cache.is_file() and (work / "tuned.yaml").is_file():
        out: dict[str, Any] = json.loads(cache.read_text())
        return out
    ident, tune = rt.identify_tune(bench, work)
    rho_ref, _ = ref.best_per_sample(bench.model, bench.truth, bench.sensor_ns, bench.sensor,
                                     a=tb.A_TRUE, d=tb.DELAY_STEPS, period_ns=tb.PERIOD_NS,
                                     k0=rt.K0)
    out = {"a": float(ident["a"]), "tau": float(ident["tau"]),
           "rho": float(tune["noise_ratio"]), "rho_ref": rho_ref,
           "joint": list(rt.joint_reference(bench, rho_ref))}
    cache.write_text(json.dumps(out))
    return out


def with_settings(tuned: Path, out: Path, sets: list[tuple[str, float]]) -> Path:
    """The tuned params file (``out``) with the map learner's settings of this checkout's
    defaults (a cached file may hold older ones; tune writes the defaults of the code that
    runs it) and then the ``--set`` parameters."""
    from drift_observer.core.map_settings import MapSettings

    doc = yaml.safe_load(tuned.read_text())
    section = next(iter(doc.values()))["ros__parameters"]
    section["drift_map"].update(MapSettings().to_dict())
    for name, value in sets:
        *path, leaf = name.split(".")
        node = section
        for key in path:
            node = node.setdefault(key, {})
        node[leaf] = value
    out.write_text(yaml.safe_dump(doc))
    return out


def parse_set(text: str) -> tuple[str, float]:
    """``NAME=VALUE`` of ``--set``."""
    name, _, value = text.partition("=")
    return name.strip(), float(value)


def main() -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--data", type=Path, default=tb.find_data())
    ap.add_argument("--cache", type=Path, default=None,
                    help="keep the map-independent part here between runs")
    ap.add_argument("--set", type=parse_set, action="append", default=[],
                    metavar="NAME=VALUE", help="a parameter added to every bench's params")
    ap.add_argument("--seed", type=int, default=0, help="the benches' draw (default 0)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if not all((args.data / f).is_file() for f in tb.FILES):
        print(f"map_study: skipped, the data are not at {args.data}")
        return 0
    with tempfile.TemporaryDirectory(prefix="map_study.") as tmp:
        root = args.cache if args.cache is not None else Path(tmp)
        maps = run_all(args.data, root, args.set, args.seed)
    if args.json:
        print(json.dumps(maps, indent=1))
    else:
        print("settings:", ", ".join(f"{n}={v:g}" for n, v in args.set) or "defaults",
              f"(seed {args.seed})" if args.seed else "")
        rt.print_map_table(maps)
    return 0


def run_all(data: Path, root: Path, sets: list[tuple[str, float]],
            seed: int = 0) -> list[dict[str, Any]]:
    """The §4 rows of the 8 benches (module docstring; ``seed``: ``make_bench``'s)."""
    maps: list[dict[str, Any]] = []
    for f in tb.FILES:
        trace = tb.load_trace(data / f)
        for drift in ("global", "op"):
            for error in ("white", "ar1"):
                bench = tb.make_bench(trace, drift, error, tb.TIMINGS[0], seed=seed)
                work = root / (f"{trace.name}-{drift}-{error}" + (f"-s{seed}" if seed else ""))
                work.mkdir(parents=True, exist_ok=True)
                fixed = fixed_part(bench, work)
                t0 = time.perf_counter()
                params = with_settings(work / "tuned.yaml", work / "study.yaml", sets)
                chain = rt.replay_map(bench, work, params, work / "out", [])
                row = rt.map_row(bench, chain, fixed["rho_ref"], tuple(fixed["joint"]))
                row.update(rho=fixed["rho"], a=fixed["a"], replay_s=time.perf_counter() - t0)
                maps.append(row)
    return maps


if __name__ == "__main__":
    sys.exit(main())
