"""Runs many ``drift-observer`` command lines, each in its own process, from a warm parent.

Started as a subprocess by the hostile-input suite: the parent imports the package and the
command modules once (numpy, scipy, asammdf, matplotlib take seconds), then ``fork``s one
child per case. A child is a real process running exactly what the console script runs
(``sys.exit(cli.main(argv))``), with its own stdout/stderr files, default signal handlers
and an uncaught exception printed as a traceback by the interpreter's own hook, so its exit
code, its stderr and its peak RSS (``os.wait4``'s ``ru_maxrss``) are the truth for the
assertions. Two children run at a time (the machine has two cores).

Input (stdin): a JSON list of ``{"argv": [...], "cwd": str, "out": str, "err": str,
"timeout": s}``. Output (stdout): one JSON list of ``{"rc", "wall_s", "maxrss_kb",
"timed_out"}`` in the same order.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import os
import signal
import sys
import time
import traceback
from typing import Any

WARM = ("drift_observer.cli", "drift_observer.tools.replay", "drift_observer.tools.identify",
        "drift_observer.tools.tune", "drift_observer.tools.export",
        "drift_observer.tools.convert", "drift_observer.tools.plot")


def _child(case: dict[str, Any]) -> None:
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGPIPE):
        signal.signal(sig, signal.SIG_DFL if sig != signal.SIGINT else signal.default_int_handler)
    limit = int(os.environ.get("HOSTILE_ADDRESS_SPACE", "0"))
    if limit:  # a runaway child gets MemoryError, not the machine's memory
        import resource

        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    os.chdir(case["cwd"])
    out = os.open(case["out"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    err = os.open(case["err"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    nul = os.open(os.devnull, os.O_RDONLY)
    os.dup2(nul, 0)
    os.dup2(out, 1)
    os.dup2(err, 2)
    sys.argv = ["drift-observer", *case["argv"]]
    from drift_observer import cli

    try:
        code: Any = cli.main(case["argv"])
    except SystemExit as exc:
        code = exc.code
    except BaseException:
        sys.excepthook(*sys.exc_info())
        code = 1
    try:
        sys.stdout.flush()
        sys.stderr.flush()
    except Exception:
        traceback.print_exc()
    if code is None:
        code = 0
    elif not isinstance(code, int):
        print(code, file=sys.stderr)
        code = 1
    os._exit(code)


def main() -> int:
    cases: list[dict[str, Any]] = json.load(sys.stdin)
    for mod in WARM:
        with contextlib.suppress(Exception):  # the child imports it again and shows it
            importlib.import_module(mod)
    with contextlib.suppress(Exception):  # what plot imports when it runs (seconds)
        import matplotlib

        matplotlib.use("Agg", force=True)
        importlib.import_module("matplotlib.pyplot")
        importlib.import_module("asammdf")
    parallel = int(os.environ.get("HOSTILE_PARALLEL", "2"))
    results: list[dict[str, Any] | None] = [None] * len(cases)
    running: dict[int, tuple[int, float]] = {}
    todo = list(range(len(cases)))
    while todo or running:
        while todo and len(running) < parallel:
            i = todo.pop(0)
            pid = os.fork()
            if pid == 0:
                try:
                    _child(cases[i])
                finally:
                    os._exit(99)
            running[pid] = (i, time.monotonic())
        now = time.monotonic()
        for pid, (i, t0) in list(running.items()):
            if now - t0 > cases[i]["timeout"] and results[i] is None:
                results[i] = {"timed_out": True}
                os.kill(pid, signal.SIGKILL)
        pid, status, usage = os.wait4(-1, os.WNOHANG)
        if pid == 0:
            time.sleep(0.02)
            continue
        i, t0 = running.pop(pid)
        prior = results[i] or {}
        results[i] = {
            "rc": os.waitstatus_to_exitcode(status),
            "wall_s": time.monotonic() - t0,
            "maxrss_kb": usage.ru_maxrss,
            "timed_out": bool(prior.get("timed_out")),
        }
    json.dump(results, sys.stdout)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
