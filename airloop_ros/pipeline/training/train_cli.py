"""``airloop-train STATE --steps N``: consolidate a saved node state offline (the robot is parked).

    airloop-train /data/airloop/state.ckpt --steps 300 [--params-file airloop_ros/config/synthetic.yaml]
        [--out /data/airloop/state_consolidated.ckpt]

Loads the state the node saved (with its memory: ``~/save_state`` with ``include_memory``, or
``autosave_include_memory``), trains ``--steps`` steps on that memory, re-embeds the keyframe
database with the new model and writes the state back atomically (to ``--out``, default over
STATE): the next ``airloop_node`` started from it searches with the consolidated descriptor.
``--params-file`` is the parameter file the node ran with (its learner settings must agree with
the state's, as at a node start). :meth:`airloop_ros.pipeline.training.trainer.Trainer.consolidate` does the work, the
same code path as the node's idle consolidation and its ``~/consolidate`` service.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

__all__ = ["main"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="airloop-train", description=__doc__.split("\n")[0])
    ap.add_argument("state", help="node state file (airloop_node state_path)")
    ap.add_argument("--steps", type=int, required=True, help="training steps on the saved memory")
    ap.add_argument("--params-file", default=None, help="the node's ROS parameter file (default: the defaults)")
    ap.add_argument("--out", default=None, help="where to write the consolidated state (default: over STATE)")
    args = ap.parse_args(argv)
    if args.steps < 0:
        ap.error(f"--steps must be >= 0, got {args.steps}")
    if not os.path.isfile(args.state):
        ap.error(f"no state file {args.state}")
    from airloop_ros.pipeline.engine import Engine
    from airloop_ros.settings import defaults, read_params_file

    params = read_params_file(args.params_file) if args.params_file else defaults()
    out = os.path.abspath(args.out or args.state)
    # the user names both files: no state directory to keep them in
    params.update({"state_path": os.path.abspath(args.state), "load_on_start": True, "autosave_period_s": 0.0,
                   "state.allow_any_path": True, "training.mode": "thread"})   # no threads: it runs here
    engine = Engine(params)
    try:
        if engine.trainer.learner.memory is None or len(engine.trainer.learner.memory) == 0:
            print(f"airloop-train: {args.state} holds no training memory (save it with include_memory): "
                  "nothing to train on", file=sys.stderr)
            return 2
        result = engine.trainer.consolidate(args.steps, save=False)
        engine.trainer.save(out, include_memory=True)
        result["saved"] = True
    finally:
        engine.stop(final_save=False)
    print(json.dumps({"state": out, **result}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
