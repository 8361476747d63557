"""identify's verdict (issue 26 item 10): the fit's residual, the uncertainty of a and tau, a
value at the edge of its search range, whether the recording excites the model enough, and
what to do when it does not, in the text report and in --json; and the verdict function on
its own (it takes any fit's result, so a new fit gets the same verdict)."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from _arrays import continuous_bench, paper_bench

from drift_observer.cli import main
from drift_observer.tools.fit_verdict import MIN_STEPS, SearchRange, count_steps, judge
from drift_observer.tools.identify import A_MAX, identify_arrays

PERIOD = 0.1


@pytest.fixture(scope="module")
def bench(tmp_path_factory: pytest.TempPathFactory) -> Path:
    bag = tmp_path_factory.mktemp("verdict") / "bench"
    assert main(["synth", str(bag), "--scenario", "soi-steps", "--duration", "60",
                 "--seed", "0"]) == 0
    return bag


def test_the_text_report_ends_with_the_verdict(bench: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["identify", str(bench)]) == 0
    lines = capsys.readouterr().out.splitlines()
    start = next(i for i, x in enumerate(lines) if x.startswith("verdict"))
    verdict = lines[start:]
    assert verdict[0] == "verdict         good"
    assert verdict[1].startswith("  residual      ") and "ppm RMS" in verdict[1]
    assert verdict[2].startswith("  uncertainty   a +- ") and ", tau +- 0.0" in verdict[2]
    assert verdict[3] == "  search range  no value at an edge"
    assert verdict[4].startswith("  excitation    7 step(s) in the model") \
        and verdict[4].endswith(": enough")
    assert len(verdict) == 5  # nothing to do
    tau_line = next(x for x in lines if x.startswith("tau "))
    assert "+- 0.0" in tau_line
    # docs/tools.md shows this bench's verdict (the tour's synth bench) as it is printed
    docs = (Path(__file__).resolve().parents[1] / "docs" / "tools.md").read_text("utf-8")
    shown = docs[docs.index("On the tour's bench:"):].split("```")[1].strip("\n").splitlines()
    assert shown == verdict


def test_the_json_has_the_verdict(bench: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["identify", str(bench), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    v = doc["verdict"]
    assert v["status"] == "good" and v["advice"] == [] and v["at_edge"] == []
    assert v["residual_rms"] == doc["residual_rms"] and v["a_stderr"] == doc["a_stderr"]
    assert 0 < v["tau_stderr"] == doc["tau_stderr"] < 0.05
    assert v["excitation"]["steps"] == 7 and v["excitation"]["enough"] is True
    assert v["excitation"]["excursion_snr"] > 3


def test_a_delay_at_the_edge_of_the_scan_says_raise_max_delay(
        bench: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The bench's delay is 0.75 s: a continuous-delay fit searched up to 0.5 s ends at its
    edge."""
    assert main(["identify", str(bench), "--max-delay", "0.5"]) == 0
    out = capsys.readouterr().out
    assert "verdict         check the findings below" in out
    assert "  search range  tau = 0.5 s at the upper edge (0.5 s)" in out
    assert "what to do    tau at its upper edge: the delay may be longer; raise --max-delay " \
           "(e.g. to 1 s)" in out
    assert main(["identify", str(bench), "--max-delay", "0.5", "--json"]) == 0
    v = json.loads(capsys.readouterr().out)["verdict"]
    assert v["status"] == "check" and v["at_edge"] == ["tau = 0.5 s at the upper edge (0.5 s)"]


