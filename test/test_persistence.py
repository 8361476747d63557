"""State-file checkpoints: atomic writes, restore, corrupt files kept aside (ROS-free)."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import pytest

from drift_observer.io import persistence
from drift_observer.io.persistence import (
    FORMAT,
    MAX_STATE_BYTES,
    StateFileBusy,
    StateStore,
    load_state,
    save_state,
)


def test_roundtrip(tmp_path: Path) -> None:
    f = tmp_path / "theta.json"
    save_state(f, 12.5, {"a": 0.9})
    doc = json.loads(f.read_text())
    assert doc["format"] == FORMAT and doc["drift"] == 12.5 and doc["a"] == 0.9
    r = load_state(f)
    assert r.status == "ok" and r.drift == 12.5 and r.saved_at
    assert [p.name for p in tmp_path.iterdir()] == ["theta.json"]  # no temp files left


def test_missing_is_normal(tmp_path: Path) -> None:
    r = load_state(tmp_path / "nope.json")
    assert r.status == "missing" and r.drift is None and r.moved_to is None


@pytest.mark.parametrize(
    "content",
    [b"", b"{not json", b"\xff\xfe", b'{"format": "other", "drift": 1}',
     b'{"format": "drift_observer.state/1", "drift": NaN}',
     b'{"format": "drift_observer.state/1", "drift": "3"}',
     b'{"format": "drift_observer.state/1"}', b"[1, 2]"],
)
def test_corrupt_file_is_kept_aside(tmp_path: Path, content: bytes) -> None:
    f = tmp_path / "theta.json"
    f.write_bytes(content)
    r = load_state(f)
    assert r.status == "corrupt" and r.drift is None and r.reason
    assert not f.exists()
    assert r.moved_to is not None and r.moved_to.exists()
    assert r.moved_to.name.startswith("theta.json.corrupt-")
    assert r.moved_to.read_bytes() == content
    # A second corrupt file in the same second gets its own name.
    f.write_bytes(content)
    r2 = load_state(f)
    assert r2.moved_to is not None and r2.moved_to != r.moved_to and r2.moved_to.exists()


def test_write_is_atomic_on_failure(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    f = tmp_path / "theta.json"
    save_state(f, 1.0)

    def boom(src: str, dst: str) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(persistence.os, "replace", boom)
    with pytest.raises(OSError):
        save_state(f, 2.0)
    monkeypatch.undo()
    assert load_state(f).drift == 1.0  # old checkpoint intact
    assert [p.name for p in tmp_path.iterdir()] == ["theta.json"]  # temp file removed


def test_fsyncs_file_and_directory(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    synced: list[str] = []
    real = os.fsync

    def spy(fd: int) -> None:
        synced.append(os.readlink(f"/proc/self/fd/{fd}"))
        real(fd)

    monkeypatch.setattr(persistence.os, "fsync", spy)
    save_state(tmp_path / "t.json", 3.0)
    assert any(s.endswith(".tmp") for s in synced)  # the data, before the rename
    assert str(tmp_path) in synced  # the directory, after it


def test_rejects_non_finite() -> None:
    with pytest.raises(ValueError):
        save_state("/nonexistent/x.json", math.nan)


def test_store_writes_only_changes(tmp_path: Path) -> None:
    f = tmp_path / "t.json"
    s = StateStore(f)
    assert s.enabled and s.load().status == "missing"
    assert s.save(1.0) and not s.save(1.0) and s.save(1.5)
    assert s.save(1.5, force=True)
    assert s.saves == 3 and load_state(f).drift == 1.5
    s2 = StateStore(f)
    with pytest.raises(StateFileBusy):  # s holds the file
        s2.load()
    s.close()
    assert s2.load().drift == 1.5 and not s2.save(1.5)  # restored value is not rewritten
    assert not s2.save(math.nan)
    s2.close()


def test_store_disabled_and_failures(tmp_path: Path) -> None:
    off = StateStore("")
    assert not off.enabled and off.load().status == "missing" and not off.save(1.0)
    bad = StateStore(tmp_path / "missing-dir" / "t.json")
    assert not bad.save(1.0)
    assert bad.failures == 1 and "cannot write" in bad.last_error
    bad.set_path(tmp_path / "t.json")
    assert bad.save(1.0) and bad.last_error == ""


def test_written_files_get_the_usual_permissions(tmp_path: Path) -> None:
    from drift_observer.io.atomic import atomic_file

    target = tmp_path / "f.txt"
    with atomic_file(target) as tmp:
        tmp.write_text("x")
    mask = os.umask(0)
    os.umask(mask)
    assert target.stat().st_mode & 0o777 == 0o666 & ~mask


@pytest.mark.parametrize("kind", ["fifo", "dev_zero", "directory"])
def test_only_a_regular_file_is_read(tmp_path: Path, kind: str) -> None:
    """Issue 8.6: a FIFO used to hang the reader (deaf to signals), a symlink to /dev/zero
    to fill its memory. Neither is opened for a blocking read: "unusable", left alone."""
    f = tmp_path / "theta.json"
    if kind == "fifo":
        os.mkfifo(f)
        expected = f"{f} is a FIFO, not a regular file"
    elif kind == "dev_zero":
        f.symlink_to("/dev/zero")
        expected = f"{f} is a character device, not a regular file"
    else:
        f.mkdir()
        expected = f"{f} is a directory, not a regular file"
    r = load_state(f)  # returns at once (a hang here is the bug)
    assert (r.status, r.reason, r.moved_to) == ("unusable", expected, None)
    assert f.exists() or f.is_symlink()  # left where it was
    s = StateStore(f)
    assert s.load().status == "unusable" and not s.enabled and s.problem == expected
    assert not s.save(1.0) and s.saves == 0  # a FIFO is never replaced by a checkpoint
    assert not (tmp_path / "theta.json.lock").exists()
    s.close()


def test_a_large_file_is_not_read_whole_and_is_kept_aside(tmp_path: Path) -> None:
    f = tmp_path / "theta.json"
    f.write_bytes(b" " * (MAX_STATE_BYTES + 1))
    r = load_state(f)
    assert r.status == "corrupt"
    assert r.reason == f"state file {f}: larger than {MAX_STATE_BYTES} bytes (not read)"
    assert r.moved_to is not None and r.moved_to.stat().st_size == MAX_STATE_BYTES + 1


@pytest.mark.parametrize("drift", ["1e9", "-5500.5", "Infinity", "-Infinity"])
def test_implausible_or_non_finite_checkpoint_is_kept_aside(tmp_path: Path, drift: str) -> None:
    """Issue 8.1: a checkpoint with a drift outside +-(valid_range span) is set aside like a
    corrupt one (never restored); so is a non-finite one."""
    f = tmp_path / "theta.json"
    f.write_text(f'{{"format": "{FORMAT}", "drift": {drift}}}')
    r = load_state(f, drift_bound=5500.0)
    assert r.status == "corrupt" and r.moved_to is not None and not f.exists()
    if "Infinity" in drift:
        assert r.reason.startswith("drift is not finite")
    else:
        assert r.reason == (f"drift {float(drift):g} ppm is outside the plausible +-5500 ppm "
                            "(the valid_range span)")
    f.write_text(f'{{"format": "{FORMAT}", "drift": 5500.0}}')
    assert load_state(f, drift_bound=5500.0).drift == 5500.0  # the bound itself is fine


def test_an_implausible_drift_is_not_saved(tmp_path: Path) -> None:
    f = tmp_path / "t.json"
    s = StateStore(f, drift_bound=100.0)
    s.load()
    assert s.save(50.0)
    assert not s.save(150.0) and not s.save(math.inf) and not s.save(math.nan)
    assert s.last_error == "drift nan ppm is outside the plausible +-100 ppm: not checkpointed"
    assert load_state(f).drift == 50.0
    s.close()


def test_the_lock_keeps_a_second_store_out_and_goes_with_its_holder(tmp_path: Path) -> None:
    """Issue 8.7: two users of one state file never both write it."""
    f = tmp_path / "t.json"
    a = StateStore(f)
    assert a.load().status == "missing"
    b = StateStore(f)
    with pytest.raises(StateFileBusy) as exc:
        b.load()
    assert str(exc.value) == (f"state_file {f} is in use by pid {os.getpid()} (it holds "
                              f"{f}.lock); give each node its own state_file")
    with pytest.raises(StateFileBusy):
        b.check(f)
    a.check(f)  # its own file is no conflict
    other = tmp_path / "u.json"
    b.set_path(other)  # b moves elsewhere: fine
    with pytest.raises(StateFileBusy):
        a.set_path(other)
    assert a.path == str(f) and a.save(1.0)  # the refused change changed nothing
    a.close()
    b.set_path(f)  # free now
    assert b.save(2.0) and load_state(f).drift == 2.0
    b.close()


def test_lock_in_a_missing_directory_is_taken_once_the_directory_exists(tmp_path: Path) -> None:
    f = tmp_path / "later" / "t.json"
    notice = (f"cannot write {f}: directory {f.parent} does not exist (no checkpoint is "
              "written until it does)")
    assert StateStore.directory_missing(f) == notice
    s = StateStore(f)
    assert s.load().status == "missing"
    assert not s.save(1.0) and s.last_error == notice  # the same words as at start
    f.parent.mkdir()
    assert StateStore.directory_missing(f) == ""
    assert s.save(1.0) and s.last_error == ""
    with pytest.raises(StateFileBusy):
        StateStore(f).load()
    s.close()


def test_a_lock_file_that_cannot_be_used_turns_persistence_off(tmp_path: Path) -> None:
    f = tmp_path / "t.json"
    os.mkfifo(f"{f}.lock")
    s = StateStore(f)
    assert s.load().status == "unusable" and not s.enabled
    assert s.problem == f"cannot lock {f}.lock: {f}.lock is not a regular file"
    assert not s.save(1.0) and not f.exists()
