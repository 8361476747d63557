"""``drift-observer play``: a bag into the ROS graph (loopback DDS) with recorded timing and
/clock; clean Ctrl-C."""

from __future__ import annotations

import signal
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from drift_observer.core.topics import same_topic
from drift_observer.io.bags import open_bag
from drift_observer.tools.synth import Scenario, write_scenario_bag

pytest.importorskip("rclpy")
import contextlib
import itertools

from _ros_probe import recorder
from _signals import as_from_a_terminal

pytestmark = pytest.mark.ros
CLI = [sys.executable, "-m", "drift_observer.cli"]


def test_play_with_clock(tmp_path: Path, ros_env: dict[str, str]) -> None:
    bag = tmp_path / "b"
    write_scenario_bag(bag, Scenario(duration=4.0, model_rate=50.0, engine_rate=5.0,
                                     warmup=1.0, seed=3))
    with open_bag(bag) as b:
        topics = b.float64_topics()
        series = {t: b.series(t) for t in topics}
        start, end = b.start_ns, b.end_ns
    with recorder(topics) as rec:
        proc = subprocess.Popen([*CLI, "play", str(bag), "--rate", "2", "--clock",
                                 "--wait-subscribers", "1", "--delay", "0.5"],
                                env=ros_env, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        try:
            rec.spin_until(lambda: proc.poll() is not None, timeout=30.0)
            total = sum(s.t_ns.size for s in series.values())
            rec.spin_until(lambda: len(rec.messages) >= total, timeout=5.0)
        finally:
            if proc.poll() is None:
                proc.kill()
            _, err = proc.communicate(timeout=10)
        assert proc.returncode == 0, err
        assert "Traceback" not in err and "gave up waiting" not in err  # it subscribed
        # Every message arrives (reliable, loopback), in order, with its value.
        for t in topics:
            np.testing.assert_array_equal(rec.values(t), series[t].values)
        clock = np.array([c for c, _ in rec.clock])
        wall = np.array([w for _, w in rec.clock])
        assert np.all(np.diff(clock) >= 0)  # never goes back
        assert clock[0] == start and clock[-1] == end
        all_t = np.unique(np.concatenate([s.t_ns for s in series.values()]))
        assert np.isin(all_t, clock).all()  # the clock is set to each message's time
        # Timing, judged by robust statistics (a loaded 2-core machine may stall the player or
        # the recorder now and then, which a max or a least-squares fit would pick up). The
        # player never runs faster than --rate 2, whatever the machine: the median of the
        # rates over 0.25 s windows, and the whole span (4 s of bag in no less than ~2 s).
        playing = (clock > start) & (clock < end)
        w, c = wall[playing], clock[playing] / 1e9
        edges = np.searchsorted(w, np.arange(w[0], w[-1], 0.25))
        rates = [(c[j] - c[i]) / (w[j] - w[i]) for i, j in itertools.pairwise(edges)
                 if j > i and w[j] > w[i]]
        assert len(rates) >= 5
        assert np.median(rates) < 2.0 * 1.25
        mw = [m[2] for m in rec.messages if same_topic(m[0], "nox/model")]
        assert (mw[-1] - mw[0]) > (end - start) / 1e9 / 2.0 / 1.25
        if "warning: --rate" in err:
            return  # a saturated machine held it below --rate, and play said so (its test)
        # Not held back: the clock is updated about every 10 ms wall while playing (model
        # messages every 20 ms of bag at rate 2, and --clock-rate 100 between them), and the
        # bag's time runs at --rate 2 (rate 1 or 4 would be far outside these bounds).
        gaps = np.diff(wall[playing])
        assert gaps.size > 100
        assert np.median(gaps) < 0.02
        assert np.quantile(gaps, 0.9) < 0.05
        assert np.median(rates) == pytest.approx(2.0, rel=0.25)
        assert (mw[-1] - mw[0]) == pytest.approx((end - start) / 1e9 / 2.0, rel=0.25)


@contextlib.contextmanager
def _playing(tmp_path: Path, env: dict[str, str],
             preexec: Callable[[], None]) -> Iterator[subprocess.Popen[str]]:
    """``play --clock`` of a 60 s bag, started with ``preexec`` and 2.5 s into playing; killed
    on the way out if the test left it running."""
    bag = tmp_path / "b.mcap"
    write_scenario_bag(bag, Scenario(duration=60.0, seed=1))
    proc = subprocess.Popen([*CLI, "play", str(bag), "--clock"], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=preexec)
    try:
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=2.5)
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)