def test_a_whole_step_fit_has_no_tau_uncertainty(bench: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["identify", str(bench), "--no-subsample", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["tau_stderr"] is None and doc["verdict"]["tau_stderr"] is None
    assert "whole-step" in doc["null_reasons"]["verdict.tau_stderr"]
    assert main(["identify", str(bench), "--no-subsample"]) == 0
    out = capsys.readouterr().out
    assert "tau +- n/a (whole-step fit)" in out and "nan" not in out


@pytest.mark.parametrize("seed", range(4))
def test_tau_stderr_covers_the_true_delay(seed: int) -> None:
    """Paper-model data (whole-step delay 8): the error of tau is within a few of its
    standard errors, and a noisier sensor widens it."""
    b = paper_bench(seed, a=0.9, d=8)
    res = identify_arrays(b.model, b.sensor, PERIOD)
    assert 0 < res.tau_stderr < 0.5 * PERIOD
    assert abs(res.tau - 0.8) <= 4 * res.tau_stderr + 0.005
    loud = identify_arrays(*paper_bench(seed, a=0.9, d=8, noise=30.0)[:2], PERIOD)
    assert loud.tau_stderr > 3 * res.tau_stderr


def test_continuous_sensor_tau_stderr_is_sub_step() -> None:
    m, y = continuous_bench(0, tau=0.73)
    res = identify_arrays(m, y, PERIOD)
    assert 0 < res.tau_stderr < 0.02


# --------------------------------------------------------------------------- judge


@dataclass(frozen=True)
class _Fit:
    """Any fit's result: what judge reads (a new fit need not be identify's)."""

    a: float = 0.9
    tau: float = 0.8
    sample_period: float = PERIOD
    residual_rms: float = 2.0
    a_stderr: float = 0.002
    tau_stderr: float = 0.01


def _steps(levels: list[float], hold: int = 300) -> np.ndarray:
    return np.repeat(np.asarray(levels, dtype=np.float64), hold)


SEARCH = SearchRange(0.0, A_MAX, 5.0)


def test_judge_a_good_fit() -> None:
    v = judge(_Fit(), _steps([300, 400, 250, 350, 300]), SEARCH, 20.0)
    assert v.good and v.excited and v.advice == () and v.at_edge == ()
    assert v.steps == 4 and v.excursion_snr > 3
    assert v.as_dict()["status"] == "good"


def test_judge_too_little_excitation_says_what_to_do() -> None:
    one_step = _steps([300, 400])
    assert count_steps(one_step) == 1 < MIN_STEPS
    v = judge(_Fit(), one_step, SEARCH, 20.0)
    assert not v.good and not v.excited
    assert v.advice[0].startswith("too little excitation (1 step(s)")
    assert "record a step test, steps of at least 12 ppm" in v.advice[0]
    small = _steps([300, 301, 300, 301, 300])  # steps buried in a 2 ppm residual
    v = judge(_Fit(), small, SEARCH, 20.0)
    assert not v.excited and v.excursion_snr < 3 and "too little excitation" in v.advice[0]
    assert "excitation" in v.lines()[4] and v.lines()[4].endswith("too little")


@pytest.mark.parametrize(("fit", "edge"), [
    (_Fit(a=0.0), "a = 0.0000 at the lower edge (0)"),
    (_Fit(a=A_MAX), f"a = {A_MAX:.4f} at the upper edge ({A_MAX:g})"),
    (_Fit(tau=4.98), "tau = 4.98 s at the upper edge (5 s)"),
    (_Fit(tau=0.0), "tau = 0 s at the lower edge (0 s)"),
])
def test_judge_values_at_an_edge(fit: _Fit, edge: str) -> None:
    v = judge(fit, _steps([300, 400, 250, 350]), SEARCH, 20.0)
    assert v.at_edge == (edge,) and not v.good and len(v.advice) == 1
    assert v.lines()[3] == f"  search range  {edge}"


def test_judge_uncertain_values() -> None:
    v = judge(_Fit(a_stderr=0.05, tau_stderr=0.2), _steps([300, 400, 250, 350]), SEARCH, 20.0)
    assert [x.split(" (")[0] for x in v.advice] == ["a is uncertain", "tau is uncertain"]
    assert "off by one" in v.advice[1]
    v = judge(_Fit(a_stderr=math.nan, tau_stderr=math.nan), _steps([300, 400, 250]),
              SEARCH, 20.0)
    assert v.advice == (v.advice[0],) and v.advice[0].startswith("a is uncertain")
