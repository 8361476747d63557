"""drift_observer.io.outputs.check_output: an output never hits an input, and replaces only
what it may (the rules every writing command relies on)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from drift_observer.errors import OutputError
from drift_observer.io.outputs import MCAP_MAGIC, bag_content, check_output, file_with_suffix


def _bag(path: Path) -> Path:
    path.mkdir()
    (path / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    (path / "b_0.mcap").write_bytes(MCAP_MAGIC + b"\x00" * 8)
    return path


def _refused(out: Path, inputs: list[Path], force: bool = True, **kw: object) -> str:
    with pytest.raises(OutputError) as info:
        check_output(out, inputs, force, **kw)  # type: ignore[arg-type]
    text = str(info.value)
    assert "\n" not in text
    return text


def test_relations_to_the_input(tmp_path: Path) -> None:
    bag = _bag(tmp_path / "bag")
    data = bag / "b_0.mcap"
    assert _refused(bag, [bag]) == f"{bag} is the input {bag}: write the output to another path"
    assert "is inside the input" in _refused(data, [bag])
    assert "is inside the input" in _refused(bag / "new", [bag])
    assert "holds the input" in _refused(tmp_path, [bag])
    assert "holds the input" in _refused(bag, [data])
    assert "is the input" in _refused(tmp_path / "x" / ".." / "bag", [bag])
    # The relation is checked against every input, force or not.
    other = _bag(tmp_path / "other")
    assert f"is the input {other}" in _refused(other, [bag, other], force=False)


def test_symlinks_and_hard_links_are_resolved(tmp_path: Path) -> None:
    bag = _bag(tmp_path / "bag")
    (tmp_path / "alias").symlink_to(bag)
    assert "is the input" in _refused(tmp_path / "alias", [bag])
    assert "is the input" in _refused(bag, [tmp_path / "alias"])
    # A bag whose data file is a symlink to a file elsewhere: that file is the input's too.
    elsewhere = tmp_path / "store.mcap"
    elsewhere.write_bytes(MCAP_MAGIC)
    linked = tmp_path / "linked"
    linked.mkdir()
    (linked / "metadata.yaml").write_text("{}\n")
    (linked / "b_0.mcap").symlink_to(elsewhere)
    assert "is a data file of the input" in _refused(elsewhere, [linked])
    hard = tmp_path / "hard.mcap"
    os.link(elsewhere, hard)
    assert "(a hard link to it)" in _refused(hard, [elsewhere])


def test_what_force_may_replace(tmp_path: Path) -> None:
    bag = _bag(tmp_path / "old")
    src = _bag(tmp_path / "src")
    assert check_output(bag, [src], True) == bag
    assert "exists already (not replaced without --force)" in _refused(bag, [src], force=False)
    single = tmp_path / "x.mcap"
    single.write_bytes(MCAP_MAGIC + b"rest")
    assert bag_content(single) is None
    (tmp_path / "empty.mcap").write_bytes(b"")
    assert bag_content(tmp_path / "empty.mcap") is None
    (tmp_path / "dangling").symlink_to(tmp_path / "nothing")
    assert bag_content(tmp_path / "dangling") is None
    (bag / "notes.txt").write_text("x")
    assert bag_content(bag) == "is a directory that holds more than a bag (notes.txt)"
    (bag / "sub").mkdir()
    assert bag_content(bag) == "is a directory that holds more than a bag (notes.txt, sub)"
    (tmp_path / "plain").mkdir()
    assert bag_content(tmp_path / "plain") == ("is a directory but not a rosbag2 bag (no "
                                               "metadata.yaml)")
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    assert bag_content(fifo) == "is neither a regular file nor a directory"
    assert "refusing to replace it" in _refused(fifo, [src])


def test_file_outputs(tmp_path: Path) -> None:
    png = file_with_suffix(".png")
    (tmp_path / "a.png").write_bytes(b"x")
    (tmp_path / "a.txt").write_text("x")
    (tmp_path / "d.png").mkdir()
    assert png(tmp_path / "a.png") is None
    assert png(tmp_path / "a.txt") == "is a file that is not .png"
    assert png(tmp_path / "d.png") == "is not a regular file"
    params = file_with_suffix(".yaml", ".yml")
    assert params(tmp_path / "a.txt") == "is a file that is not .yaml or .yml"
    # A new file in an existing directory is fine; the input's directory is not.
    assert check_output(tmp_path / "new.png", [tmp_path / "a.txt"], False, png)


def _replace_cases(tmp_path: Path) -> dict[str, Path]:
    """Existing OUTs of every kind the replace rule decides on (bags and not bags)."""
    cases: dict[str, Path] = {"bag": _bag(tmp_path / "bag")}
    (tmp_path / "x.mcap").write_bytes(MCAP_MAGIC + b"rest")
    (tmp_path / "empty.mcap").write_bytes(b"")
    (tmp_path / "fake.mcap").write_bytes(b"not mcap")
    (tmp_path / "magic_no_suffix").write_bytes(MCAP_MAGIC)
    (tmp_path / "notes.txt").write_text("keep me")
    (tmp_path / "plain").mkdir()
    mixed = _bag(tmp_path / "mixed")
    (mixed / "thesis.tex").write_text("keep me")
    sub = _bag(tmp_path / "sub")
    (sub / "inner").mkdir()
    sqlite = tmp_path / "sqlite"
    sqlite.mkdir()
    (sqlite / "metadata.yaml").write_text("{}\n")
    (sqlite / "sqlite_0.db3").write_bytes(b"SQLite format 3\x00")
    (tmp_path / "dangling").symlink_to(tmp_path / "nothing")
    (tmp_path / "alias").symlink_to(cases["bag"])
    os.mkfifo(tmp_path / "fifo")
    for name in ("x.mcap", "empty.mcap", "fake.mcap", "magic_no_suffix", "notes.txt", "plain",
                 "mixed", "sub", "sqlite", "dangling", "alias", "fifo"):
        cases[name] = tmp_path / name
    return cases


def test_one_replace_rule_for_every_writer(tmp_path: Path) -> None:
    """check_output (every command) and BagWriter (every bag written) replace the same
    things, for the same reason: io/outputs.bag_content is the one owner of the rule."""
    from drift_observer.io import _mcap_codec
    from drift_observer.io.bags import BagError, BagWriter

    assert MCAP_MAGIC == _mcap_codec.MAGIC  # the rule's magic is the codec's
    expected = {"bag": None, "x.mcap": None, "empty.mcap": None, "dangling": None,
                "alias": None}
    for name, out in _replace_cases(tmp_path).items():
        reason = bag_content(out)
        assert (reason is None) == (name in expected), (name, reason)
        if reason is None:
            assert check_output(out, [], True) == out
            BagWriter(out, overwrite=True).abort()
            assert os.path.lexists(out)  # nothing replaced until a bag is complete
            continue
        assert f"{out} {reason}: refusing to replace it" in _refused(out, [])
        with pytest.raises(BagError) as info:
            BagWriter(out, overwrite=True)
        assert str(info.value) == f"{out} {reason}: only a bag is replaced"
