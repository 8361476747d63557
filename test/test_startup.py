"""Start-up: what importing the command line and each command loads (issue 16 item 10).

Behavioural checks (which modules a fresh interpreter holds after an import), not timings:
the timings are shown side by side against 0.1.0 by ``benchmarks/bench_startup.py``.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.signal import lfilter as scipy_lfilter

from drift_observer.cli import COMMANDS
from drift_observer.core._iir import lfilter

HEAVY = ("scipy", "matplotlib", "asammdf", "rclpy", "mcap", "rosbags", "numpy", "yaml")


def _loaded(code: str) -> set[str]:
    """Top-level packages a fresh interpreter has loaded after running ``code``."""
    script = f"{code}\nimport json, sys\nprint(json.dumps(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         check=True, timeout=120)
    mods = json.loads(out.stdout.splitlines()[-1])
    return {m.split(".")[0] for m in mods}


def test_cli_loads_nothing_heavy() -> None:
    loaded = _loaded("import drift_observer.cli")
    assert not loaded & set(HEAVY), loaded & set(HEAVY)


def test_help_loads_nothing_heavy() -> None:
    code = ("import contextlib, io\nfrom drift_observer.cli import main\n"
            "with contextlib.redirect_stdout(io.StringIO()):\n    main(['--help'])")
    loaded = _loaded(code)
    assert not loaded & set(HEAVY), loaded & set(HEAVY)


#: What each command's module may load at import; scipy, matplotlib and asammdf come only
#: when a command uses them (a fit, a figure, an MDF file), never at import.
NEVER_AT_IMPORT = {"scipy", "matplotlib", "asammdf"}


@pytest.mark.parametrize("command", [c for c, (m, _) in COMMANDS.items()
                                     if m.startswith("drift_observer.tools.")])
def test_tool_import_loads_no_scipy_matplotlib_asammdf(command: str) -> None:
    loaded = _loaded(f"import {COMMANDS[command][0]}")
    assert not loaded & NEVER_AT_IMPORT, (command, loaded & NEVER_AT_IMPORT)
    assert "rclpy" not in loaded


def test_node_module_loads_no_scipy() -> None:
    pytest.importorskip("rclpy")
    loaded = _loaded("import drift_observer.ros.node")
    assert not loaded & NEVER_AT_IMPORT, loaded & NEVER_AT_IMPORT


@pytest.mark.parametrize("n", [0, 1, 7, 32, 33, 100, 1000, 54321])
@pytest.mark.parametrize("c", [0.0, 0.3, 0.9, 0.999, 0.999999, -0.8])
def test_first_order_lfilter_is_scipys(n: int, c: float) -> None:
    rng = np.random.default_rng(n)
    x = rng.normal(size=n) * 50.0 + 10.0
    ref = scipy_lfilter([1.0 - c], [1.0, -c], x)
    got = lfilter([1.0 - c], [1.0, -c], x)
    np.testing.assert_allclose(got, ref, rtol=1e-11, atol=1e-9)
    if n:
        ref_y, ref_z = scipy_lfilter([0.2], [1.0, -c], x, zi=[c * 4.0])
        got_y, got_z = lfilter([0.2], [1.0, -c], x, zi=[c * 4.0])
        np.testing.assert_allclose(got_y, ref_y, rtol=1e-11, atol=1e-9)
        np.testing.assert_allclose(got_z, ref_z, rtol=1e-11, atol=1e-9)


def test_first_order_lfilter_matches_the_loop_and_scipy_beyond_its_fast_path() -> None:
    x = np.array([1.0, 2.0, np.nan, 4.0] * 20)
    # A NaN goes to scipy (a block product would smear it backwards): same as scipy.
    np.testing.assert_array_equal(np.isnan(lfilter([0.5], [1.0, -0.5], x)),
                                  np.isnan(scipy_lfilter([0.5], [1.0, -0.5], x)))
    # |c| >= 1 and higher orders: scipy's result.
    y = np.arange(50.0)
    np.testing.assert_allclose(lfilter([1.0], [1.0, -1.0], y), np.cumsum(y))
    np.testing.assert_allclose(lfilter([1.0, 0.5], [1.0, -0.2], y),
                               scipy_lfilter([1.0, 0.5], [1.0, -0.2], y))
    # The recursion itself, by a plain loop.
    acc, loop = 0.0, []
    for v in y:
        acc = 0.7 * acc + 0.3 * v
        loop.append(acc)
    np.testing.assert_allclose(lfilter([0.3], [1.0, -0.7], y), loop, rtol=1e-13)


def test_reading_an_mcap_bag_loads_no_rosbags_reader(tmp_path: Path) -> None:
    """rosbags' Reader (0.1 s to import) comes only for a SQLite3 bag; its errors are still
    one-line BagErrors (the lazily bound ReaderError)."""
    from drift_observer.cli import main

    bag = tmp_path / "b"
    assert main(["synth", str(bag), "--scenario", "soi-steps", "--duration", "5"]) == 0
    loaded = _loaded_modules(f"from drift_observer.io.bags import read_series\n"
                             f"read_series({str(bag)!r}, 'nox/model')")
    assert "drift_observer.io.bags" in loaded
    assert "rosbags.rosbag2.reader" not in loaded
    from rosbags.rosbag2 import Writer
    from rosbags.rosbag2.enums import StoragePlugin
    from rosbags.typesys import Stores, get_typestore

    from drift_observer.io.bags import BagError, open_bag

    db = tmp_path / "db"
    with Writer(db, version=9, storage_plugin=StoragePlugin.SQLITE3) as w:
        conn = w.add_connection("nox/model", "std_msgs/msg/Float64",
                                typestore=get_typestore(Stores.ROS2_JAZZY))
        w.write(conn, 1, b"\x00\x01\x00\x00" + b"\x00" * 8)
    (f,) = list(db.glob("*.db3"))
    f.write_bytes(b"this is not sqlite" * 10)
    with pytest.raises(BagError, match=f"{db}: cannot read bag"):
        open_bag(db)


def _loaded_modules(code: str) -> set[str]:
    script = f"{code}\nimport json, sys\nprint(json.dumps(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         check=True, timeout=120)
    return set(json.loads(out.stdout.splitlines()[-1]))
