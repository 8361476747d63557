# rclpy is only partly annotated; its untyped calls are fine here.
# mypy: disallow-untyped-calls=False
"""The node's persistence: θ̂ (and the drift map, the drift_std state) restored from
``state_file`` at configure, checkpointed while it runs and at the end
(:mod:`drift_observer.io.persistence`)."""

from __future__ import annotations

from ..core.params import Params
from ..core.pipeline import MapConfig
from ..io.map_file import load_map
from ..io.persistence import LoadResult, StateStore, copy_aside
from .adapter_state import AdapterState
from .live import LiveObserver

__all__ = ["NodeCheckpoint"]


class NodeCheckpoint(AdapterState):
    """The persistence part of the node adapter (:class:`~.adapter.Adapter`)."""

    def _open_state(self, params: Params) -> None:
        """The state file opened (locked) and restored; the ROS-free core made from it,
        with its drift_std state and drift map (:meth:`_start_map`)."""
        log = self.get_logger()
        self._store = StateStore(params.state_file, params.drift_bound)
        # A missing directory is said once, here; checkpoints then fail with the same words
        # (not logged again) until it exists.
        self._logged_error = StateStore.directory_missing(params.state_file)
        if self._logged_error:
            log.warning(self._logged_error)
        restored = self._restore()
        self._live = LiveObserver(params, initial_drift=restored.drift, sim_time=self._sim)
        if restored.status == "ok" and not self._live.pipeline.restore_drift_std(
                restored.extra.get("drift_std")):
            log.info("drift_std starts again (the checkpoint has none for this a, "
                     "noise_ratio and pole grid)")
        self._start_map(params, restored)

    def _restore(self) -> LoadResult:
        store = self._store
        assert store is not None
        if not store.path:
            return LoadResult("missing")
        log = self.get_logger()
        result = store.load()  # StateFileBusy: another node holds it
        if store.read_only:  # a read-only or full disk: restored, not written
            log.warning(f"state_file {store.path}: {store.read_only}; its checkpoint is read, "
                        "none is written until the disk takes writes")
        if store.removed_orphans:
            log.info(f"removed {len(store.removed_orphans)} orphan temporary file(s) of a "
                     f"killed checkpoint writer beside {store.path}")
        if result.status == "ok":
            log.info(f"restored drift {result.drift:g} ppm from {store.path}")
            return result
        if result.status == "corrupt":
            where = f"kept aside as {result.moved_to}" if result.moved_to else "left in place"
            log.warning(
                f"state file {store.path} is corrupt ({result.reason}); {where}; "
                "starting from initial_drift"
            )
        elif result.status == "unusable":
            log.warning(f"state_file: {result.reason}: not read or written (no persistence)")
        else:
            log.info(f"no checkpoint at {store.path} yet; starting from initial_drift")
        return result

    def _start_map(self, params: Params, restored: LoadResult) -> None:
        """The map to start from (with ``drift_map.enabled``): the checkpoint's, else
        ``drift_map.file``, else empty. A checkpoint map on another grid (or corrupt) is
        copied aside with a WARN; a ``drift_map.file`` that cannot be used is a WARN. Either
        way the node runs (with the next source, or an empty map)."""
        pipe = self._live.pipeline
        if pipe.learner is None:
            return
        log = self.get_logger()
        store = self._store
        assert store is not None
        data = restored.extra.get("drift_map") if restored.status == "ok" else None
        if data is not None:
            try:
                pipe.restore_map(data)
            except ValueError as exc:
                aside = copy_aside(store.path, "map-aside")
                where = f"copied aside as {aside}" if aside else "could not be copied aside"
                log.warning(f"state file {store.path}: its drift map is not used ({exc}); "
                            f"{where}")
            else:
                log.info(f"restored the drift map ({int(pipe.learner.map.learned.sum())} "
                         f"node(s) learned) from {store.path}")
                return
        if not params.drift_map_file:
            return
        try:
            dm = load_map(MapConfig.from_params(params), params.drift_map_file)
        except ValueError as exc:  # one line naming the file (safe_read, map_file)
            log.warning(f"drift_map.file: {exc}; starting with an empty map")
        except OSError as exc:
            log.warning(f"drift_map.file {params.drift_map_file}: cannot read: "
                        f"{exc.strerror or exc}; starting with an empty map")
        else:
            pipe.restore_map({"map": dm.to_dict()})
            log.info(f"drift map from {params.drift_map_file} "
                     f"({int(dm.learned.sum())} node(s) learned)")

    def checkpoint(self, force: bool = False) -> bool:
        """Write θ̂ to ``state_file`` if set (and changed, unless ``force``)."""
        store = self._store
        assert store is not None
        p = self._live.params
        state = self._live.pipeline.to_checkpoint()
        extra = {"a": p.a, "tau": p.tau, "noise_ratio": p.noise_ratio, "node": self._fqn,
                 "drift_std": state["drift_std"]}
        if "drift_map" in state:
            extra["drift_map"] = state["drift_map"]
        # With the map the state changes even while θ̂ does not (it is learning).
        written = store.save(self._live.drift, extra, force=force or self._map_on)
        if store.last_error != self._logged_error:  # say each problem once, and its end
            if store.last_error:
                self.get_logger().warning(store.last_error)
            else:
                self.get_logger().info(f"checkpoints written again to {store.path}")
            self._logged_error = store.last_error
        return written

    def close(self) -> None:
        """Final checkpoint and release of the state file; call before ``destroy_node``."""
        store = self._store
        if store is None:
            return
        if self.checkpoint(force=True):
            self.get_logger().info(
                f"checkpoint written: drift {self._live.drift:g} ppm -> {store.path}"
            )
        store.close()
