# rclpy is only partly annotated; its untyped calls are fine here.
# mypy: disallow-untyped-calls=False
"""The managed (lifecycle) ``drift_observer`` node, ``drift-observer node --lifecycle``: the
same adapter as the plain node of :mod:`.node` (:mod:`.adapter`) on ROS 2 lifecycle
transitions. In its own module so that the plain node does not import ``rclpy.lifecycle``."""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Sequence
from typing import Any

from rcl_interfaces.msg import ParameterDescriptor
from rclpy.exceptions import InvalidParameterTypeException
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn

from ..core.params import AUTOSTART_PARAM, NODE_NAME
from .adapter import Adapter
from .endpoints import NO_PUB_EVENTS
from .parameters import override_type_error

__all__ = ["ManagedDriftObserverNode"]


class ManagedDriftObserverNode(Adapter, LifecycleNode):  # type: ignore[misc]
    """The managed (lifecycle) ``drift_observer`` node: ``drift-observer node --lifecycle``.

    It starts unconfigured; the standard services ``~/change_state``, ``~/get_state``,
    ``~/get_available_transitions`` (what ``ros2 lifecycle`` uses) drive it:

    * configure: parameters and state restore (:meth:`Adapter._configure`); an invalid
      parameter or a ``state_file`` another process holds fails the transition (ERROR log,
      the node stays unconfigured);
    * activate: inputs and outputs live (the publishers are lifecycle publishers);
    * deactivate: the steps already run published, then no step, no output, a checkpoint;
    * cleanup, shutdown: everything released (final checkpoint, the state file's lock,
      publishers, services); a configure after a cleanup starts again from the checkpoint
      and the parameters' current values.

    With the read-only parameter ``autostart:=true`` (the launch files' default) the node
    configures and activates itself at start-up, so launch files need no lifecycle event
    handlers (the XML launch format has none).
    """

    def __init__(self, node_name: str = NODE_NAME, *, params_files: Sequence[str] = (),
                 cli_params: Sequence[str] = (), **kwargs: Any) -> None:
        super().__init__(node_name, params_files=params_files, cli_params=cli_params,
                         **kwargs)
        self._active = False
        self.finalized = False
        self._starting = False
        self._failure: BaseException | None = None
        try:
            self.autostart = bool(self.declare_parameter(
                AUTOSTART_PARAM, False, ParameterDescriptor(
                    description="configure and activate at start-up (the launch files' "
                                "default); false: start unconfigured, for a lifecycle manager",
                    read_only=True)).value)
        except InvalidParameterTypeException as exc:
            self.destroy_node()
            raise ValueError(override_type_error(exc)) from None
        self._managed = True
        self._declare_early()  # declared now (ros2 param list), validated at configure
        self._watch_parameters()
        for srv in self.services:
            if srv.srv_name.endswith("/change_state"):
                srv.callback = self._refusing_invalid(srv.callback)

    def _refusing_invalid(self, handler: Callable[[Any, Any], Any]) -> Callable[[Any, Any], Any]:
        """~/change_state: rclpy 7.1 raises out of the executor on a transition the current
        state does not have (``cleanup`` while active), which would end the process and
        leave the caller without an answer; here it is refused (``success: false``, WARN)."""
        def handle(request: Any, response: Any) -> Any:
            try:
                return handler(request, response)
            except RuntimeError as exc:  # rclpy's RCLError
                t = request.transition
                self.get_logger().warning(
                    f"transition {t.label or t.id} refused: {' '.join(str(exc).split())}")
                response.success = False
                return response
        return handle

    def _new_publisher(self, msg_type: Any, topic: str) -> Any:
        return self.create_lifecycle_publisher(msg_type, topic, 10,
                                               event_callbacks=NO_PUB_EVENTS)

    def _destroy_publisher(self, pub: Any) -> None:
        self.destroy_lifecycle_publisher(pub)

    def _transition(self, what: str, action: Callable[[], None]) -> TransitionCallbackReturn:
        try:
            action()
        except (ValueError, OSError) as exc:  # StateFileBusy is a ValueError (InputError)
            self._failure = exc
            if not self._starting:  # start() raises it: one line from the command
                self.get_logger().error(f"{what} failed: {exc}")
            with contextlib.suppress(Exception):
                self._release()
            return TransitionCallbackReturn.FAILURE
        return TransitionCallbackReturn.SUCCESS

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        ret = self._transition("configure", self._configure)
        if ret == TransitionCallbackReturn.SUCCESS:
            self.get_logger().info("configured (inactive: no inputs taken, no outputs)")
        return ret

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        ret = self._transition("activate", self._activate)
        if ret != TransitionCallbackReturn.SUCCESS:
            return ret
        self._active = True
        self.get_logger().info("active")
        return super().on_activate(state)  # enables the lifecycle publishers

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._deactivate()
        self._active = False
        self.get_logger().info("deactivated (inactive: no inputs taken, no outputs)")
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._release()
        self.get_logger().info("cleaned up (unconfigured: state file released)")
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        if self._active:
            super().on_deactivate(state)
            self._active = False
        if self._configured:
            self._release()
            self.get_logger().info("shut down")
        self.finalized = True  # the process ends (nothing is left to do in this state)
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._active = False
        if self._configured:
            with contextlib.suppress(Exception):
                self._release()
        return TransitionCallbackReturn.SUCCESS

    def start(self) -> None:
        """``autostart``: configure and activate now. Raises ``ValueError`` (the reason is
        logged) if a transition fails, so the process ends as the plain node's does."""
        self._starting = True
        try:
            for trigger in (self.trigger_configure, self.trigger_activate):
                self._failure = None
                if trigger() != TransitionCallbackReturn.SUCCESS:
                    failure = self._failure
                    if isinstance(failure, ValueError):
                        raise failure
                    raise ValueError(f"{trigger.__name__.removeprefix('trigger_')} failed: "
                                     f"{failure}")
        finally:
            self._starting = False
