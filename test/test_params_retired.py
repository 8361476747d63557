"""Retired parameters (drift_map.steady_tol, drift_map.settle_tol) still load, without effect,
and warn with a DeprecationWarning that names what replaces them, as python-control does."""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import pytest
import yaml

from drift_observer.core.params import RETIRED, Params
from drift_observer.io.params_file import base_params


@pytest.mark.parametrize("name,value,replacement", [
    ("drift_map.steady_tol", 0.3, "drift_map.measurement_var"),
    ("drift_map.settle_tol", 0.05, "drift_map.process_var"),
])
def test_a_retired_parameter_warns_naming_its_replacement(name: str, value: float,
                                                          replacement: str) -> None:
    text = f"{name} is deprecated and has no effect; use {replacement} "
    with pytest.warns(DeprecationWarning, match="^" + re.escape(text)):
        p = Params.create(**{name: value})
    assert p.value(name) == value  # accepted as before
    others = {k: v for k, v in p.as_dict().items() if k != name}
    assert others == {k: v for k, v in Params().as_dict().items() if k != name}
    with pytest.warns(DeprecationWarning, match=re.escape(name)):
        Params().replace(**{name: value})


def test_a_params_file_with_a_retired_parameter_warns(tmp_path: Path) -> None:
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(
        {"/**": {"ros__parameters": {"drift_map": {"settle_tol": 0.05, "steady_tol": 0.2}}}}))
    with pytest.warns(DeprecationWarning) as record:
        params, _ = base_params(path)
    assert sorted(str(w.message).split(" ", 1)[0] for w in record) == sorted(RETIRED)
    assert params.drift_map_settle_tol == 0.05 and params.drift_map_steady_tol == 0.2


def test_no_warning_when_a_retired_parameter_keeps_its_value() -> None:
    # The node passes every parameter at start-up (defaults included): no noise for them.
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        p = Params.create(**Params().as_dict())
        p.replace(**{"drift_map.steady_tol": p.drift_map_steady_tol})
    with pytest.raises(ValueError, match=r"^drift_map\.settle_tol must be in"), \
            pytest.warns(DeprecationWarning):
        Params.create(**{"drift_map.settle_tol": 2.0})  # the domain is still checked


def test_the_tools_say_it_on_stderr_once(tmp_path: Path) -> None:
    """A DeprecationWarning is hidden outside __main__: replay prints it as one line."""
    import subprocess
    import sys

    from drift_observer.tools.synth import Scenario, write_scenario_bag

    bag = tmp_path / "bench"
    write_scenario_bag(bag, Scenario(duration=5.0, seed=1))
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump({"/**": {"ros__parameters": {"drift_map": {
        "settle_tol": 0.05}}}}))
    res = subprocess.run([sys.executable, "-m", "drift_observer.cli", "replay", str(bag),
                          str(tmp_path / "out"), "--params", str(path)],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    lines = [line for line in res.stderr.splitlines() if "settle_tol" in line]
    assert lines == ["warning: drift_map.settle_tol is deprecated and has no effect; use "
                     + RETIRED["drift_map.settle_tol"]], res.stderr


def test_the_node_logs_it_as_one_warn_line(ctx: object) -> None:
    pytest.importorskip("rclpy")
    from node_support import FAST, Harness

    h = Harness(ctx, {**FAST, "drift_map.steady_tol": 0.3})  # type: ignore[arg-type]
    try:
        said = [t for t in h.log.texts("warning") if "steady_tol" in t]
        assert said == ["drift_map.steady_tol is deprecated and has no effect; use "
                        + RETIRED["drift_map.steady_tol"]]
    finally:
        h.close()

