"""The one reader of every file (io/safe_read.py) and the rules around it (issue 15).

Each hostile case is checked against independent truth: what the file is (os.mkfifo, a
symlink to /dev/zero), how many nodes an alias bomb expands to (width ** levels), how long a
read may take (no hang: a FIFO without a writer would block ``open`` forever, so a run that
returns at all proves O_NONBLOCK + fstat).
"""

from __future__ import annotations

import errno
import json
import math
import os
import sys
import time
from pathlib import Path

import pytest
import yaml

from drift_observer.core.params import Params
from drift_observer.errors import FileFormatError, InputError
from drift_observer.io import safe_read
from drift_observer.io.persistence import (
    StateLock,
    StateStore,
    remove_orphan_temporaries,
    save_state,
)
from drift_observer.io.recording import ChannelInfo, ChannelSelectionError, risky_pattern
from drift_observer.io.recording import select_channel as select

sys.path.insert(0, str(Path(__file__).resolve().parent / "hostile"))
from hostile_corpus import alias_bomb


def _one_line(exc: BaseException, path: Path) -> str:
    text = str(exc)
    assert "\n" not in text and str(path) in text and len(text) < 400, text
    return text


@pytest.mark.parametrize("kind", ["fifo", "dev_zero", "directory", "symlink_to_fifo"])
def test_not_a_regular_file_is_one_line_and_never_read(tmp_path: Path, kind: str) -> None:
    p = tmp_path / "x.yaml"
    if kind == "fifo":
        os.mkfifo(p)
    elif kind == "dev_zero":
        p.symlink_to("/dev/zero")
    elif kind == "directory":
        p.mkdir()
    else:
        os.mkfifo(tmp_path / "f")
        p.symlink_to(tmp_path / "f")
    t0 = time.monotonic()
    for read in (safe_read.read_yaml, safe_read.read_json, safe_read.read_bytes,
                 safe_read.check_regular, safe_read.open_binary):
        with pytest.raises(safe_read.NotRegularFile) as info:
            read(p, "params file")
        text = _one_line(info.value, p)
        assert text.startswith(f"params file {p}: ") and "not a regular file" in text
    assert time.monotonic() - t0 < 30  # generous: what matters is that it returned


def test_missing_file_and_symlink_to_a_regular_file(tmp_path: Path) -> None:
    with pytest.raises(safe_read.FileMissing) as info:
        safe_read.read_text(tmp_path / "none.yaml", "map file")
    assert str(info.value) == f"map file {tmp_path / 'none.yaml'}: no such file"
    assert isinstance(info.value, FileNotFoundError) and isinstance(info.value, InputError)
    real = tmp_path / "real.yaml"
    real.write_text("a: 1\n")
    (tmp_path / "link.yaml").symlink_to(real)
    assert safe_read.read_yaml(tmp_path / "link.yaml") == {"a": 1}


def test_the_cap_is_never_read_past(tmp_path: Path) -> None:
    p = tmp_path / "big.yaml"
    p.write_bytes(b"#" * 1001)
    assert safe_read.read_bytes(p, cap=1001) == b"#" * 1001
    with pytest.raises(safe_read.FileTooLarge, match="larger than 1000 bytes"):
        safe_read.read_bytes(p, cap=1000)


def test_non_utf8_names_the_file_and_the_offset(tmp_path: Path) -> None:
    p = tmp_path / "m.yaml"
    p.write_bytes(b"values: caf\xe9\n")
    with pytest.raises(FileFormatError) as info:
        safe_read.read_yaml(p, "map file")
    assert _one_line(info.value, p).endswith("not UTF-8 text (byte 0xe9 at offset 11)")


def test_alias_bomb_is_refused_by_its_expanded_size() -> None:
    # 10**9 nodes once expanded, 2 kB of text: refused fast, not after gigabytes
    t0 = time.monotonic()
    for as_list in (False, True):
        with pytest.raises(FileFormatError, match="expands to more than"):
            safe_read.parse_yaml(alias_bomb(9, 10, as_list), "bomb")
    assert time.monotonic() - t0 < 10
    # below the cap, aliases are fine and expand as PyYAML expands them
    small = alias_bomb(3, 10)
    assert safe_read.parse_yaml(small, "small") == yaml.safe_load(small)


