"""The ``drift-observer`` dispatcher: Ctrl-C at any moment is exit 130 without a traceback."""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from _signals import as_from_a_terminal

#: A child that calls cli.main with one step (importing the command module, or parsing the
#: arguments) made slow, and says when it is in it: SIGINT then lands exactly there.
CHILD = textwrap.dedent("""
    import argparse, importlib, sys, time
    import drift_observer.cli as cli

    def announce_and_wait(*args, **kwargs):
        print("ready", flush=True)
        time.sleep(30)
        raise AssertionError("no SIGINT arrived")

    if sys.argv[1] == "import":
        importlib.import_module = announce_and_wait
    else:
        argparse.ArgumentParser.parse_args = announce_and_wait
    sys.exit(cli.main(["replay", "in", "out"]))
""")


@pytest.mark.parametrize("stage", ["import", "parse"])
def test_sigint_while_the_command_starts_is_exit_130(stage: str) -> None:
    """(Was: the command module was imported, and the arguments parsed, outside main's
    handler: a KeyboardInterrupt traceback in the first 0.2 s of any command.)"""
    proc = subprocess.Popen([sys.executable, "-c", CHILD, stage], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=as_from_a_terminal)
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline() == "ready\n"
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130
    assert err == ""


def test_sigint_right_after_start_is_exit_130(tmp_path: Path) -> None:
    """The real thing: SIGINT shortly after `drift-observer replay` starts (while it imports
    numpy/scipy, or opens the input)."""
    from drift_observer.tools.synth import Scenario, write_scenario_bag

    bag = tmp_path / "bench"
    write_scenario_bag(bag, Scenario(duration=600.0, seed=0))
    proc = subprocess.Popen([sys.executable, "-m", "drift_observer.cli", "replay", str(bag),
                             str(tmp_path / "out")], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=as_from_a_terminal)
    time.sleep(0.3)  # the stimulus only: the interpreter is up, the command starting
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    if "Fatal Python error: init_import_site" in err:
        # On a loaded machine the interpreter itself may not be up after 0.3 s: the signal
        # then lands in CPython's start-up (site import), before any of our code runs.
        assert proc.returncode != 0
        return
    assert "Traceback" not in err and "KeyboardInterrupt" not in err
    # 130: interrupted (the usual case); 0: it had finished already; -SIGINT: the signal
    # came while the interpreter was starting or shutting down (its default action).
    assert proc.returncode in (130, 0, -signal.SIGINT)
    left = sorted(p.name for p in tmp_path.iterdir())
    assert left in (["bench"], ["bench", "out"])  # no temporary left behind
    if proc.returncode == 130:
        assert left == ["bench"]  # interrupted: nothing written


def test_unknown_command_and_usage() -> None:
    from drift_observer.cli import COMMANDS, main

    assert main([]) == 2 and main(["--help"]) == 0
    assert main(["frobnicate"]) == 2
    assert set(COMMANDS) >= {"replay", "identify", "tune", "plot"}


def test_version_is_the_package_s(capsys: pytest.CaptureFixture[str]) -> None:
    import drift_observer
    from drift_observer.cli import main

    assert main(["--version"]) == 0
    assert capsys.readouterr().out == f"drift-observer {drift_observer.__version__}\n"


def test_a_closed_stdout_pipe_ends_quietly(tmp_path: Path) -> None:
    """`drift-observer ... | head`: the reader goes away; no error line, no "Exception
    ignored" at exit (was: "error: [Errno 32] Broken pipe")."""
    proc = subprocess.Popen([sys.executable, "-m", "drift_observer.cli", "--help"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert proc.stdout is not None and proc.stderr is not None
    proc.stdout.close()  # before the child writes
    err = proc.stderr.read()
    proc.wait(timeout=60)
    assert err == b""
    assert proc.returncode in (0, 141)
