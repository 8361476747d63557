# rclpy is only partly annotated; its untyped calls are fine here.
# mypy: disallow-untyped-calls=False
"""The node's parameters: their descriptors, the start-up values (overrides, params files)
validated and declared, and every later set validated in full (one wording, that of
:mod:`drift_observer.core.params`) before it is applied from the next step on."""

from __future__ import annotations

import re
from collections.abc import Sequence
from typing import Any

from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor, SetParametersResult
from rclpy.exceptions import InvalidParameterTypeException
from rclpy.parameter import Parameter

from ..core.params import (
    AUTOSTART_PARAM,
    NODE_ONLY_PARAMS,
    PARAMS,
    QOS_PARAM,
    SENSOR_STAMP_PARAM,
    SENSOR_STAMPS,
    SPECS,
    Params,
    ParamSpec,
    retired_warnings,
    sensor_stamp_mode,
)
from ..errors import exception_text
from ..io.params_file import (
    load_params_yaml,
    params_file_sections,
    unknown_names_text,
    wildcard_sections,
)
from ..io.persistence import StateFileBusy, StateStore
from .adapter_state import AdapterState
from .endpoints import input_qos

__all__ = ["USE_SIM_TIME", "NodeParameters", "override_type_error"]

USE_SIM_TIME = "use_sim_time"
_READ_ONLY_AFTER_START = "is read-only: it is set at start-up only"
_DOUBLE_PARAMS = frozenset(p.name for p in PARAMS if p.type is float)
_ARRAY_PARAMS = frozenset(p.name for p in PARAMS if p.type in (tuple, list))


def _descriptor(spec: ParamSpec, params: Params | None) -> ParameterDescriptor:
    """The descriptor of a parameter: ``[unit]`` first in the description (numbers), the
    closed hull of the domain as a FloatingPointRange, the exact domain (open ends) once in
    ``additional_constraints``; ``read_only`` as :mod:`drift_observer.core.params` marks it
    (so ``ros2 param set`` gets rcl's own refusal). Without ``params`` (start-up values that
    do not validate: the managed node declares them anyway, configure refuses them) no
    range."""
    unit = spec.unit or "-"
    d = ParameterDescriptor(read_only=spec.read_only)
    if spec.type in (float, tuple, list):
        d.description = f"[{unit}] {spec.description}"
    else:
        d.description = spec.description
    b = None if params is None else params.bounds(spec.name)
    if b is not None:
        d.floating_point_range = [FloatingPointRange(from_value=b.lo, to_value=b.hi, step=0.0)]
        text = b.text() + (f" {spec.unit}" if spec.unit else "")
        notes = []
        excluded = b.excluded()
        if excluded:
            notes.append(f"{' and '.join(excluded)} {'is' if len(excluded) == 1 else 'are'} "
                         "excluded")
        if b.note:
            notes.append(f"bounds from {b.note}")
        d.additional_constraints = text + (f": {'; '.join(notes)}" if notes else "")
    elif spec.type is tuple:
        d.additional_constraints = f"[lo, hi] {spec.unit}: two finite numbers, lo < hi"
    elif spec.type is list:
        d.additional_constraints = (f"{spec.unit}: at least 2 finite, strictly increasing "
                                    "values")
    elif spec.name == "state_file":
        d.additional_constraints = ("a regular file or a path not yet there; empty = no "
                                    "persistence")
    return d


class _Rejected(Parameter):  # type: ignore[misc]
    """A parameter of a set that failed validation: it carries the current value (so rclpy's
    own type and range checks pass) and the reason, which the on-set callback returns.
    So every rejection has the one wording of :mod:`drift_observer.core.params`."""

    def __init__(self, name: str, current: Any, reason: str) -> None:
        super().__init__(name, value=current)
        self.reason = reason


def override_type_error(exc: InvalidParameterTypeException) -> str:
    """One line for rclpy's rejection of a mistyped override it declares itself
    (``use_sim_time:=hello``)."""
    text = str(exc)
    m = re.search(r"parameter '([^']+)' to '(.*)' of type '(\w+)'", text)
    if m is None:
        return text
    name, value, kind = m.groups()
    return f"{name} must be true or false (bool), got {kind.lower()}: {value!r}"



