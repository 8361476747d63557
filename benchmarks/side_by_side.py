"""``make bench`` of two source trees in one run, line by line (issue "House II").

    python benchmarks/side_by_side.py BEFORE_SRC AFTER_SRC [--only bench_map.py ...]

Each ``bench_*.py`` of AFTER_SRC runs twice, interleaved: with BEFORE_SRC's package and its
own copy of the script (when it has one), then with AFTER_SRC's, both with this interpreter,
so the machine's state is shared by both sides. Every output line is printed as
``before | after`` where the two differ only in their numbers, and the ratio after/before of
each number, so a slower path stands out. Lines that differ in text are printed one after the
other.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
from pathlib import Path

NUMBER = re.compile(r"-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")


def run(src: Path, script: Path) -> list[str]:
    env = {**os.environ, "PYTHONPATH": str(src), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    done = subprocess.run([sys.executable, str(script)], env=env, capture_output=True,
                          text=True, cwd=src, check=False)
    lines = done.stdout.splitlines()
    if done.returncode:
        lines.append(f"(exit {done.returncode}) {done.stderr.strip().splitlines()[-1:]}")
    return lines


def pair(before: str, after: str) -> str:
    if NUMBER.sub("#", before) != NUMBER.sub("#", after):
        return f"  before: {before}\n  after:  {after}"
    ratios = []
    for b, a in zip(NUMBER.findall(before), NUMBER.findall(after)):
        fb, fa = float(b), float(a)
        if fb != fa and fb != 0:
            ratios.append(f"{fa / fb:.2f}")
    tail = f"   [after/before: {', '.join(ratios)}]" if ratios else ""
    return f"  {after}{tail}" if before == after else f"  {before}  |  {after}{tail}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("before", type=Path)
    parser.add_argument("after", type=Path)
    parser.add_argument("--only", nargs="*", default=None, help="bench_*.py names to run")
    args = parser.parse_args()
    before, after = args.before.resolve(), args.after.resolve()
    scripts = sorted((after / "benchmarks").glob("bench_*.py"))
    if args.only:
        scripts = [s for s in scripts if s.name in args.only]
    for script in scripts:
        print(f"\n== {script.name} ==", flush=True)
        own = before / "benchmarks" / script.name
        b_lines = run(before, own if own.is_file() else script)
        a_lines = run(after, script)
        for i in range(max(len(b_lines), len(a_lines))):
            b = b_lines[i] if i < len(b_lines) else ""
            a = a_lines[i] if i < len(a_lines) else ""
            print(pair(b, a), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