def test_ctrl_c_stops_cleanly(tmp_path: Path, ros_env: dict[str, str]) -> None:
    with _playing(tmp_path, ros_env, as_from_a_terminal) as proc:
        assert proc.poll() is None  # still playing
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=10)
    assert proc.returncode in (0, 130)
    assert "Traceback" not in err and "published" in err


def test_play_bad_input(tmp_path: Path, ros_env: dict[str, str]) -> None:
    proc = subprocess.run([*CLI, "play", str(tmp_path / "none")], env=ros_env,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode != 0
    assert proc.stderr.strip().count("\n") == 0 and "no such file" in proc.stderr


def test_wait_subscribers_gives_up_with_a_warning(tmp_path: Path,
                                                  ros_env: dict[str, str]) -> None:
    """Nobody subscribes: after --wait-timeout the player says so on stderr and plays."""
    bag = tmp_path / "b"
    write_scenario_bag(bag, Scenario(duration=0.5, warmup=0.0, seed=2))
    proc = subprocess.run([*CLI, "play", str(bag), "--topics", "nox/model", "nox/sensor",
                           "--wait-subscribers", "2", "--wait-timeout", "0.5", "--rate", "4"],
                          env=ros_env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert lines[0] == ("drift-observer play: warning: gave up waiting after 0.5 s for 2 "
                        "subscriber(s) on: nox/model (0), nox/sensor (0); playing anyway")
    assert lines[-1].startswith("published 57 messages on 2 topics")
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize(("args", "reason"), [
    (["--rate", "1e-300"], "--rate must be in [1e-06, 1e+09], got 1e-300"),  # was a traceback
    (["--rate", "inf"], "--rate must be in"),
    (["--rate", "nan"], "--rate must be in"),
    (["--clock-rate", "1e-300"], "--clock-rate must be in"),
    (["--clock", "--topics", "a"], "cannot be published on /clock (its seconds are int32)"),
])
def test_hostile_arguments_are_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], reason: str
) -> None:
    """Checked before rclpy is even imported: cli.main prints one line, exits non-zero."""
    from drift_observer.cli import main
    from drift_observer.io.bags import BagWriter, Series

    with BagWriter(tmp_path / "far.mcap") as w:  # log times past 2038 (int32 seconds)
        w.write({"a": Series(np.array([2**31 * 10**9, 2**31 * 10**9 + 5]), np.ones(2))})
    code = main(["play", str(tmp_path / "far.mcap"), *args])
    err = capsys.readouterr().err
    assert code != 0
    assert err.count("\n") == 1 and reason in err, err


def test_sigint_stops_play_even_if_inherited_as_ignored(tmp_path: Path,
                                                        ros_env: dict[str, str]) -> None:
    """Issue 15 item 10: started from a script in the background (or under nohup), play
    inherits SIGINT ignored; ros2 launch still stops its processes with SIGINT, so play
    installs its handler regardless (SIGHUP stays ignored)."""
    from _signals import as_under_nohup

    with _playing(tmp_path, ros_env, as_under_nohup) as proc:
        proc.send_signal(signal.SIGHUP)
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=0.5)
        assert proc.poll() is None  # still playing: SIGHUP ignored
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    assert "Traceback" not in err and "published" in err


def test_a_bag_corrupt_half_way_fails_before_rclpy(tmp_path: Path,
                                                   ros_env: dict[str, str]) -> None:
    """play reads the bag through before it starts rclpy: a chunk corrupt half-way (the
    start and the summary intact) is one line naming the bag, exit 1, nothing joined the
    graph (rclpy never imported), the bag unchanged."""
    import struct

    from mcap.writer import CompressionType, Writer

    bag = tmp_path / "late.mcap"
    with bag.open("wb") as f:
        w = Writer(f, compression=CompressionType.NONE, chunk_size=64 * 1024)
        w.start(profile="ros2", library="test")
        sid = w.register_schema("std_msgs/msg/Float64", "ros2msg", b"float64 data\n")
        cid = w.register_channel("nox/model", "cdr", sid)
        for i in range(40_000):
            t = 1_700_000_000 * 10**9 + i * 10_000_000
            w.add_message(cid, log_time=t, publish_time=t,
                          data=b"\x00\x01\x00\x00" + struct.pack("<d", 300.0 + i % 7))
        w.finish()
    data = bytearray(bag.read_bytes())
    at = int(len(data) * 0.6)  # a chunk's records, whatever lies there, over 16 KiB
    data[at:at + 16384] = np.random.default_rng(0).integers(0, 256, 16384, np.uint8).tobytes()
    bag.write_bytes(bytes(data))
    before = bag.read_bytes()
    code = ("import sys; from drift_observer import cli; rc = cli.main(sys.argv[1:]); "
            "print('rclpy' in sys.modules); sys.exit(rc)")
    proc = subprocess.run([sys.executable, "-c", code, "play", str(bag), "--rate", "1e6"],
                          env=ros_env, capture_output=True, text=True, timeout=60)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 1, proc.stderr
    assert len(lines) == 1 and str(bag) in lines[0] and "corrupt" in lines[0], proc.stderr
    assert proc.stdout.strip() == "False", "rclpy was imported before the bag was refused"
    assert bag.read_bytes() == before


