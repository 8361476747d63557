"""Bag I/O: rosbag2 directories (metadata.yaml + .mcap) and bare ``.mcap`` files.

Reading (:func:`open_bag`, :func:`read_series`, :meth:`Bag.chunks`): the rosbag2 metadata
(``metadata.yaml``, versions 1 to 9) is read here; MCAP storage is read through the official
``mcap`` library (:mod:`._mcap_codec` adds the bulk decoding of ``std_msgs/Float64``); SQLite
storage goes through rosbags' public :class:`~rosbags.rosbag2.Reader`. Payloads other than
little-endian CDR Float64 are decoded by rosbags' ``ROS2_JAZZY`` typestore. Iteration is
chunked (one MCAP chunk at a time), so memory stays flat in bag length.

One rule for the order of the data, whatever the compression: every topic's log times must
not go backwards in recording order (the order ``ros2 bag record`` wrote the messages, which
is their arrival order). Different topics may interleave in any way. A topic that goes
backwards is refused with one line, never silently re-sorted: in a bag of this package's
topics it means a clock that jumped, and replay must not invent an order the node never saw.
(SQLite storage is read in log-time order, which rosbags imposes.)

Writing (:class:`BagWriter`) is atomic: the bag is built in a temporary directory beside the
target and renamed into place only when complete; on any error, ``KeyboardInterrupt``,
SIGTERM or SIGHUP (:func:`~drift_observer.io.atomic.termination_guard`) nothing is left
behind. It writes rosbag2 version 9 (``metadata.yaml`` as ``ros2 bag record`` on Jazzy writes
it) with MCAP storage. Log times must be ``>= 0`` (MCAP stores unsigned nanoseconds since the
epoch); the bag names ``jazzy`` as its ROS distro (the typestore its messages follow).

Topic names: ``x`` and ``/x`` name the same topic (:meth:`Bag.resolve`). Our tools use
relative names (``nox/model``, like the node), while ``ros2 bag record`` stores fully
qualified ones (``/nox/model``); a name given to a reading method matches either form in the
bag, the exact one first if the bag has both.

Every failure on user input is a :class:`BagError`: one line, no traceback in the CLI.
Suspicious but readable bags (``.mcap`` files the metadata does not list) give a
:class:`BagWarning`.

This module is the front door: it re-exports the public names of the rooms behind it,
:mod:`.bag_types` (errors, series, the typestore), :mod:`.bag_metadata` (``metadata.yaml``),
:mod:`.bag_reader` (:class:`Bag`, :func:`open_bag`) and :mod:`.bag_writer`
(:class:`BagWriter`).
"""

from __future__ import annotations

from ..core.topics import FLOAT64, MODEL_TOPIC, SENSOR_TOPIC, TRUTH_TOPIC
from .bag_reader import Bag, open_bag, read_custom_data, read_scenario, read_series
from .bag_types import (
    FLOAT64_MULTI_ARRAY,
    FLOAT64_SCHEMA,
    MAX_LOG_TIME,
    ROS_DISTRO,
    SCENARIO_KEY,
    BagChunk,
    BagError,
    BagWarning,
    Series,
    TopicInfo,
    float64_multi_array,
    typestore,
)
from .bag_writer import BagWriter

__all__ = [
    "FLOAT64",
    "FLOAT64_MULTI_ARRAY",
    "FLOAT64_SCHEMA",
    "MAX_LOG_TIME",
    "MODEL_TOPIC",
    "ROS_DISTRO",
    "SCENARIO_KEY",
    "SENSOR_TOPIC",
    "TRUTH_TOPIC",
    "Bag",
    "BagChunk",
    "BagError",
    "BagWarning",
    "BagWriter",
    "Series",
    "TopicInfo",
    "float64_multi_array",
    "open_bag",
    "read_custom_data",
    "read_scenario",
    "read_series",
    "typestore",
]

# FLOAT64 and the topic names are defined in core.topics; they stay importable from here
# for the modules that still take them from bags.
