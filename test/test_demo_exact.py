"""The demo fails (non-zero exit) when a live vs replay comparison it calls exact is not:
issue 15 item 9 (it printed "max |diff| 9.26 ppm" and exited 0)."""

from __future__ import annotations

import numpy as np
import pytest

from drift_observer import demo


def test_equal_to_rounding_is_exact(capsys: pytest.CaptureFixture[str]) -> None:
    ref = np.linspace(-3.0, 7.0, 50)
    assert demo._compare_exact("nox/drift", "steps", ref + 1e-12, ref) == ""
    assert "max |diff| 1e-12 ppm over 50 steps (replay: 50)" in capsys.readouterr().out
    # The node may miss replay's last step only where the caller says so.
    assert demo._compare_exact("nox/drift", "steps", ref[:-1], ref, missing_last=True) == ""


@pytest.mark.parametrize(("got", "why"), [
    (lambda r: r + np.where(np.arange(r.size) == 7, 0.36, 0.0), "max |diff| 0.36 ppm"),
    (lambda r: r[:-1], "live has 49 messages, replay 50"),
    (lambda r: np.concatenate((r, r[:1])), "live has 51 messages, replay 50"),
    (lambda r: np.where(np.arange(r.size) == 3, np.nan, r), "max |diff| nan ppm"),
    (lambda r: r[:0], "live has 0 messages, replay 50"),
])
def test_a_difference_or_a_lost_message_is_not_exact(got, why: str) -> None:  # type: ignore[no-untyped-def]
    ref = np.linspace(-3.0, 7.0, 50)
    reason = demo._compare_exact("nox/estimate_map", "messages", got(ref), ref)
    assert why in reason and reason.startswith("nox/estimate_map: ")
