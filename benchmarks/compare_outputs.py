"""Every output the package writes, before and after a change, compared (issue "House II").

Runs one fixed set of commands (synth of every scenario and a fleet, replay with and without
the drift map, convert from CSV and MDF4, export, identify, tune, fleet) with each of two
source trees first on ``PYTHONPATH`` and compares what they wrote:

* bags: every message of every topic (log time, publish time, the CDR bytes), the
  ``custom_data`` and the message counts of ``metadata.yaml``. Topic names are compared
  without their leading ``/`` when ``--topics-qualified`` says the change made them fully
  qualified (the one difference House II allows), and exactly otherwise;
* YAML (params, maps) and CSV files: byte for byte;
* JSON (``--json`` reports, ``summary.json``): parsed, with the keys that name the run
  (paths, elapsed times, versions) left out.

    python benchmarks/compare_outputs.py BEFORE_SRC AFTER_SRC [--work DIR] [--topics-qualified]

``BEFORE_SRC`` and ``AFTER_SRC`` are source trees (e.g. ``git worktree add /tmp/before
<commit>``); both run with this interpreter (one venv). Exit 0 when everything is the same.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import yaml
from mcap.reader import make_reader

#: (output name, drift-observer arguments); ``{w}`` is the tree's work folder.
COMMANDS: list[tuple[str, list[str]]] = [
    ("soi", ["synth", "{w}/soi", "--scenario", "soi-steps", "--duration", "60", "--seed", "0"]),
    ("eudc", ["synth", "{w}/eudc", "--scenario", "eudc", "--duration", "120", "--seed", "1"]),
    ("opmap", ["synth", "{w}/opmap", "--scenario", "op-map", "--duration", "300", "--seed", "2"]),
    ("jitter", ["synth", "{w}/jitter", "--scenario", "soi-steps", "--duration", "60",
                "--sensor-rate", "1", "--jitter", "0.03", "--seed", "3"]),
    ("identify.yaml", ["identify", "{w}/soi", "--out", "{w}/identify.yaml"]),
    ("identify.json", ["identify", "{w}/soi", "--json"]),
    ("tune.yaml", ["tune", "{w}/soi", "--params", "{w}/identify.yaml", "--out", "{w}/tune.yaml"]),
    ("tune.json", ["tune", "{w}/soi", "--params", "{w}/identify.yaml", "--json"]),
    ("soi_out", ["replay", "{w}/soi", "{w}/soi_out", "--params", "{w}/tune.yaml", "--json"]),
    ("eudc_out", ["replay", "{w}/eudc", "{w}/eudc_out", "--json"]),
    ("jitter_out", ["replay", "{w}/jitter", "{w}/jitter_out", "--json"]),
    ("opmap_out", ["replay", "{w}/opmap", "{w}/opmap_out", "--drift-map", "--map-out",
                   "{w}/map.yaml", "--json"]),
    ("opmap_in_out", ["replay", "{w}/opmap", "{w}/opmap_in_out", "--drift-map", "--map-in",
                      "{w}/map.yaml", "--json"]),
    ("soi.csv", ["export", "{w}/soi_out", "{w}/soi.csv"]),
    ("soi.mf4", ["export", "{w}/soi_out", "{w}/soi.mf4"]),
    ("from_csv", ["convert", "{w}/soi.csv", "{w}/from_csv"]),
    ("from_mf4", ["convert", "{w}/soi.mf4", "{w}/from_mf4"]),
    ("csv_out", ["replay", "{w}/soi.csv", "{w}/csv_out", "--json"]),
    ("fleet_in", ["synth", "{w}/fleet_in", "--scenario", "soi-steps", "--duration", "30",
                  "--fleet", "4", "--benches", "2", "--seed", "4"]),
    ("fleet_out", ["fleet", "{w}/fleet_in", "{w}/fleet_out", "--workers", "1",
                   "--keep-outputs", "--identify", "--tune", "--json"]),
    ("fleet_map", ["fleet", "{w}/fleet_in", "{w}/fleet_map", "--workers", "1", "--drift-map",
                   "--json"]),
]

#: JSON keys that name the run rather than what it computed.
RUN_KEYS = frozenset({"elapsed_s", "versions", "inputs", "out", "path", "output", "root",
                      "started", "finished", "host", "python", "workers"})


def run_all(src: Path, work: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(src), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    work.mkdir(parents=True)
    for name, args in COMMANDS:
        argv = [a.replace("{w}", str(work)) for a in args]
        done = subprocess.run([sys.executable, "-m", "drift_observer.cli", *argv], env=env,
                              capture_output=True, text=True, cwd=work, check=False)
        if name.endswith(".json"):
            (work / name).write_text(done.stdout)
        elif "--json" in argv:
            (work / f"{name}.stdout.json").write_text(done.stdout)
        (work / f"{name}.rc").write_text(f"{done.returncode}\n{done.stderr}")


def _topic(name: str, qualified: bool) -> str:
    return name.lstrip("/") if qualified else name


def bag_messages(bag: Path, qualified: bool) -> dict[str, list[tuple[int, int, bytes]]]:
    out: dict[str, list[tuple[int, int, bytes]]] = {}
    files = sorted(bag.glob("*.mcap")) if bag.is_dir() else [bag]
    for f in files:
        with f.open("rb") as stream:
            for _schema, channel, msg in make_reader(stream).iter_messages(log_time_order=False):
                out.setdefault(_topic(channel.topic, qualified), []).append(
                    (msg.log_time, msg.publish_time, bytes(msg.data)))
    return {k: sorted(v) for k, v in out.items()}


def bag_metadata(bag: Path, qualified: bool) -> Any:
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    topics = {_topic(t["topic_metadata"]["name"], qualified): (t["topic_metadata"]["type"],
                                                               t["message_count"])
              for t in meta["topics_with_message_count"]}
    # a recording converted on the fly names its scratch copy: a fresh temporary folder
    custom = re.sub(r"/drift_observer_[A-Za-z0-9_]+/", "/TMP/", str(meta.get("custom_data")))
    if qualified:
        custom = re.sub(r'(["\' ])/(nox|engine)/', r"\1\2/", custom)
    return {"topics": topics, "count": meta["message_count"], "custom_data": custom,
            "duration": meta["duration"], "start": meta["starting_time"]}


def _text(path: Path, qualified: bool) -> str:
    """A text output, its topic names without the leading ``/`` when ``qualified``."""
    text = path.read_text()
    return re.sub(r"(?<![\w/])/(nox|engine)/", r"\1/", text) if qualified else text


def _strip(doc: Any) -> Any:
    if isinstance(doc, dict):
        return {k: _strip(v) for k, v in doc.items() if k not in RUN_KEYS}
    if isinstance(doc, list):
        return [_strip(v) for v in doc]
    return doc


def compare(before: Path, after: Path, qualified: bool) -> list[str]:
    diffs: list[str] = []
    names = sorted({p.relative_to(before) for p in before.rglob("*")}
                   | {p.relative_to(after) for p in after.rglob("*")})
    for rel in names:
        b, a = before / rel, after / rel
        if (b / "metadata.yaml").is_file() or (a / "metadata.yaml").is_file():
            if not (b.is_dir() and a.is_dir()):
                diffs.append(f"{rel}: a bag on one side only")
            elif bag_metadata(b, qualified) != bag_metadata(a, qualified):
                diffs.append(f"{rel}: metadata.yaml differs")
            elif bag_messages(b, qualified) != bag_messages(a, qualified):
                diffs.append(f"{rel}: messages differ")
            continue
        if any(p.name == "metadata.yaml" or p.suffix == ".mcap" for p in (b, a)):
            continue  # compared with its bag
        if b.is_dir() or a.is_dir():
            continue
        if not (b.exists() and a.exists()):
            diffs.append(f"{rel}: on one side only")
        elif rel.suffix == ".json":
            try:
                same = (_strip(json.loads(_text(b, qualified)))
                        == _strip(json.loads(_text(a, qualified))))
            except ValueError:
                same = b.read_bytes() == a.read_bytes()
            if not same:
                diffs.append(f"{rel}: JSON differs")
        elif rel.suffix == ".rc" or rel.suffix == ".png":
            if rel.suffix == ".rc" and b.read_text().split("\n")[0] != a.read_text().split("\n")[0]:
                diffs.append(f"{rel}: exit status differs")
        elif rel.suffix == ".mf4":
            continue  # MDF4 files carry their creation time; their channels come back by convert
        elif rel.suffix == ".csv" and qualified:
            if _text(b, True) != _text(a, True):
                diffs.append(f"{rel}: text differs (beyond topic names)")
        elif b.read_bytes() != a.read_bytes():
            diffs.append(f"{rel}: bytes differ")
    return diffs


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("before", type=Path)
    parser.add_argument("after", type=Path)
    parser.add_argument("--work", type=Path, default=Path("compare_out"))
    parser.add_argument("--topics-qualified", action="store_true",
                        help="the change made bags' topic names fully qualified: compare "
                             "names without their leading /")
    args = parser.parse_args()
    shutil.rmtree(args.work, ignore_errors=True)
    for label, src in (("before", args.before), ("after", args.after)):
        # both in the same folder, so paths that land in an output are the same too
        run_all(src.resolve(), (args.work / "run").resolve())
        (args.work / "run").rename(args.work / label)
    diffs = compare(args.work / "before", args.work / "after", args.topics_qualified)
    files = sum(1 for _ in (args.work / "before").rglob("*") if _.is_file())
    for d in diffs:
        print(d)
    print(f"{len(COMMANDS)} commands, {files} files: "
          f"{'the same' if not diffs else f'{len(diffs)} differences'}")
    return 1 if diffs else 0


if __name__ == "__main__":
    sys.exit(main())
