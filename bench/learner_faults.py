"""Issue 30's fault target: the learner process killed again and again while the node runs at 10 Hz.

One world seed of the synthetic world (``airloop_ros.replay.bag_replay.render_bag``) is replayed over DDS at its
real rate through the learning node with the shipped defaults for this world (the synthetic preset,
as ``make demo``) and ``training.mode:=process``; ``--every`` seconds after each learner
appears (each new learner gets that long to work), the bench reads the learner's pid from the
node's training diagnostics and sends it SIGKILL, ``--kills`` times. What it reports (``bench.training_rate``'s row for the replay, plus):
kills sent, the node's ``learner_restarts``, ``learner_keyframes_lost``, the distinct learner pids
seen, and whether the node served throughout: images dropped, verification jobs dropped,
candidates, latency, the training status's level at the end.

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.learner_faults --seed 94 --kills 10 --every 12 --json OUT
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import threading
import time

from airloop_ros.replay.bag_replay import render_bag, run_replay
from bench.results import write_json
from bench.seed_runs import own_ros_domain, work_folder
from bench.training_rate_counts import training_counts
from bench.training_rate_replay import NODE, Collector, mode_row


class Killer:
    """Sends SIGKILL to the learner the node's diagnostics name, every ``every`` seconds, ``kills`` times."""

    def __init__(self, col: Collector, kills: int, every: float):
        self.col, self.kills, self.every = col, kills, every
        self.sent: list[dict] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="learner-killer", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(10)

    def _run(self) -> None:
        last_pid, seen, since = None, None, 0.0
        while not self._stop.wait(0.1) and len(self.sent) < self.kills:
            pid = training_counts(self.col.latest_training())["learner_pid"]
            if not pid or pid == last_pid:
                continue   # not (re)started yet
            if pid != seen:
                seen, since = pid, time.monotonic()   # a new learner: it gets ``every`` seconds of work first
            if time.monotonic() - since < self.every:
                continue
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                continue
            last_pid = pid
            self.sent.append({"pid": pid, "t": round(time.monotonic(), 2)})
            print(f"[learner_faults] kill {len(self.sent)}: SIGKILL to learner pid {pid}", flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.learner_faults", description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=94)
    ap.add_argument("--envs", default="meadow_summer,city")
    ap.add_argument("--frames", type=int, default=1000, help="frames per environment")
    ap.add_argument("--kills", type=int, default=10)
    ap.add_argument("--every", type=float, default=12.0, help="seconds between kills")
    ap.add_argument("--json", required=True)
    ap.add_argument("--keep", action="store_true")
    args = ap.parse_args(argv)
    if args.kills < 1 or args.every <= 0 or args.frames < 1:
        ap.error("--kills, --every and --frames must be positive")
    own_ros_domain(keep_set=True)
    with work_folder("airloop_learner_faults", args.seed, args.keep) as work:
        envs = args.envs.split(",")
        gt, _ = render_bag(work / "bag", args.seed, envs, args.frames)
        (work / "run").mkdir()
        col = Collector()
        killer = Killer(col, args.kills, args.every)
        col.start()
        killer.start()
        t0 = time.monotonic()
        try:
            res = run_replay(work / "run", work / "bag", {NODE: True}, n_images=len(gt),
                             node_extra={"training.mode": "process"}, relay=col.relay,
                             on_candidate=col.on_candidate, log=lambda s: print(f"[learner_faults] {s}", flush=True))
        finally:
            killer.stop()
            col.stop()
        row = mode_row(args.seed, "process", len(gt), col, res, time.monotonic() - t0, 0.0)
        final = training_counts(col.latest_training())
        out = {"seed": args.seed, "envs": envs, "frames": len(gt), "kills_sent": len(killer.sent),
               "kills": killer.sent, "learner_restarts": final["learner_restarts"],
               "learner_keyframes_lost": final["learner_keyframes_lost"],
               "every_restart_recovered": final["learner_restarts"] == len(killer.sent) and bool(final["learner_pid"]),
               "replay": {k: v for k, v in row.items() if k not in ("latencies_ms", "reembed_lags")}}
        write_json(args.json, out)
        print(json.dumps({k: out[k] for k in ("kills_sent", "learner_restarts", "learner_keyframes_lost",
                                              "every_restart_recovered")}
                         | {k: row[k] for k in ("images_dropped", "verification_jobs_dropped", "candidates",
                                                "latency_p99_ms", "owed_steps", "done_steps")}), flush=True)
        return 0


if __name__ == "__main__":
    raise SystemExit(main())
