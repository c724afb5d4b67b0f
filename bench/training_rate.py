"""Issue 30 part 5: does the learning node keep its training schedule at 10 Hz, trainer thread vs learner process?

What it measures: per world seed, the demo's synthetic world (``airloop_ros.replay.bag_replay.render_bag``,
default the demo's first-day environments) is replayed over DDS at its real rate (10 Hz, /clock)
through ONE node, ``/airloop_learning`` with the shipped defaults for this world (the synthetic
preset ``airloop_ros/config/synthetic.yaml`` that ``make demo`` uses, training on) and its pose-graph
backend (``airloop_ros.replay.bag_replay.run_replay``), once with ``training.mode:=thread`` (the trainer thread
inside the node process) and once with ``training.mode:=process`` (the learner in a process of its
own): the two replays of a seed run back to back in this one command, the order alternating by
seed, so the modes never share the CPU. Per replay:

- training, read from ONE ``<node>: training`` diagnostics status, the first the probe receives
  after the bag's last image reached it (the end of the replay: what the node owed and did while
  the robot was driving): ``owed_steps`` (the node's ``steps_owed``: ``training.steps_per_keyframe``
  per keyframe stored), ``done_steps`` (its ``steps_owed_done``: owed steps that trained; a node
  without that key: its ``steps``, every step then being paid from the schedule, ``done_from``
  says which), ``owed_share`` = done / owed, ``paid_share`` = (done + ``steps_forgiven``, credit
  dropped beyond what a filling memory may keep owing: ``airloop_ros.pipeline.training.schedule``) / owed,
  ``unservable_steps`` (``steps_unservable``: times a due step found the memory unable to serve it, its
  credit kept), ``all_steps`` (``steps``: owed, extra
  and idle ones), ``extra_steps``, ``idle_steps``; the same after the node settled (``*_final``:
  the trainer catches up once the input stops); ``steps_per_s`` = all steps / seconds from the
  first image to the last; ``mode_reported``, ``learner_pid``, ``learner_restarts`` as the node
  reports them (null where the node has no such key: never a number the node did not give);
- drops (the node's ``inputs`` diagnostics after it settled): ``images_dropped`` = images that
  reached the node but were dropped because its worker's queue was full (``image_queue_full``)
  plus the bag's frames that never reached the node (``images_missing``: DDS, best-effort sensor
  QoS, lost while the node's executor was starved); ``verification_jobs_dropped``
  (``verification_queue_full``); ``memory_dropped`` (``memory_queue_full``); every ``dropped.*``;
- keyframe-to-candidate latency over DDS: the bench's probe subscribes to the node's image topic
  (``/camera/image_raw``, the node's sensor-data QoS) and records each image's wall arrival by
  stamp; a candidate's latency = its wall arrival at the probe - the arrival of its query image
  (``query_stamp``) at the probe (decode, queues, embedding, retrieval, verification, publication
  and the DDS hop back); p50 / p99, per seed and over all seeds' candidates;
- re-embedding lag per candidate = ``model_version`` (the model that described the query) -
  ``match_model_version`` (the model that embedded the match): the share of candidates with a lag
  above 0, its mean and max;
- per process (node, learner), sampled every 0.5 s from ``/proc/<pid>``: CPU seconds (user +
  system, ``stat``) at the last sample, i.e. over the process's life; peak RSS (``VmHWM``, MiB).
  The node is this bench's child started by ``run_replay``; the learner is the pid the node's
  training diagnostics name (process mode). A forked learner's pages shared with the node count in
  both peaks. Wall seconds of each replay.

Over seeds, under ``modes.<mode>``: ``owed_steps``, ``done_steps``, ``images_dropped``,
``verification_jobs_dropped`` (sums; ``owed_share`` of the sums), ``latency_p50_ms`` / ``latency_p99_ms`` (over every seed's
candidates together; ``latency_p99_ms_worst_seed``), ``steps_per_s`` (summed steps / summed
seconds), CPU seconds per process (sums), peak RSS per process (worst). ``default_mode`` is
``training.mode``'s shipped default for this world: the synthetic preset's where it sets one, else
``airloop_ros.settings.PARAMS``' ("thread" while the parameter does not exist). Every run happens in a ROS domain of its own (random); every process started is
stopped; work folders (bags, states, logs) are removed unless ``--keep``.

The parts: :mod:`bench.training_rate_counts` (the pure counting and aggregation),
:mod:`bench.training_rate_replay` (one replay and its row), :mod:`bench.training_rate_report` (the tables).

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.training_rate --seeds 91 92 93 --json OUT
        [--frames 500] [--envs meadow_summer,city] [--keep]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import yaml

from airloop_ros.replay.bag_replay import PRESET
from airloop_ros.settings import read_params_file
from bench.results import jsonable, write_json
from bench.seed_runs import environments, node_params, own_ros_domain, work_folder
from bench.training_rate_counts import MODES, aggregate, default_mode
from bench.training_rate_replay import NODE, run_seed
from bench.training_rate_report import table

DEFAULT_SEEDS = (91, 92, 93)   # seeds no test or other benchmark uses
DEFAULT_ENVS = "meadow_summer,city"   # the demo's first day
# frames per environment (the world's own default): a seed, both modes, took 3.7 min on the 2-core development machine
DEFAULT_FRAMES = 500


def build_doc(seeds: list[dict], config: dict, preset: dict | None = None) -> dict:
    mode, source = default_mode(preset)
    return {"bench": "training_rate", "config": config, "default_mode": mode, "default_mode_source": source,
            "modes": {m: aggregate([s["modes"][m] for s in seeds]) for m in MODES}, "seeds": seeds,
            "wall_s": round(sum(s["wall_s"] for s in seeds), 1)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.training_rate", description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=list(DEFAULT_SEEDS),
                    help="world seeds (the issue's result needs at least 3)")
    ap.add_argument("--frames", type=int, default=DEFAULT_FRAMES, help="frames per environment (10 Hz)")
    ap.add_argument("--envs", default=DEFAULT_ENVS, help="comma-separated environments (default: the demo's "
                                                         "first day)")
    ap.add_argument("--json", default=None, help="write the results here (atomically)")
    ap.add_argument("--keep", action="store_true", help="keep the work folders (bags, states, logs)")
    ap.add_argument("--node-param", action="append", default=[], metavar="KEY:=VALUE",
                    help="a node parameter over the preset for both modes (e.g. a heavier training step: "
                         "model.freeze_stages:=5); repeatable")
    args = ap.parse_args(argv)
    extra = node_params(ap, args.node_param, yaml.safe_load)
    envs = environments(ap, args.seeds, args.envs, args.frames, "--frames")
    if len(args.seeds) < 3:
        print(f"note: {len(args.seeds)} seed(s); the issue's result asks for at least 3", flush=True)
    domain = own_ros_domain()
    p = read_params_file(PRESET)
    spk = float(p["training.steps_per_keyframe"])
    preset = dict(p, preset_name=str(PRESET.relative_to(PRESET.parents[2])))
    mode, source = default_mode(preset)
    print(f"load average at start {os.getloadavg()}; ROS_DOMAIN_ID {domain}; "
          f"default training.mode {mode!r} ({source}); steps_per_keyframe {spk}", flush=True)
    t0 = time.monotonic()
    seeds = []
    for i, seed in enumerate(args.seeds):
        with work_folder("bench_training_rate", seed, args.keep) as work:
            seeds.append(run_seed(i, seed, envs, args.frames, work, spk, extra))
        print(f"[seed {seed}] done in {seeds[-1]['wall_s']} s", flush=True)
    config = {"seeds": args.seeds, "envs": envs, "frames_per_env": args.frames, "rate_hz": 10.0,
              "node": NODE, "preset": str(PRESET.relative_to(PRESET.parents[2])),
              "node_params": {m: {**extra, "training.mode": m} for m in MODES}, "steps_per_keyframe": spk,
              "omp_num_threads": os.environ.get("OMP_NUM_THREADS"), "cpus": os.cpu_count(),
              "argv": sys.argv[1:] if argv is None else list(argv)}
    doc = build_doc(seeds, config, preset)
    print()
    print(table(doc))
    print(f"\ntotal {time.monotonic() - t0:.0f} s")
    if args.json:
        write_json(args.json, jsonable(doc))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