def test_a_rate_the_machine_cannot_reach_is_one_warning(tmp_path: Path,
                                                        ros_env: dict[str, str]) -> None:
    """``--rate 1e6`` of a 10 min bag (40 000 messages) cannot be published in 0.6 ms: one
    warning naming --rate, the rate achieved and what to do. ``--rate 1`` of a 4 s bag is
    kept up with, even on a loaded machine: no warning. No timing is asserted."""
    long_bag, short_bag = tmp_path / "long.mcap", tmp_path / "short.mcap"
    write_scenario_bag(long_bag, Scenario(duration=600.0, model_rate=50.0, engine_rate=1.0,
                                          warmup=0.0, seed=3))
    write_scenario_bag(short_bag, Scenario(duration=4.0, model_rate=20.0, engine_rate=1.0,
                                           warmup=0.0, seed=3))
    fast = subprocess.run([*CLI, "play", str(long_bag), "--rate", "1e6",
                           "--topics", "nox/model", "nox/sensor"],
                          env=ros_env, capture_output=True, text=True, timeout=300)
    assert fast.returncode == 0, fast.stderr
    warns = [line for line in fast.stderr.splitlines() if "warning" in line]
    assert len(warns) == 1, fast.stderr
    assert warns[0].startswith("drift-observer play: warning: --rate 1e+06 asked, ")
    assert "achieved" in warns[0] and "--rate" in warns[0] and "replay" in warns[0]
    achieved = float(warns[0].split("asked, ")[1].split()[0])
    assert 0 < achieved < 0.8e6
    slow = subprocess.run([*CLI, "play", str(short_bag), "--rate", "1",
                           "--topics", "nox/model", "nox/sensor"],
                          env=ros_env, capture_output=True, text=True, timeout=120)
    assert slow.returncode == 0, slow.stderr
    assert "warning" not in slow.stderr and "published" in slow.stderr, slow.stderr


def test_a_clock_subscriber_alone_does_not_end_the_wait(tmp_path: Path,
                                                        ros_env: dict[str, str]) -> None:
    """``record --use-sim-time`` started before the node subscribes to /clock only: play must
    still wait for the node's inputs, matched later on a busy machine (here 2.5 s, more than
    the 1 s after which topics nobody subscribes to are left out). It left them out and
    started without the node (the demo's live part failed so, CI running beside it)."""
    bag = tmp_path / "b"
    write_scenario_bag(bag, Scenario(duration=3.0, warmup=0.0, seed=2))
    with open_bag(bag) as b:
        want = b.series("nox/model").t_ns.size
    with recorder([], clock=True) as clock_only:
        proc = subprocess.Popen([*CLI, "play", str(bag), "--clock", "--rate", "2",
                                 "--topics", "nox/model", "nox/sensor",
                                 "--wait-subscribers", "1", "--wait-timeout", "30"],
                                env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)
        try:
            clock_only.spin_until(lambda: proc.poll() is not None, timeout=2.5)
            assert proc.poll() is None  # still waiting
            with recorder(["nox/model", "nox/sensor"], clock=False) as late:
                late.spin_until(lambda: proc.poll() is not None, timeout=40.0)
                late.spin_until(lambda: len(late.values("nox/model")) >= want, timeout=5.0)
                got = len(late.values("nox/model"))
        finally:
            if proc.poll() is None:
                proc.kill()
            _, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    assert "not waiting" not in err and "gave up" not in err, err
    assert got == want  # the late subscriber has the bag from its start