class NodeParameters(AdapterState):
    """The parameter part of the node adapter (:class:`~.adapter.Adapter`)."""

    def _file_values(self) -> dict[str, Any]:
        """The params files' values for this node (an unknown name in its section is an
        error; one rule with replay), each file's sections reported the first time."""
        file_values: dict[str, Any] = {}
        for path in self._params_files:
            file_values.update(load_params_yaml(path, self._fqn, require_section=False))
            if not self._declared:
                self._report_sections(path)
        return file_values

    def _start_parameters(self) -> Params:
        """The parameters to configure with: declared, the first time, from the start-up
        values (:meth:`_declare_parameters`), else their current values (the managed node
        declares them at construction, :meth:`_declare_early`), validated; the input QoS
        reliability kept. Settings that would be silently ignored are a WARN each."""
        if self._declared:
            if self._start_error:
                raise ValueError(self._start_error)
            values = {name: self.get_parameter(name).value for name in SPECS}
            params = self._create_params({**values, **self._undeclarable})
            reliability = str(self.get_parameter(QOS_PARAM).value)
            input_qos(reliability)  # validates
        else:
            params, reliability = self._declare_parameters(self._given, self._file_values())
        self._reliability = reliability
        self._source_stamp = self._sensor_stamp_is_source()
        if params.drift_map_file and not params.drift_map_enabled:
            self.get_logger().warning(
                f"drift_map.file {params.drift_map_file} is not used: drift_map.enabled is "
                "false (set drift_map.enabled:=true to start the map from it, or leave "
                "drift_map.file out)")
        return params

    def _create_params(self, values: dict[str, Any]) -> Params:
        """``Params.create(**values)``; a retired parameter set (a Python
        DeprecationWarning, which a node's user never sees) is one WARN line, once per
        start."""
        with retired_warnings(self.get_logger().warning, self._retired_said):
            return Params.create(**values)

    def _declare_early(self) -> None:
        """The managed node's parameters, declared at construction as other managed nodes
        do (``ros2 param list`` on an unconfigured node shows them) and validated at
        configure: start-up values that do not validate are declared as given (no range),
        and configure refuses them; a value rclpy cannot declare (an empty list) is kept
        aside for that check; a params file that cannot be used fails every configure."""
        self._start_error = ""
        self._undeclarable = {}
        try:
            file_values = self._file_values()
        except ValueError as exc:
            self._start_error = f"{exc} (fix it and restart the node)"
            file_values = {}
        values, reliability = self._start_values(self._given, file_values)
        try:
            params: Params | None = self._create_params(values)
        except ValueError:
            params = None
        for spec in PARAMS:
            value = values.get(spec.name, spec.default)
            if params is not None:
                value = params.value(spec.name)
            try:
                self._declare_one(spec, value, params)
            except Exception:  # rclpy's type/range exceptions: configure says why
                self._undeclarable[spec.name] = value
                self._declare_one(spec, spec.default, None)
        self._declare_qos(reliability)
        self._declare_sensor_stamp()

    def _report_sections(self, path: str) -> None:
        """Say which sections of a params file apply to this node (INFO), or WARN that none
        does, naming the sections the file has: a file keyed ``drift_observer:`` does not
        reach ``/bench1/drift_observer``, and the node would silently run on defaults."""
        applied, sections = params_file_sections(path, self._fqn)
        log = self.get_logger()
        if applied:
            log.info(f"params file {path}: section(s) {', '.join(applied)} apply to "
                     f"{self._fqn}")
            self._report_shared_unknowns(path, applied)
        else:
            log.warning(f"params file {path} has no section that applies to {self._fqn} "
                        f"(its sections: {', '.join(sections) or 'none'}); key it '/**:' or "
                        f"'{self._fqn}:'")

    def _report_shared_unknowns(self, path: str, applied: list[str]) -> None:
        """WARN for each name of a wildcard section (``/**``) that applies to this node but
        that it does not declare, with the closest known name: rcl silently drops them (an
        unknown name in the node's own section is an error, see ``load_params_yaml``)."""
        known = SPECS.keys() | NODE_ONLY_PARAMS
        for pattern, values in wildcard_sections(path):  # unreadable: load_params_yaml says why
            unknown = sorted(n for n in values if n not in known)
            if pattern in applied and unknown:
                self.get_logger().warning(
                    f"params file {path}: section '{pattern}' sets "
                    f"{unknown_names_text(unknown)}, which {self._fqn} does not declare: "
                    "ignored (fix the name, or move it to the section of the node it is "
                    "for)")

    def _start_value(self, name: str) -> Any:
        """The value given for ``name`` at start-up (override, params file), None if none:
        read through a temporary dynamically typed declaration (public API)."""
        self.declare_parameter(name, descriptor=ParameterDescriptor(dynamic_typing=True))
        value = self.get_parameter(name).value
        self.undeclare_parameter(name)
        return value

    def _declare_parameters(self, given: Sequence[str],
                            file_values: dict[str, Any] | None = None) -> tuple[Params, str]:
        """Validate the start-up values (overrides or defaults), then declare them.

        A value rcl cannot type (an empty list, ``-p NAME:=[]`` or ``NAME: []`` in a params
        file) reaches rclpy as "not set"; it is validated as given (the params file's value,
        else ``[]``), so the node refuses it with replay's words instead of starting with the
        default."""
        values, reliability = self._start_values(given, file_values)
        params = self._create_params(values)
        input_qos(reliability)  # validates
        sensor_stamp_mode(self._start_sensor_stamp())  # validates
        for spec in PARAMS:
            self._declare_one(spec, params.value(spec.name), params)
        self._declare_qos(reliability)
        self._declare_sensor_stamp()
        return params, reliability

    def _declare_one(self, spec: ParamSpec, value: Any, params: Params | None) -> None:
        self.declare_parameter(spec.name, list(value) if spec.type in (tuple, list) else value,
                               _descriptor(spec, params), ignore_override=True)

    def _declare_qos(self, reliability: str) -> None:
        self.declare_parameter(
            QOS_PARAM,
            reliability,
            ParameterDescriptor(
                description=(
                    "QoS reliability of the nox/model and nox/sensor subscriptions: "
                    "'best_effort' (default; also matches reliable publishers) or 'reliable'."
                ),
                read_only=True,
                additional_constraints="one of: best_effort, reliable",
            ),
            ignore_override=True,
        )

    def _start_sensor_stamp(self) -> Any:
        value = self._start_value(SENSOR_STAMP_PARAM)
        return SENSOR_STAMPS[0] if value is None else value

    def _declare_sensor_stamp(self) -> None:
        """``sensor_stamp``, read-only, as given (validated at configure)."""
        self.declare_parameter(
            SENSOR_STAMP_PARAM,
            self._start_sensor_stamp(),
            ParameterDescriptor(
                description=(
                    "The time of a sensor sample: 'receive' (default; when the node receives "
                    "it, on the node clock) or 'source' (the message's DDS source timestamp, "
                    "the publisher's wall clock; wall-clock nodes only)."
                ),
                read_only=True,
                additional_constraints=f"one of: {', '.join(SENSOR_STAMPS)}",
            ),
            ignore_override=True,
        )

    def _sensor_stamp_is_source(self) -> bool:
        """Whether sensor samples take their DDS source timestamp (``sensor_stamp``,
        validated); under sim time a WARN that the receive time is used instead."""
        mode = sensor_stamp_mode(self.get_parameter(SENSOR_STAMP_PARAM).value)
        if mode == "source" and self._sim:
            self.get_logger().warning(
                f"{SENSOR_STAMP_PARAM} 'source' is not used: a source timestamp is the "
                "publisher's wall clock and this node runs on /clock (use_sim_time); sensor "
                f"samples take their /clock receive time (set {SENSOR_STAMP_PARAM}:=receive, "
                "or run on the wall clock)")
            return False
        return mode == "source"

    def _start_values(self, given: Sequence[str], file_values: dict[str, Any] | None
                      ) -> tuple[dict[str, Any], str]:
        """The start-up values (overrides, params files; unknown ``-p`` names a WARN) and
        the input QoS reliability, not yet validated."""
        unknown = sorted({n for n in given if n not in SPECS and n not in NODE_ONLY_PARAMS})
        if unknown:
            # -p applies to every node of the process: a warning, not an error (a params
            # file's section for this node is checked strictly, see _setup).
            self.get_logger().warning(
                f"ignoring unknown parameter(s) {unknown_names_text(unknown)} (not declared by "
                "this node)"
            )
        values = {name: self._start_value(name) for name in SPECS}
        if not self._managed and self._start_value(AUTOSTART_PARAM) is not None:
            self.get_logger().warning(
                f"{AUTOSTART_PARAM} is ignored: it applies to the managed node only "
                "(drift-observer node --lifecycle); this node is configured and active from "
                f"its start (leave {AUTOSTART_PARAM} out, or add --lifecycle)")
        file_values = file_values or {}
        for name in SPECS:
            if values[name] is None and name in given:  # -p NAME:=[]
                values[name] = []
            elif values[name] is None and name in file_values:
                values[name] = file_values[name]
        reliability = self._start_value(QOS_PARAM)
        if reliability is None:
            reliability = "best_effort"
        return {k: v for k, v in values.items() if v is not None}, reliability

    def _check_set(self, parameters: list[Parameter]) -> str:
        """Why a set of parameters must be rejected ("" if it may go on)."""
        changes = {p.name: p.value for p in parameters if p.name in SPECS}
        for p in parameters:
            if p.name != USE_SIM_TIME:
                continue
            if not isinstance(p.value, bool):
                return (f"{USE_SIM_TIME} must be true or false (bool), got "
                        f"{type(p.value).__name__} {p.value!r}")
            if p.value != self._sim:
                return f"{USE_SIM_TIME} {_READ_ONLY_AFTER_START} (restart the node with -p " \
                       f"{USE_SIM_TIME}:={'true' if p.value else 'false'})"
        if not changes:
            return ""
        if not self._configured:  # unconfigured managed node: validated as configure will
            current = {name: self.get_parameter(name).value for name in SPECS}
            aside = {k: v for k, v in self._undeclarable.items() if k not in changes}
            try:
                Params.create(**{**current, **aside, **changes})
            except ValueError as exc:
                return str(exc)
            return ""
        try:
            new = self._live.check_update(**changes)
            if self._store is not None and new.state_file != self._live.params.state_file:
                self._store.check(new.state_file)
        except ValueError as exc:  # includes StateFileBusy (an InputError)
            return str(exc)
        except Exception as exc:  # a bug: still a rejection with a reason, never a crash
            return f"{', '.join(sorted(changes))}: cannot be applied ({exception_text(exc)})"
        return ""

    def _pre_set(self, parameters: list[Parameter]) -> list[Parameter]:
        """Coerce, then validate the whole set with the rules of core.params (before rclpy's
        own descriptor checks, so that every rejection has one wording)."""
        out = []
        for p in parameters:
            # An integer for a double (``ros2 param set ... 2``) is a double.
            if p.name in _DOUBLE_PARAMS and p.type_ == Parameter.Type.INTEGER:
                p = Parameter(p.name, Parameter.Type.DOUBLE, float(p.value))
            elif p.name in _ARRAY_PARAMS and p.type_ == Parameter.Type.INTEGER_ARRAY:
                p = Parameter(p.name, Parameter.Type.DOUBLE_ARRAY, [float(v) for v in p.value])
            out.append(p)
        reason = self._check_set(out)
        if not reason:
            return out
        return [_Rejected(p.name, self.get_parameter(p.name).value, reason)
                if self.has_parameter(p.name) else p for p in out]

    def _validate_set(self, parameters: list[Parameter]) -> SetParametersResult:
        """Return the reason :meth:`_pre_set` found (nothing is applied here)."""
        for p in parameters:
            if isinstance(p, _Rejected):
                return SetParametersResult(successful=False, reason=p.reason)
        return SetParametersResult(successful=True)

    def _apply_set(self, parameters: list[Parameter]) -> None:
        """Apply an accepted change (:meth:`_apply`). Nothing raises out of it: rclpy would
        end the node (an exception in a post-set callback leaves the executor). The set was
        checked in full by :meth:`_check_set`, so this is defence in depth."""
        try:
            self._apply(parameters)
        except Exception as exc:
            names = ", ".join(sorted(p.name for p in parameters))
            self.get_logger().error(f"parameters {names} not applied: "
                                    f"{exception_text(exc)}")

    def _apply(self, parameters: list[Parameter]) -> None:
        """Apply an accepted change from the next step on; θ̂ is kept. Only real changes
        are logged (``param load`` of a dump sets every parameter to its value)."""
        changes = {p.name: p.value for p in parameters if p.name in SPECS}
        for name in changes:
            self._undeclarable.pop(name, None)
        if not changes or not self._configured:  # configure takes the current values
            return
        old = self._live.params
        params = self._live.update(**changes)  # checked by _check_set: cannot fail
        if params.state_file != old.state_file and self._store is not None:
            try:
                self._store.set_path(params.state_file)
            except StateFileBusy as exc:  # taken between the check and now
                self.get_logger().error(f"{exc}: checkpoints keep going to {old.state_file}")
            else:
                self._logged_error = StateStore.directory_missing(params.state_file)
                if self._logged_error:
                    self.get_logger().warning(self._logged_error)
                elif self._store.problem:
                    self.get_logger().warning(
                        f"state_file: {self._store.problem}: not read or written (no "
                        "persistence)")
        real = {k: params.value(k) for k in changes if params.value(k) != old.value(k)}
        if not real:
            return
        k1, k2 = self._live.observer.gain
        text = ", ".join(f"{k}={v!r}" for k, v in real.items())
        self.get_logger().info(
            f"parameters changed: {text} -> d={params.delay_steps} k1={k1:.6g} k2={k2:.6g}"
        )
