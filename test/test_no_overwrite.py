"""No command overwrites one of its inputs, and a command with several outputs commits all or
none (issue 15 item 5), plus the messages of the "Messages" reproducers."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest

from drift_observer.cli import main
from drift_observer.tools.synth import Scenario, write_scenario_bag


@pytest.fixture(scope="module")
def bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("bag") / "b"
    write_scenario_bag(out, Scenario(scenario="soi-steps", duration=20.0, seed=2))
    return out


def _digest(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def _err(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    return err


def test_map_out_is_never_the_params_file(bag: Path, tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    p = tmp_path / "P.yaml"
    p.write_text("drift_observer:\n  ros__parameters:\n    drift_map:\n      enabled: true\n")
    before = _digest(p)
    for extra in ([], ["--force"]):
        assert main(["replay", str(bag), str(tmp_path / "o"), "--params", str(p),
                     "--map-out", str(p), *extra]) == 1
        assert f"{p} is the input {p}" in _err(capsys)
        assert _digest(p) == before and not (tmp_path / "o").exists()
    # nor OUT over the params file
    assert main(["replay", str(bag), str(p), "--params", str(p), "--force"]) == 1
    assert "is the input" in _err(capsys) and _digest(p) == before


def test_map_out_over_map_in_only_with_force(bag: Path, tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    m = tmp_path / "m.yaml"
    assert main(["replay", str(bag), str(tmp_path / "o1"), "--drift-map", "--map-out",
                 str(m)]) == 0
    capsys.readouterr()
    before = _digest(m)
    assert main(["replay", str(bag), str(tmp_path / "o2"), "--map-in", str(m), "--map-out",
                 str(m)]) == 1
    assert "is map_in (not replaced without --force)" in _err(capsys)
    assert _digest(m) == before and not (tmp_path / "o2").exists()


def test_a_failing_map_out_leaves_no_out_behind(bag: Path, tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "OUT"
    assert main(["replay", str(bag), str(out), "--drift-map", "--map-out",
                 str(tmp_path / "nodir" / "map.yaml")]) == 1
    assert "nodir does not exist" in _err(capsys)
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_convert_list_json_is_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    csv = tmp_path / "r.csv"
    csv.write_text("# start: 2024-01-01T00:00:00Z\ntime,NOx_mod,NOx_sens\ns,ppm,ppm\n"
                   "0.0,300,301\n0.1,300,301\n")
    assert main(["convert", str(csv), "--list", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["format"] == "CSV" and doc["start"].startswith("2024-01-01T00:00:00")
    assert [c["name"] for c in doc["channels"]] == ["NOx_mod", "NOx_sens"]
    assert [c["unit"] for c in doc["channels"]] == ["ppm", "ppm"]


@pytest.mark.parametrize("start", ["9999-12-31T23:59:59Z", "0001-01-01T00:00:00Z", "1e12",
                                   "-5"])
def test_convert_start_beyond_int64_ns_is_one_line(tmp_path: Path, start: str,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    csv = tmp_path / "r.csv"
    csv.write_text("time,nox/model,nox/sensor\ns,ppm,ppm\n0.0,300,301\n0.1,300,301\n")
    assert main(["convert", str(csv), str(tmp_path / "o"), "--start", start]) != 0
    err = _err(capsys)
    assert f"--start {start!r}" in err and "outside 1970-01-01 .. 2262-04-11" in err
    assert not (tmp_path / "o").exists()


def test_fifo_named_csv_is_not_called_missing(tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    import os

    f = tmp_path / "x.csv"
    os.mkfifo(f)
    assert main(["convert", str(f), str(tmp_path / "o")]) == 1
    err = _err(capsys)
    assert f"{f}: a FIFO, not a regular file" in err and "no such file" not in err


def test_header_only_csv_names_the_users_file(bag: Path, tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    csv = tmp_path / "h.csv"
    csv.write_text("# start: 2024-01-01T00:00:00Z\ntime,nox/model,nox/sensor\ns,ppm,ppm\n")
    for argv in (["convert", str(csv), str(tmp_path / "o")],
                 ["replay", str(csv), str(tmp_path / "o")]):
        assert main(argv) == 1
        err = capsys.readouterr().err.splitlines()[-1]
        assert f"{csv}: the selected channels hold no samples" in err, err
        assert "/tmp/drift_observer_" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["h.csv"]
