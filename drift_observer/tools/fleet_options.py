"""What a ``fleet`` run does: :class:`FleetOptions` (the command line as one typed object)
and the :class:`TaskSettings` every task carries, validated once on the client.

The fleet's replay options become a :class:`~drift_observer.tools.param_options.ParamOptions`
(the same parameters file, overrides and drift map switches as ``replay``); no
``argparse.Namespace`` is made here.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from ..core.params import Params
from ..core.pipeline import MapConfig
from ..core.topics import FUEL_TOPIC, MODEL_TOPIC, SENSOR_TOPIC, SPEED_TOPIC, TRUTH_TOPIC
from ..errors import CliError, DriftObserverError
from ..io.csv_table import CsvOptions, parse_start
from ..io.recording import one_line
from .conversion import ROLES, RecordingOptions
from .param_options import ParamOptions
from .replay_metrics import MAX_METRICS_SKIP_S

__all__ = ["DEFAULT_CONNECT_TIMEOUT_S", "MAX_CONNECT_TIMEOUT_S", "MAX_WORKERS", "FleetOptions",
           "TaskSettings", "task_settings", "usage"]

#: Most worker processes ``--workers`` may ask for.
MAX_WORKERS = 1024
#: Seconds an existing scheduler has to answer (``--connect-timeout``), by default and at most.
DEFAULT_CONNECT_TIMEOUT_S = 10.0
MAX_CONNECT_TIMEOUT_S = 3600.0


@dataclass(frozen=True)
class FleetOptions:
    """What ``fleet`` does (the command-line options; see
    :func:`~drift_observer.tools.fleet.add_arguments`).

    The first block decides the rows (``--resume`` requires it to equal the interrupted
    run's); the second only how the run is executed.
    """

    params: str | None = None
    a: float | None = None
    tau: float | None = None
    noise_ratio: float | None = None
    drift_map: bool = False
    identify: bool = False
    tune: bool = False
    model_topic: str = MODEL_TOPIC
    sensor_topic: str = SENSOR_TOPIC
    truth_topic: str = TRUTH_TOPIC
    speed_topic: str = SPEED_TOPIC
    fuel_topic: str = FUEL_TOPIC
    metrics_skip: float = 0.0
    channels: dict[str, str] = field(default_factory=dict)  # role -> channel selector
    csv: dict[str, str] = field(default_factory=dict)  # CsvOptions fields given
    start: str | None = None  # --start of a recording (ISO 8601 or epoch seconds)
    group_by: str = "folder"
    # execution
    workers: int | None = None
    scheduler: str | None = None
    connect_timeout: float = DEFAULT_CONNECT_TIMEOUT_S  # --scheduler: seconds to answer
    resume: bool = False
    keep_outputs: bool = False
    force: bool = False

    def row_options(self) -> dict[str, Any]:
        """The options that decide the rows (recorded in summary.json, checked on resume)."""
        d = asdict(self)
        for k in ("workers", "scheduler", "connect_timeout", "resume", "keep_outputs",
                  "force"):
            d.pop(k)
        return d



    def param_options(self) -> ParamOptions:
        """The parameters and drift map options, as ``replay`` takes them (no map files:
        a folder's map is carried by the task)."""
        return ParamOptions(params=None if self.params is None else Path(self.params),
                            a=self.a, tau=self.tau, noise_ratio=self.noise_ratio,
                            drift_map=self.drift_map)


@dataclass(frozen=True)
class TaskSettings:
    """What a worker needs to replay a recording (small, pickled into every task)."""

    params: Params
    map_cfg: MapConfig | None
    recording: RecordingOptions
    options: FleetOptions
    runs_dir: str | None  # OUT/runs with --keep-outputs


def usage(text: str) -> CliError:
    """A usage error of ``fleet`` (exit 2)."""
    return CliError(text, exit_code=2)


def task_settings(opts: FleetOptions, runs_dir: Path | None) -> TaskSettings:
    """Validate the options and read the params file (on the client, before any task)."""
    if opts.group_by not in ("folder", "none"):
        raise usage(f"group_by must be 'folder' or 'none', got {opts.group_by!r}")
    if opts.workers is not None and opts.scheduler is not None:
        raise usage("give either a number of workers or a scheduler address, not both")
    if opts.workers is not None and not (1 <= opts.workers <= MAX_WORKERS):
        raise usage(f"workers must be in [1, {MAX_WORKERS}], got {opts.workers!r}")
    if not (0.0 < opts.connect_timeout <= MAX_CONNECT_TIMEOUT_S):
        raise usage(f"connect_timeout must be in (0, {MAX_CONNECT_TIMEOUT_S:g}] s, got "
                    f"{opts.connect_timeout!r}")
    if not (0.0 <= opts.metrics_skip <= MAX_METRICS_SKIP_S):
        raise usage(f"metrics_skip must be in [0, {MAX_METRICS_SKIP_S:.3g}] s, got "
                     f"{opts.metrics_skip!r}")
    source = opts.param_options()
    try:
        params = source.load_params()
        map_cfg = source.map_config(params)
        rec = RecordingOptions(
            {k: v for k, v in opts.channels.items()},
            CsvOptions(**opts.csv),
            None if opts.start is None else parse_start(opts.start))
    except (DriftObserverError, ValueError, OSError, TypeError) as exc:
        raise usage(one_line(str(exc))) from None
    unknown = set(opts.channels) - {r.name for r in ROLES}
    if unknown:
        raise usage(f"unknown channel roles: {', '.join(sorted(unknown))}")
    return TaskSettings(params, map_cfg, rec, opts, None if runs_dir is None else str(runs_dir))

