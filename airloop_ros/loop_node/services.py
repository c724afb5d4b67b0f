"""The loop-closure node's services: ``~/begin_environment``, ``~/save_state``, ``~/load_state`` and
``~/consolidate``, each a request turned into an engine call and its result into the response.

A mixin of :class:`airloop_ros.loop_node.node.AirLoopNode` (which creates the services): it uses the node's
``engine``, its ``_service_worker`` (save, load and consolidate wait for the trainer there while the
coroutine is suspended, so the input callbacks keep running) and its logger.
"""

from __future__ import annotations

__all__ = ["NodeServices"]


class NodeServices:
    """The service callbacks of :class:`~airloop_ros.loop_node.node.AirLoopNode` (see module docstring)."""

    def _srv_begin_environment(self, req, resp):
        name = req.name.strip()
        if not name:
            resp.success, resp.message = False, "name must be non-empty"
            return resp
        try:
            out = self.engine.begin_environment(name)
            resp.success = True
            resp.previous = out["previous"]
            resp.model_version = int(out["model_version"])
            resp.message = "already in this environment" if out["unchanged"] else \
                f"now {name!r}; {out['previous']!r} is consolidated when the first keyframe of {name!r} is learned"
        except Exception as exc:
            resp.success, resp.message = False, f"{type(exc).__name__}: {exc}"
        return resp

    async def _srv_save_state(self, req, resp):
        try:
            out = await self._service_worker.run(lambda: self.engine.save_state(req.path, bool(req.include_memory)))
            resp.success, resp.path, resp.model_version = True, out["path"], int(out["model_version"])
            resp.message = f"saved model version {out['model_version']}"
            self.get_logger().info(f"state saved to {out['path']} (model version {out['model_version']})")
        except Exception as exc:
            resp.success, resp.message = False, f"{type(exc).__name__}: {exc}"
            self.get_logger().error(f"save_state failed: {resp.message}")
        return resp

    async def _srv_load_state(self, req, resp):
        try:
            out = await self._service_worker.run(lambda: self.engine.load_state(req.path))
            resp.success, resp.model_version = True, int(out["model_version"])
            resp.message = f"loaded {out['path']} (model version {out['model_version']})"
            self.get_logger().info(resp.message)
        except Exception as exc:
            resp.success, resp.message = False, f"{type(exc).__name__}: {exc}"
            resp.model_version = self.engine.learner_version()
            self.get_logger().error(f"load_state failed (state unchanged): {resp.message}")
        return resp

    async def _srv_consolidate(self, req, resp):
        try:
            out = await self._service_worker.run(lambda: self.engine.consolidate(int(req.steps)))
            resp.success = True
            resp.steps_done, resp.model_version = int(out["steps"]), int(out["model_version"])
            resp.reembedded, resp.saved = bool(out["reembedded"]), bool(out["saved"])
            resp.message = (f"{out['steps']} steps in {out['seconds']:.1f} s, model version {out['model_version']}"
                            f"{', database re-embedded' if out['reembedded'] else ''}"
                            f"{', state saved' if out['saved'] else ''}")
            self.get_logger().info(f"consolidate: {resp.message}")
        except Exception as exc:
            resp.success, resp.message = False, f"{type(exc).__name__}: {exc}"
            resp.model_version = self.engine.learner_version()
            self.get_logger().error(f"consolidate failed: {resp.message}")
        return resp