def test_nesting_and_integers_past_the_caps() -> None:
    for text in ("[" * 100_000, "a: " + "{a: " * 5000 + "1" + "}" * 5000):
        with pytest.raises(FileFormatError, match=f"nested deeper than {safe_read.MAX_DEPTH}"):
            safe_read.parse_yaml(text, "deep")
    nested_ok = "[" * safe_read.MAX_DEPTH + "]" * safe_read.MAX_DEPTH
    assert safe_read.parse_yaml(nested_ok, "ok") is not None
    for digits in (400, 5000):
        with pytest.raises(FileFormatError, match=f"integer of {digits} digits"):
            safe_read.parse_yaml("a: " + "9" * digits, "big")
    biggest = int(sys.float_info.max)
    assert safe_read.parse_yaml(f"a: {biggest}", "ok") == {"a": biggest}
    assert math.isfinite(float(biggest))
    with pytest.raises(FileFormatError, match="year 0 is out of range"):
        safe_read.parse_yaml("a: 0000-01-01", "date")


def test_json_caps() -> None:
    with pytest.raises(FileFormatError, match="nested deeper"):
        safe_read.parse_json("[" * 100_000, "custom_data")
    with pytest.raises(FileFormatError, match="integer of 400 digits"):
        safe_read.parse_json('{"start_ns": ' + "9" * 400 + "}", "custom_data")
    # brackets inside strings are text, not nesting
    doc = {"a": "[" * 1000, "b": [1, [2, {"c": None}]]}
    assert safe_read.parse_json(json.dumps(doc), "x") == doc


def test_params_file_through_the_reader(tmp_path: Path) -> None:
    from drift_observer.io.params_file import load_params_yaml

    p = tmp_path / "p.yaml"
    os.mkfifo(p)
    with pytest.raises(ValueError) as info:
        load_params_yaml(p)
    assert str(info.value) == f"params file {p}: a FIFO, not a regular file"
    q = tmp_path / "q.yaml"
    q.write_text("drift_observer:\n  ros__parameters:\n    a: " + "9" * 400 + "\n")
    # rcl's typing (io/params_file.py): beyond int64 and beyond a double (strtod: ERANGE),
    # so a string, which the parameter's own check refuses, as the node does
    assert load_params_yaml(q) == {"a": "9" * 400}
    from drift_observer.io.params_file import base_params

    with pytest.raises(ValueError, match=f"params file {q}: a must be a number \\(double\\), "
                       "got a string: '999"):
        base_params(q)


def test_map_file_through_the_reader(tmp_path: Path) -> None:
    from drift_observer.io.map_file import load_map_yaml

    p = tmp_path / "m.yaml"
    p.write_bytes(b"values: [[\xff]]\n")
    with pytest.raises(ValueError) as info:
        load_map_yaml(p)
    assert _one_line(info.value, p).startswith(f"map file {p}: not UTF-8 text")


# --------------------------------------------------------------------------- state files


def test_state_file_equal_to_the_map_file_is_refused(tmp_path: Path) -> None:
    f = tmp_path / "x.yaml"
    with pytest.raises(ValueError, match=r"state_file .* is drift_map\.file"):
        Params(state_file=str(f), drift_map_file=str(f)).validate()
    f.write_text("")
    (tmp_path / "alias.yaml").symlink_to(f)
    with pytest.raises(ValueError, match=r"is drift_map\.file"):
        Params(state_file=str(tmp_path / "alias.yaml"), drift_map_file=str(f)).validate()
    Params(state_file=str(tmp_path / "s.json"), drift_map_file=str(f)).validate()


