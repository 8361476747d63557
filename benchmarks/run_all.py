"""Run every benchmark script in this folder, one after the other (``make bench``)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

#: Scripts run besides ``bench_*.py``, with their arguments (each skips itself without data).
EXTRA = (("real_trace.py", "--quick"),)


def main() -> int:
    here = Path(__file__).resolve().parent
    failed = 0
    runs: list[tuple[Path, tuple[str, ...]]] = [
        (script, ()) for script in sorted(here.glob("bench_*.py"))
    ]
    runs += [(here / name, (arg,)) for name, arg in EXTRA]
    for script, args in runs:
        print(f"\n== {' '.join((script.name, *args))} ==", flush=True)
        failed += subprocess.call([sys.executable, str(script), *args]) != 0
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
