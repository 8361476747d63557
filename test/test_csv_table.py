"""CSV recordings as bench software exports them: dialect detection, overrides, units, time
columns, invalid cells, ragged rows; the CSV writer."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from drift_observer.io.csv_table import (
    CsvOptions,
    CsvTableWriter,
    format_iso_ns,
    open_csv,
    parse_iso_ns,
    parse_start,
)
from drift_observer.io.recording import RecordingError

NS = 1_000_000_000


def _write(tmp_path: Path, text: str, name: str = "rec.csv", encoding: str = "utf-8") -> Path:
    p = tmp_path / name
    p.write_bytes(text.encode(encoding))
    return p


def _values(rec, name: str) -> tuple[np.ndarray, np.ndarray]:  # type: ignore[no-untyped-def,type-arg]
    s = rec.read(rec.select(name))
    return s.time, s.values


def test_comma_plain(tmp_path: Path) -> None:
    p = _write(tmp_path, "time,NOx_mod,NOx_sens\n0.0,100.5,99\n0.01,101.25,\n0.02,1e2,98.5\n")
    with open_csv(p) as rec:
        assert (rec.delimiter, rec.decimal, rec.time_column, rec.units_row) == (
            ",", ".", "time", False)
        assert [c.name for c in rec.channels] == ["NOx_mod", "NOx_sens"]
        assert rec.start_ns is None and not rec.absolute_time
        t, v = _values(rec, "NOx_mod")
        np.testing.assert_array_equal(t, [0.0, 0.01, 0.02])
        np.testing.assert_array_equal(v, [100.5, 101.25, 100.0])
        t, v = _values(rec, "NOx_sens")  # the empty cell: no sample at that row
        np.testing.assert_array_equal(t, [0.0, 0.02])
        np.testing.assert_array_equal(v, [99.0, 98.5])


def test_semicolon_decimal_comma_units_row_comments(tmp_path: Path) -> None:
    text = (
        "# AVL PUMA export\n"
        "# operator: bench 3\n"
        "\n"
        "Zeit;NOx_mod;NOx_sens;n_eng;\n"
        "[s];[ppm];ppm;1/min;\n"
        "0,0;310,5;;1500;\n"
        "0,1;311,25;305,0;1500,5;\n"
        "# marker: SOI step\n"
        "0,2;---;304,5;1501;\n"
        "0,3;312;ERR;1502;\n"
    )
    with open_csv(_write(tmp_path, text)) as rec:
        assert (rec.delimiter, rec.decimal, rec.time_column, rec.units_row) == (
            ";", ",", "Zeit", True)
        assert [(c.name, c.unit) for c in rec.channels] == [
            ("NOx_mod", "ppm"), ("NOx_sens", "ppm"), ("n_eng", "1/min")]
        assert rec.rows == 4
        t, v = _values(rec, "NOx_mod")
        np.testing.assert_array_equal(t, [0.0, 0.1, 0.2, 0.3])
        assert v[0] == 310.5 and v[1] == 311.25 and math.isnan(v[2]) and v[3] == 312.0
        t, v = _values(rec, "NOx_sens")  # '' -> no sample; 'ERR' -> invalid sample (NaN)
        np.testing.assert_array_equal(t, [0.1, 0.2, 0.3])
        assert v[0] == 305.0 and v[1] == 304.5 and math.isnan(v[2])
        assert not np.any(v == 0)


def test_header_units_tab_and_ms(tmp_path: Path) -> None:
    text = "Time [ms]\tNOx_mod [ppm]\tT_exh [°C]\n0\t1\t300\n10\t2\t301\n"
    with open_csv(_write(tmp_path, text, encoding="cp1252")) as rec:
        assert rec.delimiter == "\t" and rec.encoding == "cp1252"
        assert [(c.name, c.unit) for c in rec.channels] == [("NOx_mod", "ppm"), ("T_exh", "°C")]
        t, _ = _values(rec, "NOx_mod")
        np.testing.assert_array_equal(t, [0.0, 0.01])  # ms -> s


def test_timestamp_column(tmp_path: Path) -> None:
    text = (
        "Channel,timestamp,NOx_sens\n"
        "1,2024-03-01T12:00:00.000000001+01:00,200\n"
        "2,2024-03-01 11:00:00.1Z,nan\n"
        "3,2024-03-01T11:00:00.250,201\n"
    )
    with open_csv(_write(tmp_path, text)) as rec:
        assert rec.time_column == "timestamp" and rec.absolute_time
        t0 = parse_iso_ns("2024-03-01T11:00:00Z")
        assert t0 is not None
        assert rec.start_ns == t0 + 1
        s = rec.read(rec.select("NOx_sens"))
        assert s.absolute
        np.testing.assert_array_equal(s.time, [t0 + 1, t0 + 100_000_000, t0 + 250_000_000])
        assert math.isnan(s.values[1])
        assert [c.name for c in rec.channels] == ["Channel", "NOx_sens"]


def test_overrides(tmp_path: Path) -> None:
    # a file detection gets wrong on purpose: the time is the second column, named oddly
    text = "idx;ts_rel;NOx\n1;0,5;10\n2;1,5;11\n"
    with open_csv(_write(tmp_path, text)) as rec:
        assert rec.time_column == "idx"  # fallback: the first column
    opts = CsvOptions(delimiter=";", decimal=",", time_column="ts_rel")
    with open_csv(_write(tmp_path, text), opts) as rec:
        t, v = _values(rec, "NOx")
        np.testing.assert_array_equal(t, [0.5, 1.5])
        np.testing.assert_array_equal(v, [10.0, 11.0])
    with pytest.raises(RecordingError, match="--time-column 'nope': no such column"):
        open_csv(_write(tmp_path, text), CsvOptions(time_column="nope"))
    with pytest.raises(ValueError, match="--decimal"):
        CsvOptions(decimal=";")
    assert CsvOptions(delimiter="tab").delimiter == "\t"


def test_start_comment(tmp_path: Path) -> None:
    text = "# start: 2024-03-01T11:00:00.5Z\ntime,a\n0,1\n1,2\n"
    with open_csv(_write(tmp_path, text)) as rec:
        assert rec.start_ns == parse_iso_ns("2024-03-01T11:00:00.5Z")


@pytest.mark.parametrize(
    ("text", "expect"),
    [
        ("t,a,b\n0,1,2\n0.1,1\n", r"rec\.csv:3: 2 fields, the header has 3"),
        ("# c\n# c\nt;a;b\n0;1;2\n# c\n0,1;1;2;3\n", r"rec\.csv:6: 4 fields, the header has 3"),
        ("t,a\n0,1\nx,2\n", r"rec\.csv:3: time 'x' in column 't' is not a number"),
        ("t,a\nnoon,1\n", r"rec\.csv:2: time 'noon' .* neither seconds nor an ISO 8601"),
        ("# only comments\n", r"no header line"),
        ("just one column\n1\n", r"the header has 1 column"),
        ("t,a\n0,1\n# c\n1," + "9" * 200_000 + "\n", r"rec\.csv:4: not a readable CSV line: "
         r"field larger than field limit"),
        ("t,a\n" + "".join(f"{i},1\n" for i in range(100)) + "9," + "9" * 200_000 + "\n",
         r"rec\.csv:102: not a readable CSV line: field larger than field limit"),
    ],
)
def test_bad_tables_are_one_line_with_the_line(tmp_path: Path, text: str, expect: str) -> None:
    with pytest.raises(RecordingError, match=expect) as ei:
        open_csv(_write(tmp_path, text))
    assert "\n" not in str(ei.value)


def test_a_wide_line_past_csvs_field_limit_under_another_delimiter(tmp_path: Path) -> None:
    """40000 columns, a line of 200 KiB: one field past csv's 128 KiB limit while ``;`` is
    tried as the delimiter, which the sniff must pass over (it refused the file)."""
    n = 40_000
    text = ",".join(["t"] + [f"c{i}" for i in range(n)]) + "\n"
    text += "".join(f"{r}," + ",".join(["1.25"] * n) + "\n" for r in range(2))
    assert len(text.splitlines()[1]) > 128 * 1024
    with open_csv(_write(tmp_path, text)) as rec:
        assert rec.delimiter == "," and rec.rows == 2
        np.testing.assert_array_equal(_values(rec, f"c{n - 1}")[1], [1.25, 1.25])


def test_trailing_empty_fields_are_not_ragged(tmp_path: Path) -> None:
    with open_csv(_write(tmp_path, "t,a\n0,1,\n1,2,,\n")) as rec:
        np.testing.assert_array_equal(_values(rec, "a")[1], [1.0, 2.0])


def test_a_line_is_read_up_to_the_cap_then_refused(tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """A line longer than MAX_LINE_CHARS is one line naming the file and the line (at most
    that much of it read: a 300 MB line without a newline costs no 300 MB); a line of
    exactly the cap is read."""
    import drift_observer.io.csv_table as ct

    monkeypatch.setattr(ct, "MAX_LINE_CHARS", 64)
    row = "0.1," + "1" * (64 - len("0.1,,2\n")) + ",2\n"
    assert len(row) == 64
    with open_csv(_write(tmp_path, "time,a,b\n0.0,1,2\n" + row)) as rec:
        assert rec.rows == 2
    p = _write(tmp_path, "# c\ntime,a,b\n0.0,1,2\n" + "1," * 10_000, name="long.csv")
    with pytest.raises(RecordingError, match=r"long\.csv:4: a line longer than 64 char"):
        open_csv(p)
    p = _write(tmp_path, "1," * 10_000, name="nohead.csv")
    with pytest.raises(RecordingError, match=r"nohead\.csv:1: a line longer than 64 char"):
        open_csv(p)


def test_iso_and_start_parsing() -> None:
    base = 1_709_294_400 * NS  # 2024-03-01T12:00:00Z
    assert parse_iso_ns("2024-03-01T12:00:00Z") == base
    assert parse_iso_ns("2024-03-01T13:00:00+01:00") == base
    assert parse_iso_ns("2024-03-01T07:30:00-0430") == base
    assert parse_iso_ns("2024-03-01 12:00:00.123456789") == base + 123_456_789
    assert parse_iso_ns("2024-03-01") == base - 12 * 3600 * NS
    assert parse_iso_ns("2024-02-30T00:00:00") is None
    assert parse_iso_ns("12.5") is None
    assert format_iso_ns(base + 7) == "2024-03-01T12:00:00.000000007Z"
    assert parse_start("2024-03-01T12:00:00Z") == base
    assert parse_start("1709294400.25") == base + 250_000_000
    with pytest.raises(ValueError, match="--start 'yesterday'"):
        parse_start("yesterday")


def test_writer_round_trip_exact(tmp_path: Path) -> None:
    start = 1_700_000_000_123_456_789
    t = start + np.array([0, 10_000_001, 10_000_001, 3_600 * NS + 1], dtype=np.int64)
    a = np.array([0.1, 1 / 3, np.nan, -2.5e-300])
    pa = np.array([True, True, True, False])
    b = np.array([np.nan, 7.0, np.nan, 8.0])
    pb = np.array([False, True, False, True])
    out = tmp_path / "out.csv"
    with CsvTableWriter(out, ["nox/a", "engine/b"], ["ppm", "rpm"], start, comment="x") as w:
        w.write_rows(t, [(a, pa), (b, pb)])
    lines = out.read_text().splitlines()
    assert lines[:4] == ["# x", "# start: 2023-11-14T22:13:20.123456789Z", "time,nox/a,engine/b",
                         "s,ppm,rpm"]
    assert lines[4:] == ["0.0,0.1,", "0.010000001,0.3333333333333333,7.0", "0.010000001,nan,",
                         "3600.000000001,,8.0"]
    with open_csv(out) as rec:
        assert rec.start_ns == start and rec.units_row
        sa = rec.read(rec.select("nox/a"))
        np.testing.assert_array_equal(sa.time_ns(start), t[:3])
        np.testing.assert_array_equal(sa.values, a[:3])
        sb = rec.read(rec.select("engine/b"))
        np.testing.assert_array_equal(sb.time_ns(start), t[pb])
        assert rec.select("engine/b").unit == "rpm"


def test_writer_failure_leaves_nothing(tmp_path: Path) -> None:
    out = tmp_path / "out.csv"
    with pytest.raises(RuntimeError), CsvTableWriter(out, ["a"], [""], 0) as w:
        w.write_rows(np.arange(3, dtype=np.int64), [(np.ones(3), np.ones(3, bool))])
        raise RuntimeError("interrupted")
    assert list(tmp_path.iterdir()) == []
