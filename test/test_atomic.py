"""Atomic outputs under SIGTERM and SIGHUP: no hidden temporary is left, the exit is non-zero.

Each case runs a real process, waits until its temporary exists, sends the signal and checks
the directory afterwards. In-process tests check the handler rules (chaining to a Python
handler, ignored signals, nesting, restoring).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from _signals import as_from_a_terminal, as_under_nohup

from drift_observer.io.atomic import Terminated, atomic_file, termination_guard
from drift_observer.io.bags import BagWriter, read_series

ROOT = Path(__file__).resolve().parent.parent

BAG_SCRIPT = """
import sys, time
import numpy as np
from drift_observer.io.bags import BagWriter, Series
with BagWriter(sys.argv[1]) as w:
    t = 0
    while True:
        ts = np.arange(t, t + 50_000, dtype=np.int64)
        w.write({"nox/model": Series(ts, np.ones(ts.size))}, upto_ns=int(ts[-1]))
        t += 50_000
        print("ready", flush=True)
        time.sleep(0.01)
"""

FILE_SCRIPT = """
import sys, time
from drift_observer.io.atomic import atomic_file
with atomic_file(sys.argv[1]) as tmp:
    tmp.write_text("half")
    print("ready", flush=True)
    time.sleep(60)
"""


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _run_and_signal(args: list[str], sig: int, ready: object, cwd: Path,
                    preexec: Callable[[], None] = as_from_a_terminal,
                    ignored: tuple[int, ...] = ()) -> int:
    """Start ``args`` (as from a terminal, or with ``preexec``), wait until ``ready()`` is
    true (or the process prints 'ready'), send the ``ignored`` signals (the process must
    carry on), then ``sig``; return the exit status."""
    proc = subprocess.Popen(args, cwd=cwd, env=_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=preexec)
    try:
        if ready == "stdout":
            assert proc.stdout is not None
            line = proc.stdout.readline()
            assert line.strip() == "ready", proc.stderr.read() if proc.stderr else line
        else:
            deadline = time.monotonic() + 60
            while not ready():  # type: ignore[operator]
                assert proc.poll() is None, proc.communicate()
                assert time.monotonic() < deadline, "the command never started writing"
                time.sleep(0.02)
        for other in ignored:
            proc.send_signal(other)
            time.sleep(0.3)
            assert proc.poll() is None, f"{signal.Signals(other).name} was not ignored"
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert "Traceback" not in err, err
    return proc.returncode


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_bag_writer_cleans_up_on_sigterm_and_sighup(tmp_path: Path, sig: int) -> None:
    code = _run_and_signal([sys.executable, "-c", BAG_SCRIPT, "out"], sig, "stdout", tmp_path)
    assert code == 128 + sig
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_atomic_file_cleans_up_and_keeps_the_old_file(tmp_path: Path, sig: int) -> None:
    (tmp_path / "out.yaml").write_text("old")
    code = _run_and_signal([sys.executable, "-c", FILE_SCRIPT, "out.yaml"], sig, "stdout",
                           tmp_path)
    assert code == 128 + sig
    assert [p.name for p in tmp_path.iterdir()] == ["out.yaml"]
    assert (tmp_path / "out.yaml").read_text() == "old"


def test_synth_command_cleans_up_on_sigterm(tmp_path: Path) -> None:
    """The CLI end to end: ``drift-observer synth`` with a long duration, killed mid-write."""

    def writing() -> bool:
        return any(p.name.startswith(".long.") for p in tmp_path.iterdir())

    args = [sys.executable, "-m", "drift_observer.cli", "synth", "long", "--scenario", "eudc",
            "--duration", "200000"]
    code = _run_and_signal(args, signal.SIGTERM, writing, tmp_path)
    assert code == 128 + signal.SIGTERM
    assert list(tmp_path.iterdir()) == []


def test_under_nohup_sighup_is_ignored_and_sigterm_still_cleans_up(tmp_path: Path) -> None:
    """``nohup drift-observer synth ... &``: SIGHUP and SIGINT inherited as ignored stay
    ignored (what nohup and a background job ask for), SIGTERM still stops the command
    cleanly: exit 143, no temporary left."""

    def writing() -> bool:
        return any(p.name.startswith(".long.") for p in tmp_path.iterdir())

    args = [sys.executable, "-m", "drift_observer.cli", "synth", "long", "--scenario", "eudc",
            "--duration", "200000"]
    code = _run_and_signal(args, signal.SIGTERM, writing, tmp_path, preexec=as_under_nohup,
                           ignored=(signal.SIGHUP, signal.SIGINT))
    assert code == 128 + signal.SIGTERM
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------- handler rules


@pytest.fixture
def default_signals() -> Iterator[None]:
    """SIGTERM and SIGHUP at their default, as from a terminal (under ``nohup`` the suite
    inherits SIGHUP ignored); the previous dispositions are restored after the test."""
    old = {sig: signal.signal(sig, signal.SIG_DFL) for sig in (signal.SIGTERM, signal.SIGHUP)}
    try:
        yield
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)


@pytest.mark.usefixtures("default_signals")
def test_guard_raises_terminated_and_restores_the_default() -> None:
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL
    with pytest.raises(Terminated) as info, termination_guard():
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(1)  # the handler runs at the next bytecode; never reached
    assert info.value.code == 128 + signal.SIGTERM and info.value.signum == signal.SIGTERM
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL
    assert signal.getsignal(signal.SIGHUP) == signal.SIG_DFL


def test_guard_leaves_python_handlers_and_ignored_signals_alone(tmp_path: Path) -> None:
    seen: list[int] = []

    def mine(signum: int, frame: object) -> None:
        seen.append(signum)

    old_term = signal.signal(signal.SIGTERM, mine)
    old_hup = signal.signal(signal.SIGHUP, signal.SIG_IGN)
    try:
        with atomic_file(tmp_path / "f") as tmp:
            tmp.write_text("x")
            os.kill(os.getpid(), signal.SIGTERM)  # goes to our handler: the write completes
            os.kill(os.getpid(), signal.SIGHUP)  # stays ignored
            time.sleep(0.05)
        assert seen == [signal.SIGTERM]
        assert (tmp_path / "f").read_text() == "x"
        assert signal.getsignal(signal.SIGTERM) is mine
        assert signal.getsignal(signal.SIGHUP) == signal.SIG_IGN
    finally:
        signal.signal(signal.SIGTERM, old_term)
        signal.signal(signal.SIGHUP, old_hup)


def test_guards_nest_and_the_last_one_restores(tmp_path: Path) -> None:
    import numpy as np

    from drift_observer.io.bags import Series

    w = BagWriter(tmp_path / "b")
    with atomic_file(tmp_path / "f") as tmp:
        tmp.write_text("x")
    assert signal.getsignal(signal.SIGTERM) not in (signal.SIG_DFL, None)  # w still open
    w.write({"a": Series(np.array([1, 2]), np.array([1.0, 2.0]))})
    with pytest.raises(Terminated):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(1)
    w.abort()
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f"]
    with BagWriter(tmp_path / "c") as w2:
        w2.write({"a": Series(np.array([1, 2]), np.array([1.0, 2.0]))})
    assert read_series(tmp_path / "c", "a").t_ns.tolist() == [1, 2]
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL
