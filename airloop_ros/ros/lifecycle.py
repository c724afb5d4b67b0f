"""The managed (lifecycle) mode both nodes share: ROS 2's node state machine, as Nav2 bringup drives it.

- ``configure``: the node builds its work (the loop-closure node loads its state, the backend its
  graph) and creates its topics, services and timers. A failure leaves it unconfigured, with
  nothing half-built, and the error in the log; configure may be tried again.
- ``activate``: inputs are processed and outputs published. ``deactivate``: inputs are counted
  (``inputs_while_inactive``), not processed; outputs of work still in flight are counted
  (``outputs_while_inactive``), not published; the subclass stops its background work.
- ``cleanup``: the subclass saves (state file / graph folder), then everything configure made
  is released. ``shutdown`` (and destroying the node) releases with the final save.

Unmanaged (``lifecycle.managed`` false, the default) the node configures and activates itself at
construction and raises what configure raised, so a bad parameter still fails the start.
"""

from __future__ import annotations

from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn

__all__ = ["ManagedNode"]

_ENTITY_KINDS = ("publisher", "subscription", "service", "timer")


class ManagedNode(LifecycleNode):
    """Subclasses implement :meth:`_build` (create the work and its ROS entities), :meth:`_release`
    (stop the work; ``final_save`` as at shutdown), :meth:`_save` (cleanup's save) and may override
    :meth:`_set_active`. ``self._configured`` / ``self._active`` say where the node stands."""

    def __init__(self, node_name: str, **kwargs):
        super().__init__(node_name, **kwargs)
        self._configured = False
        self._active = False
        self._configure_error: Exception | None = None
        self._entities: list = []   # (kind, entity) configure created, destroyed by cleanup

    # ------------------------------------------------------------ subclass hooks
    def _build(self) -> None:
        raise NotImplementedError

    def _release(self, final_save: bool) -> None:
        raise NotImplementedError

    def _save(self) -> None:
        raise NotImplementedError

    def _set_active(self, on: bool) -> None:
        """Start (``on``) or stop background work (training, say) with activate / deactivate."""

    def _count(self, name: str) -> None:
        """Count ``inputs_while_inactive`` / ``outputs_while_inactive`` where the node's counters live."""
        raise NotImplementedError

    # ------------------------------------------------------------ unmanaged start
    def _bring_up(self) -> None:
        self._configure_error = None
        if self.trigger_configure() != TransitionCallbackReturn.SUCCESS or \
                self.trigger_activate() != TransitionCallbackReturn.SUCCESS:
            self._teardown(final_save=False)
            super().destroy_node()   # no half-built node left in the context
            raise self._configure_error or RuntimeError(f"{self.get_name()} failed to activate")

    # ------------------------------------------------------------ transitions
    def on_configure(self, state) -> TransitionCallbackReturn:
        before = {kind: set(map(id, getattr(self, f"{kind}s"))) for kind in _ENTITY_KINDS}
        try:
            try:
                self._build()
                self._configured = True
            finally:
                for kind in _ENTITY_KINDS:
                    self._entities += [(kind, e) for e in getattr(self, f"{kind}s") if id(e) not in before[kind]]
        except Exception as exc:
            self._configure_error = exc
            self._teardown(final_save=False, force=True)
            self.get_logger().error(f"configure failed: {type(exc).__name__}: {exc}")
            return TransitionCallbackReturn.FAILURE
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state) -> TransitionCallbackReturn:
        self._active = True
        self._set_active(True)
        return TransitionCallbackReturn.SUCCESS

    def on_deactivate(self, state) -> TransitionCallbackReturn:
        self._active = False
        self._set_active(False)
        return TransitionCallbackReturn.SUCCESS

    def on_cleanup(self, state) -> TransitionCallbackReturn:
        try:
            self._save()
        except Exception as exc:
            self.get_logger().error(f"cleanup: saving failed: {type(exc).__name__}: {exc}")
            return TransitionCallbackReturn.FAILURE
        self._teardown(final_save=False)
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state) -> TransitionCallbackReturn:
        self._teardown(final_save=True)
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state) -> TransitionCallbackReturn:
        self._teardown(final_save=True)
        return TransitionCallbackReturn.SUCCESS

    def destroy_node(self):
        self._teardown(final_save=True)
        return super().destroy_node()

    def _teardown(self, final_save: bool, force: bool = False) -> None:
        self._active = False
        if self._configured or force:
            self._release(final_save)
            self._configured = False
        for kind, entity in reversed(self._entities):
            getattr(self, f"destroy_{kind}")(entity)
        self._entities = []

    # ------------------------------------------------------------ gates
    def _inactive(self) -> bool:
        """An input while not active: counted, not processed."""
        if self._active:
            return False
        if self._configured:
            self._count("inputs_while_inactive")
        return True

    def _held_output(self) -> bool:
        """An output of work still in flight after deactivate: counted, not published."""
        if self._active:
            return False
        self._count("outputs_while_inactive")
        return True
