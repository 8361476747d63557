"""``drift-observer synth OUT``: a synthetic bench bag (:mod:`~drift_observer.tools.synth`), or
with ``--fleet N`` a department's recordings (:mod:`~drift_observer.tools.synth_fleet`).

The command line only: the bags are made by :func:`~drift_observer.tools.synth.
write_scenario_bag` and :func:`~drift_observer.tools.synth_fleet.write_fleet`.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from ..errors import CliError
from .synth import SCENARIO_KINDS, SCENARIOS, Scenario, write_scenario_bag
from .synth_fleet import format_fleet, write_fleet
from .synth_sensor import sensor_options

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``drift-observer synth``."""
    d = Scenario()
    p = parser
    p.add_argument("out", type=Path, help="output bag (directory; or a file ending in .mcap)")
    p.add_argument("--scenario", required=True, choices=SCENARIOS,
                   help="; ".join(f"{k.name}: {k.help}" for k in SCENARIO_KINDS.values()))
    p.add_argument("--duration", type=float, default=None,
                   help="seconds (default: " + ", ".join(
                       f"{k.default_duration:g} for {k.name}" for k in SCENARIO_KINDS.values())
                   + ")")
    p.add_argument("--seed", type=int, default=d.seed, help="random seed (default %(default)s)")
    p.add_argument("--model-rate", type=float, default=d.model_rate, help="Hz (default 100)")
    p.add_argument("--sensor-rate", type=float, default=None,
                   help="Hz (default 10). Any of --sensor-rate/-phase/-jitter writes the sensor "
                        "at its own log times with the paper's lag exact between them and the "
                        "truth at t_{k-d} held over each step (docs/mathematics.md)")
    p.add_argument("--sensor-phase", type=float, default=None,
                   help="s, the sensor's first sample after the start, in [0, 1/rate) (0)")
    p.add_argument("--sensor-jitter", type=float, default=None,
                   help="s, std of the sensor stamps' jitter, clipped to 0.4 periods (0)")
    p.add_argument("--engine-rate", type=float, default=d.engine_rate,
                   help="Hz of engine/speed and engine/fuel_mass (default 10)")
    p.add_argument("--a", type=float, default=d.a,
                   help="true sensor pole at --sample-period (default 0.9)")
    p.add_argument("--tau", type=float, default=d.tau, help="true sensor delay, s (0.75)")
    p.add_argument("--sample-period", type=float, default=d.sample_period,
                   help="the node's sample period the pole refers to, s (0.1)")
    p.add_argument("--model-noise", type=float, default=None,
                   help="ppm std (default 4; op-map 1)")
    p.add_argument("--sensor-noise", type=float, default=d.sensor_noise, help="ppm std (4)")
    p.add_argument("--drift-amplitude", type=float, default=d.drift_amplitude,
                   help="ppm (default 40)")
    p.add_argument("--drift-period", type=float, default=d.drift_period,
                   help="s (default: random, 0.8-1.2 x duration)")
    p.add_argument("--warmup", type=float, default=d.warmup,
                   help="sensor heating time with NaN output, s (default 10)")
    p.add_argument("--jitter", type=float, default=d.jitter, help="timestamp jitter std, s")
    p.add_argument("--step-period", type=float, default=d.step_period,
                   help="s between SOI steps (soi-steps, default 8)")
    p.add_argument("--map-amplitude", type=float, default=None,
                   help="op-map: amplitude of the operating-point drift, ppm (default 20)")
    p.add_argument("--ageing-rate", type=float, default=None,
                   help="op-map: ageing of the drift, ppm per hour (default 10)")
    p.add_argument("--start", type=float, default=d.start,
                   help="first timestamp, s since the epoch (default %(default)s)")
    p.add_argument("--fleet", type=int, metavar="N", default=None,
                   help="write N recordings of several benches into the folder OUT (sensors "
                        "with different a and tau, drifts that age; docs/fleet.md)")
    p.add_argument("--benches", type=int, metavar="B", default=3,
                   help="with --fleet: number of benches (default %(default)s)")
    p.add_argument("--force", action="store_true",
                   help="replace OUT if it exists and is a bag (with --fleet: a folder of the "
                        "recordings synth --fleet writes); never an input")


def run(args: argparse.Namespace) -> int:
    """``drift-observer synth``."""
    duration = args.duration
    if duration is None:
        duration = SCENARIO_KINDS[args.scenario].default_duration
    if args.fleet is not None:
        try:
            fleet = write_fleet(args.out, args.fleet, benches=min(args.benches, args.fleet),
                                scenario=args.scenario, duration=duration, seed=args.seed,
                                start=args.start, force=args.force)
        except ValueError as exc:
            raise CliError(str(exc)) from None
        print(format_fleet(args.out, fleet))
        return 0
    sc = Scenario(
        scenario=args.scenario, duration=duration, seed=args.seed, start=args.start,
        model_rate=args.model_rate, engine_rate=args.engine_rate, **sensor_options(
            args.sensor_rate, args.sensor_phase, args.sensor_jitter, Scenario.sensor_rate),
        sample_period=args.sample_period, a=args.a, tau=args.tau,
        model_noise=math.nan if args.model_noise is None else args.model_noise,
        sensor_noise=args.sensor_noise,
        drift_amplitude=args.drift_amplitude, drift_period=args.drift_period,
        warmup=args.warmup, jitter=args.jitter, step_period=args.step_period,
        op_map={k: v for k, v in (("map_amplitude", args.map_amplitude),
                                  ("ageing_rate", args.ageing_rate)) if v is not None},
    )
    try:
        sc.validate()
    except ValueError as exc:
        raise CliError(str(exc)) from None
    write_scenario_bag(args.out, sc, overwrite=args.force)
    drift = (f"drift map amplitude {sc.op_map['map_amplitude']:g} ppm, ageing "
             f"{sc.op_map['ageing_rate']:g} ppm/h" if sc.scenario == "op-map"
             else f"drift {sc.drift_amplitude:g} ppm over {sc.drift_period:.0f} s")
    print(
        f"wrote {args.out}: scenario {sc.scenario}, {sc.duration:g} s, seed {sc.seed}, "
        f"a={sc.a:g} (T={sc.time_constant:.3f} s), tau={sc.tau:g} s, {drift}"
    )
    return 0
