"""``drift-observer synth OUT --fleet N``: a department's recordings, for ``fleet`` demos.

N recordings spread over ``benches`` test benches (``OUT/bench-<k>/run-<i>.mcap``). Each
bench has its own NOx sensor, a first-order lag with pole ``a`` and pure delay ``tau``
(eq. 1-2; :data:`BENCHES`), and its own ageing: recording ``i`` of bench ``k`` is made
``interval_days`` after the one before, and its drift carries an offset of
``ageing_ppm_per_week[k] * age`` (the model going off as the sensor and the engine age; the
drift of eq. 1 is ``offset + amplitude * sin(...)``, :class:`~drift_observer.tools.synth.
Scenario`). ``fleet`` then shows each bench's drift trend over the weeks and its a and tau
(``--identify``). Every recording is a deterministic function of the arguments.
"""

from __future__ import annotations

import math
import shutil
from dataclasses import dataclass
from pathlib import Path

from ..io.outputs import check_output
from .synth import Scenario, write_scenario_bag

__all__ = ["BENCHES", "MAX_FLEET", "FleetBench", "format_fleet", "write_fleet"]

#: Most recordings ``--fleet`` writes.
MAX_FLEET = 100_000
#: Most benches.
MAX_BENCHES = 26


@dataclass(frozen=True)
class FleetBench:
    """One bench's sensor and how its drift ages."""

    a: float
    tau: float  # s
    ageing_ppm_per_week: float


#: The benches' sensors (cycled beyond four): different poles, delays and ageing.
BENCHES: tuple[FleetBench, ...] = (
    FleetBench(0.90, 0.75, 1.5),
    FleetBench(0.85, 0.50, -1.0),
    FleetBench(0.95, 1.00, 3.0),
    FleetBench(0.80, 0.60, 0.5),
)
_DAY_S = 86_400.0


def _bench(k: int) -> FleetBench:
    base = BENCHES[k % len(BENCHES)]
    turn = k // len(BENCHES)  # beyond the table: a slightly slower sensor, faster ageing
    return FleetBench(min(0.97, base.a + 0.01 * turn), base.tau + 0.05 * turn,
                      base.ageing_ppm_per_week * (1.0 + 0.5 * turn))


def _replaceable(path: Path) -> str | None:
    """A folder that holds only an earlier synthetic fleet (bench-*/run-*.mcap)."""
    if not path.is_dir():
        return "is not a folder"
    for p in path.iterdir():
        if not (p.is_dir() and p.name.startswith("bench-")
                and all(q.name.startswith("run-") and q.suffix == ".mcap" for q in p.iterdir())):
            return f"holds {p.name}, which is not a synthetic fleet's"
    return None


def write_fleet(
    out: str | Path,
    n: int,
    *,
    benches: int = 3,
    scenario: str = "soi-steps",
    duration: float = 120.0,
    seed: int = 0,
    start: float = 1_700_000_000.0,
    interval_days: float = 7.0,
    force: bool = False,
) -> list[tuple[Path, Scenario]]:
    """Write the fleet into the folder ``out``; returns (path, scenario) per recording.

    Raises:
        ValueError: ``n``, ``benches`` or a scenario value out of its domain (before anything
            is written).
        OutputError: ``out`` exists (without ``force``, or holding anything but a fleet).
    """
    if not (1 <= n <= MAX_FLEET):
        raise ValueError(f"fleet must be in [1, {MAX_FLEET}] recordings, got {n!r}")
    if not (1 <= benches <= min(MAX_BENCHES, n)):
        raise ValueError(f"benches must be in [1, min({MAX_BENCHES}, fleet)], got {benches!r}")
    if not (0.0 < interval_days < math.inf):
        raise ValueError(f"interval_days must be in (0, inf), got {interval_days!r}")
    plan: list[tuple[Path, Scenario]] = []
    root = Path(out)
    for i in range(n):
        k, j = i % benches, i // benches
        b = _bench(k)
        age_weeks = j * interval_days / 7.0
        sc = Scenario(scenario=scenario, duration=duration, seed=seed * 1_000_003 + i,
                      start=start + j * interval_days * _DAY_S + k * 3600.0, a=b.a,
                      tau=b.tau, drift_amplitude=10.0,
                      drift_offset=b.ageing_ppm_per_week * age_weeks + 0.0)  # no -0
        sc.validate()
        plan.append((root / f"bench-{chr(ord('a') + k)}" / f"run-{j:05d}.mcap", sc))
    check_output(root, [], force, replaceable=_replaceable)
    if root.exists():
        shutil.rmtree(root)
    for path, sc in plan:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_scenario_bag(path, sc)
    return plan


def format_fleet(out: str | Path, fleet: list[tuple[Path, Scenario]]) -> str:
    """What was written, one line per bench."""
    lines = [f"wrote {len(fleet)} recordings to {out}:"]
    by_bench: dict[str, list[Scenario]] = {}
    for path, sc in fleet:
        by_bench.setdefault(path.parent.name, []).append(sc)
    for name, scs in by_bench.items():
        lines.append(f"  {name}: {len(scs)} x {scs[0].scenario} {scs[0].duration:g} s, "
                     f"a={scs[0].a:g}, tau={scs[0].tau:g} s, drift offset "
                     f"{scs[0].drift_offset:g} -> {scs[-1].drift_offset:g} ppm")
    return "\n".join(lines)
