"""MDF4/MDF3 recordings: channel groups at several rates, invalidation bits, compressed data
blocks, chunked reading, channel selection, the MDF4 writer, and files that are not MDF."""

from __future__ import annotations

import itertools
import sys
from pathlib import Path

import numpy as np
import pytest
from _recordings import START_NS, write_bench_mdf
from asammdf import MDF, Signal

from drift_observer.io import mdf as mdf_mod
from drift_observer.io.mdf import (
    MISSING_ASAMMDF,
    Mdf4Writer,
    is_mdf_path,
    open_mdf,
)
from drift_observer.io.recording import (
    ChannelSelectionError,
    RecordingError,
    concat_samples,
)


@pytest.fixture(scope="module")
def mf4(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:  # type: ignore[type-arg]
    path = tmp_path_factory.mktemp("mdf") / "bench.mf4"
    return path, write_bench_mdf(path, compression=2)  # DZ (transposed deflate) blocks


def _by_name(groups: dict, name: str, group: str | None = None):  # type: ignore[no-untyped-def,type-arg]
    for g, chans in groups.items():
        for c in chans:
            if c.name == name and (group is None or g == group):
                return c
    raise KeyError(name)


def test_channels_units_comments_start(mf4: tuple[Path, dict]) -> None:  # type: ignore[type-arg]
    path, _ = mf4
    with open_mdf(path) as rec:
        assert rec.kind == "MDF 4.10"
        assert rec.start_ns == START_NS  # the header's ns, exactly
        got = [(c.name, c.unit, c.comment, c.group) for c in rec.channels]
    assert got == [
        ("NOx_mod", "ppm", "NOx model", 0),
        ("NOx_mod_raw", "ppm", "", 0),
        ("NOx_sens", "ppm", "NOx sensor", 1),
        ("lambda", "-", "", 1),
        ("n_eng", "1/min", "engine speed", 2),
        ("m_fuel", "mg/hub", "", 2),
        ("NOx_sens", "ppm", "second sensor", 2),
    ]  # the groups' master (time) channels are not selectable


@pytest.mark.parametrize("compression", [0, 2])
def test_each_channel_on_its_own_time_base_invalid_is_nan(
    tmp_path: Path, compression: int
) -> None:
    path = tmp_path / "b.mf4"
    groups = write_bench_mdf(path, compression=compression)
    with open_mdf(path) as rec:
        for ch in rec.channels:
            ref = _by_name(groups, ch.name, ["fast", "slow", "engine"][ch.group])
            s = rec.read(ch)
            assert not s.absolute
            np.testing.assert_array_equal(s.time, ref.t)
            np.testing.assert_array_equal(s.values, ref.values)  # NaN where invalid
            assert s.values.dtype == np.float64
        sens = rec.read(rec.select("NOx_sens@1"))
    # invalid samples are NaN, never zero and never the garbage value in the file
    bad = np.isnan(sens.values)
    assert bad.sum() == 22 and bad[:20].all() and bad[55] and bad[120]
    assert not np.any(sens.values == 0) and not np.any(sens.values == -1.0)
    assert sens.time.size == 200  # invalid samples keep their time stamps


def test_mdf3(tmp_path: Path) -> None:
    path = tmp_path / "bench.mdf"
    groups = write_bench_mdf(path, version="3.30")
    dat = tmp_path / "bench.dat"
    dat.write_bytes(path.read_bytes())
    for p in (path, dat):
        assert is_mdf_path(p)
        with open_mdf(p) as rec:
            assert rec.kind == "MDF 3.30"
            assert rec.start_ns == START_NS // 10**9 * 10**9  # MDF3 keeps whole seconds here
            ch = rec.select("NOx_mod")
            assert (ch.unit, ch.comment) == ("ppm", "NOx model")
            s = rec.read(ch)
            ref = _by_name(groups, "NOx_mod")
            np.testing.assert_array_equal(s.time, ref.t)
            np.testing.assert_array_equal(s.values, ref.values)
            n = rec.read(rec.select("n_eng"))
            np.testing.assert_array_equal(n.values, _by_name(groups, "n_eng").values)


def test_chunked_reading_equals_one_read_and_follows_blocks(tmp_path: Path) -> None:
    """A long group (several data blocks) read in record ranges: same samples as asammdf's
    own whole-channel read; ranges cover the group once, on data-block bounds."""
    path = tmp_path / "long.mf4"
    n = 400_000  # 4 MB data blocks: several of them
    t = np.arange(n) * 0.01
    inv = np.zeros(n, dtype=bool)
    inv[::977] = True
    mdf = MDF(version="4.10")
    mdf.append([Signal(np.sin(t), t, name="a", unit="ppm", invalidation_bits=inv),
                Signal(np.cos(t), t, name="b", unit="ppm")])
    mdf.save(path, overwrite=True, compression=2)
    mdf.close()
    with open_mdf(path, chunk_records=50_000) as rec:
        ranges = rec._ranges(0)
        assert len(ranges) > 2
        assert ranges[0][0] == 0 and sum(c for _, c in ranges) == n
        assert all(o1 + c1 == o2 for (o1, c1), (o2, _) in itertools.pairwise(ranges))
        a, b = rec.select("a"), rec.select("b")
        (stream,) = rec.streams([a, b])  # one group: one stream, both channels together
        items = list(stream)
        assert len(items) == len(ranges)
        sa = concat_samples([i[a] for i in items])
        sb = concat_samples([i[b] for i in items])
    np.testing.assert_array_equal(sa.time, t)
    np.testing.assert_array_equal(sa.values, np.where(inv, np.nan, np.sin(t)))
    np.testing.assert_array_equal(sb.values, np.cos(t))


def test_string_channel_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "s.mf4"
    mdf = MDF(version="4.10")
    t = np.arange(3.0)
    mdf.append([Signal(np.array([b"on", b"off", b"on"]), t, name="state", encoding="latin-1")])
    mdf.save(path, overwrite=True)
    mdf.close()
    with open_mdf(path) as rec, pytest.raises(RecordingError, match="not a numeric"):
        rec.read(rec.select("state"))


# ----------------------------------------------------------------------------- selection


@pytest.mark.parametrize(
    ("selector", "name", "group"),
    [
        ("NOx_mod", "NOx_mod", 0),  # exact name beats the regex that also matches NOx_mod_raw
        ("NOx.*raw", "NOx_mod_raw", 0),  # regular expression, full match
        ("n_e", "n_eng", 2),  # regular expression, search
        ("NOx_sens@2", "NOx_sens", 2),  # NAME@GROUP: the name is in two groups
        ("lambda", "lambda", 1),
    ],
)
def test_select(mf4: tuple[Path, dict], selector: str, name: str, group: int) -> None:  # type: ignore[type-arg]
    with open_mdf(mf4[0]) as rec:
        ch = rec.select(selector, option="--model")
    assert (ch.name, ch.group) == (name, group)


@pytest.mark.parametrize(
    ("selector", "expect"),
    [
        ("NOx_mdl", r"--model 'NOx_mdl': no such channel .*closest: NOx_mod"),
        ("rpm", r"--model 'rpm': no such channel"),
        ("NOx.*", r"--model 'NOx\.\*' is ambiguous: matches 4 channels .*NOx_mod, NOx_mod_raw"),
        ("NOx_sens", r"ambiguous: the name is held by 2 channels \(NOx_sens@1, NOx_sens@2\)"),
        ("(", r"no such channel"),  # not a valid regular expression either
    ],
)
def test_select_errors_are_one_line(
    mf4: tuple[Path, dict], selector: str, expect: str  # type: ignore[type-arg]
) -> None:
    with open_mdf(mf4[0]) as rec, pytest.raises(ChannelSelectionError, match=expect) as ei:
        rec.select(selector, option="--model")
    assert "\n" not in str(ei.value)
    assert isinstance(ei.value, ValueError)


# ----------------------------------------------------------------------------- writing


def test_mdf4_writer(tmp_path: Path) -> None:
    out = tmp_path / "out.mf4"
    start = 1_650_000_000_987_654_321
    t1 = start + np.arange(1000, dtype=np.int64) * 10_000_000 + 7
    v1 = np.linspace(0, 1, 1000)
    v1[5] = np.nan
    t2 = start + 3 + np.arange(50, dtype=np.int64) * 100_000_000
    with Mdf4Writer(out, start, comment="test export") as w:
        w.write("nox/estimate", t1[:600], v1[:600], "ppm", "causal estimate")
        w.write("nox/drift", t2, np.arange(50.0), "ppm", "drift")
        w.write("nox/estimate", t1[600:], v1[600:], "ppm", "causal estimate")
    assert [p.name for p in tmp_path.iterdir()] == ["out.mf4"]
    ref = MDF(out)
    try:
        assert ref.version == "4.10"
        assert ref.header.abs_time == start
        assert len(ref.groups) == 2  # one channel group per time base
        s = ref.get("nox/estimate", ignore_invalidation_bits=True)
        assert (s.unit, s.comment) == ("ppm", "causal estimate")
        assert np.asarray(s.invalidation_bits).nonzero()[0].tolist() == [5]
        assert ref.get("nox/estimate").samples.size == 999  # asammdf drops the invalid one
    finally:
        ref.close()
    with open_mdf(out) as rec:
        assert rec.start_ns == start
        est = rec.read(rec.select("nox/estimate"))
        np.testing.assert_array_equal(est.time_ns(start), t1)  # to the ns
        np.testing.assert_array_equal(est.values, v1)
        np.testing.assert_array_equal(rec.read(rec.select("nox/drift")).time_ns(start), t2)


def test_writer_failure_leaves_nothing(tmp_path: Path) -> None:
    out = tmp_path / "out.mf4"
    with pytest.raises(RuntimeError), Mdf4Writer(out, 0) as w:
        w.write("x", np.arange(3, dtype=np.int64), np.arange(3.0))
        raise RuntimeError("interrupted")
    assert list(tmp_path.iterdir()) == []
    out.write_text("keep")
    with pytest.raises(RecordingError, match="exists already"):
        Mdf4Writer(out, 0)
    assert out.read_text() == "keep"


# ----------------------------------------------------------------------------- bad files


def test_not_mdf_and_truncated(tmp_path: Path, mf4: tuple[Path, dict]) -> None:  # type: ignore[type-arg]
    text = tmp_path / "notes.mf4"
    text.write_text("time;NOx\n0;1\n")
    with pytest.raises(RecordingError, match="not a readable MDF file") as ei:
        open_mdf(text)
    assert "\n" not in str(ei.value)
    data = mf4[0].read_bytes()
    for frac in (0.1, 0.5, 0.99):
        cut = tmp_path / f"cut{frac}.mf4"
        cut.write_bytes(data[: int(len(data) * frac)])
        with pytest.raises(RecordingError) as ei, open_mdf(cut) as rec:
            for ch in rec.channels:
                rec.read(ch)
        assert "\n" not in str(ei.value)
    with pytest.raises(RecordingError, match="no such file"):
        open_mdf(tmp_path / "missing.mf4")


@pytest.mark.parametrize("head", [b"NOTMDF  4.10    ", b"MDF     9.99    "])
def test_reasons_name_the_path_not_a_stream(tmp_path: Path, head: bytes) -> None:
    """asammdf names the stream it was given (``<_io.BufferedReader name=...>``, a descriptor
    number at times): the reason names the path instead, the same line every run."""
    from drift_observer.io.mdf import _describe

    p = tmp_path / "odd.mf4"
    p.write_bytes(head + b"\x00" * 64)
    with pytest.raises(RecordingError) as ei:
        open_mdf(p)
    assert "_io." not in str(ei.value) and str(ei.value).count(str(p)) == 2, str(ei.value)
    for shown in ("<_io.BufferedReader name=7>", "<_io.FileIO name='x' mode='rb'>"):
        assert _describe(ValueError(f'"{shown}" is bad'), p) == f'"{p}" is bad'


def test_missing_asammdf_names_the_extra(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, mf4: tuple[Path, dict]  # type: ignore[type-arg]
) -> None:
    monkeypatch.setitem(sys.modules, "asammdf", None)  # import asammdf -> ImportError
    with pytest.raises(RecordingError) as ei:
        open_mdf(mf4[0])
    assert str(ei.value) == MISSING_ASAMMDF
    assert "pip install 'drift_observer[mdf]'" in MISSING_ASAMMDF
    with pytest.raises(RecordingError, match=r"drift_observer\[mdf\]"):
        Mdf4Writer(tmp_path / "x.mf4", 0)
    assert mdf_mod.require_asammdf  # the module itself imports without asammdf


def test_local_time_header_is_noted(tmp_path: Path) -> None:
    path = tmp_path / "local.mf4"
    mdf = MDF(version="4.10")
    mdf.header.abs_time = START_NS
    mdf.header.time_flags = 1  # local time, no zone
    mdf.append([Signal(np.ones(3), np.arange(3.0), name="x")])
    mdf.save(path, overwrite=True)
    mdf.close()
    with open_mdf(path) as rec:
        assert rec.start_ns == START_NS
        assert any("local time" in n for n in rec.notes)


def test_a_group_without_time_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "angle.mf4"
    mdf = MDF(version="4.10")
    phi = np.arange(0.0, 720.0, 1.0)
    mdf.append([Signal(np.sin(phi), phi, name="p_cyl", master_metadata=("crank_angle", 2))])
    mdf.save(path, overwrite=True)
    mdf.close()
    with open_mdf(path) as rec, pytest.raises(RecordingError, match=r"have no time base .*angle"):
        rec.read(rec.select("p_cyl"))


def test_truncated_mdf3(tmp_path: Path) -> None:
    path = tmp_path / "b.mdf"
    write_bench_mdf(path, version="3.30")
    data = path.read_bytes()
    for frac in (0.2, 0.7):
        cut = tmp_path / f"cut{frac}.mdf"
        cut.write_bytes(data[: int(len(data) * frac)])
        with pytest.raises(RecordingError) as ei, open_mdf(cut) as rec:
            for ch in rec.channels:
                rec.read(ch)
        assert "\n" not in str(ei.value)