def test_a_read_only_disk_still_restores_the_checkpoint(tmp_path: Path,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    f = tmp_path / "theta.json"
    save_state(f, 12.5)

    def refuse(self: StateLock) -> None:  # what creating the lock file gives there
        raise OSError(errno.EROFS, "Read-only file system")

    monkeypatch.setattr(StateLock, "acquire", refuse)
    store = StateStore(f)
    r = store.load()
    assert r.status == "ok" and r.drift == 12.5
    assert "Read-only file system" in store.read_only and store.problem == ""
    assert not store.save(13.0)  # the write fails, counted, said once
    assert store.failures == 1 and str(f) in store.last_error
    # a lock that is not a regular file still turns persistence off
    monkeypatch.setattr(StateLock, "acquire",
                        lambda self: (_ for _ in ()).throw(OSError(errno.EINVAL, "bad")))
    store2 = StateStore(f)
    assert store2.load().status == "unusable"


def test_orphan_temporaries_of_a_killed_writer_are_removed(tmp_path: Path) -> None:
    f = tmp_path / "theta.json"
    save_state(f, 1.0)
    old = time.time() - 3600
    orphans = [tmp_path / ".theta.json.abcd1234.tmp", tmp_path / ".theta.json.ZZ_9zz99.tmp"]
    keep = [tmp_path / ".theta.json.fresh123.tmp",  # young: maybe a live writer
            tmp_path / ".other.json.abcd1234.tmp",  # not this file's
            tmp_path / "theta.json.abcd1234.tmp",  # not our pattern
            tmp_path / ".theta.json.abcd1234.tmp.bak"]
    for p in orphans + keep:
        p.write_text("x")
        if p.name != ".theta.json.fresh123.tmp":
            os.utime(p, (old, old))
    target = tmp_path / "elsewhere"
    target.write_text("keep me")
    link = tmp_path / ".theta.json.link5678.tmp"
    link.symlink_to(target)
    os.utime(link, (old, old), follow_symlinks=False)
    store = StateStore(f)
    assert store.load().status == "ok"
    assert sorted(store.removed_orphans) == sorted(orphans)
    assert not any(p.exists() for p in orphans)
    assert all(p.exists() for p in keep) and link.is_symlink() and target.exists()
    store.close()
    assert remove_orphan_temporaries(f) == []


# --------------------------------------------------------------------------- channel regex


@pytest.mark.parametrize("pattern", [r"(a+)+$", r"(a|aa)*b", r"(\w+\s?)*$", r"(x{2,})+",
                                     r"(?:(a)+b)+", r"((ab)*c)*"])
def test_exponential_selectors_are_refused_before_matching(pattern: str) -> None:
    chans = [ChannelInfo("a" * 64 + "!", "", "", 0, 0, 0), ChannelInfo("x", "", "", 0, 1, 0)]
    assert risky_pattern(pattern)
    t0 = time.monotonic()
    with pytest.raises(ChannelSelectionError, match="exponential time"):
        select(chans, pattern, "--model")
    assert time.monotonic() - t0 < 5


@pytest.mark.parametrize("pattern", [r"NOx.*", r"(NOx|nox)_sens", r"^n_eng$", r"(ab)+",
                                     r"a{2,}", r"[(a+)]+", r"(?:x+)?", r"NOx_\d+"])
def test_ordinary_selectors_are_not_refused(pattern: str) -> None:
    assert risky_pattern(pattern) == ""


def test_polynomial_backtracking_is_bounded_in_time() -> None:
    chans = [ChannelInfo("a" * 5000, "", "", 0, 0, 0), ChannelInfo("x", "", "", 0, 1, 0)]
    t0 = time.monotonic()
    with pytest.raises(ChannelSelectionError, match="takes more than 2 s"):
        select(chans, ".*.*.*.*.*.*y", "--model")
    assert time.monotonic() - t0 < 30
    # and the budget is gone afterwards: an ordinary selection still works
    assert select(chans, "x", "--model").name == "x"


# --------------------------------------------------------------------------- full disk


def test_a_full_disk_names_the_file_not_the_temporary(tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    from drift_observer.core.drift_map import DriftMap
    from drift_observer.io import map_file
    from drift_observer.io.atomic import atomic_file

    target = tmp_path / "out.csv"
    with pytest.raises(OSError) as info, atomic_file(target) as tmp:
        tmp.write_text("x")
        raise OSError(errno.ENOSPC, "No space left on device")  # what write() gives then
    assert info.value.errno == errno.ENOSPC and info.value.filename == str(target)
    assert str(target) in str(info.value) and os.listdir(tmp_path) == []

    def full(fd: int) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(map_file.os, "fsync", full)
    m = tmp_path / "map.yaml"
    with pytest.raises(OSError) as info2:
        map_file.save_map_yaml(m, DriftMap([0.0, 1.0], [0.0, 1.0]))
    assert info2.value.filename == str(m) and os.listdir(tmp_path) == []
