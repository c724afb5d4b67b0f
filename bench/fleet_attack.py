"""A fleet attack of any size against the store's byte bound, and a forged flood against a keyed fleet.

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.fleet_attack [--keyframes 3000] [--features 20000]
        [--robots 16] [--max-mib 64] [--json OUT]

Two parts, each in this process, through real CDR (``rclpy.serialization``) as DDS delivers a
message, into the node's :class:`airloop_ros.fleet.sharing.FleetStore`:

- ``bytes``: an unauthenticated fleet (anyone can claim any robot id) fed ``--keyframes``
  keyframes of ``--features`` ORB features each (the largest a message may carry), spread over
  ``--robots`` claimed robot ids, with ``fleet.max_mib`` = ``--max-mib`` and the per-robot bound a
  quarter of it. Reported: the stored bytes, the peak RSS growth over the run (``ru_maxrss``) and
  that growth minus the bound (the target: at most 50 MiB).
- ``forged``: a keyed fleet receiving one honest robot's signed keyframes, each followed by ten
  hostile messages (unsigned, signed with another key, a replay of a genuine one, a genuine one
  with one byte changed, a spoofed new session). Reported: hostile refused / sent, honest stored
  / sent.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys

import numpy as np

from bench.results import write_json


def _peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _features(n: int, seed: int):
    from airloop_core.verification import LocalFeatures

    rng = np.random.default_rng(seed)
    kp = (rng.random((n, 2)) * [639, 479]).astype(np.float32)
    return LocalFeatures("orb", kp, rng.integers(0, 256, (n, 32), dtype=np.uint8), (480, 640),
                         rng.uniform(0.5, 20, n).astype(np.float32), rng.integers(0, 256, (n, 3), dtype=np.uint8),
                         np.array([128, 128, 128], np.float32))


def _kf(robot: str, kid: int, session: int, dim: int, family: str, features=None, K=None):
    from airloop_ros.fleet.wire import SharedKeyframe

    d = np.random.default_rng(kid).normal(size=dim).astype(np.float32)
    return SharedKeyframe(robot, session, kid, 1_700_000_000_000_000_000 + kid * 10**8, "camera", "meadow", family,
                          1, d / np.linalg.norm(d), features, K)


def bytes_attack(args) -> dict:
    from airloop_msgs.msg import SharedKeyframe as Msg
    from rclpy.serialization import deserialize_message, serialize_message

    from airloop_ros.fleet.sharing import FleetStore
    from airloop_ros.fleet.wire import encode
    from airloop_ros.ros.stats import Stats

    dim, family = 1024, "efficientnet_lite0-d1024-120x160-0123456789abcdef"
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    bound = int(args.max_mib * 2**20)
    store = FleetStore("receiver", dim, family, stats=Stats(), max_per_robot=10**7, max_robots=10**4,
                       max_bytes_per_robot=bound // 4, max_bytes=bound)
    feats = _features(args.features, 0)
    wire = serialize_message(encode(_kf("robot0", 0, 1, dim, family, feats, K), Msg()))
    before = _peak_mib()
    for k in range(args.keyframes):
        m = deserialize_message(wire, Msg)
        m.robot_id, m.keyframe_id, m.session = f"robot{k % args.robots}", k, 1
        store.receive(m)
    grown = _peak_mib() - before
    v = store.view()
    return {"keyframes_sent": args.keyframes, "features_per_keyframe": args.features, "robots": args.robots,
            "message_kib": round(len(wire) / 1024, 1), "bound_mib": args.max_mib,
            "stored_mib": round(v["fleet_bytes"] / 2**20, 1), "stored_keyframes": sum(v["fleet_robots"].values()),
            "evicted": store.stats.counts().get("fleet_evicted", 0),
            "peak_rss_growth_mib": round(grown, 1), "growth_minus_bound_mib": round(grown - args.max_mib, 1)}


def forged_flood(n_honest: int = 300) -> dict:
    from airloop_msgs.msg import SharedKeyframe as Msg
    from rclpy.serialization import deserialize_message, serialize_message

    from airloop_ros.fleet.auth import sign
    from airloop_ros.fleet.sharing import FleetStore
    from airloop_ros.fleet.wire import encode
    from airloop_ros.ros.stats import Stats

    dim, family, key = 64, "tiny-d64-60x80-0123456789abcdef", b"fleet-bench-key-0123456789"
    rx = FleetStore("receiver", dim, family, stats=Stats(), key=key)
    tx = FleetStore("robot2", dim, family, stats=Stats(), key=key, session=7)
    out = []
    tx.on_share = out.append
    cdr = lambda m: deserialize_message(serialize_message(m), Msg)  # noqa: E731
    rng = np.random.default_rng(1)
    genuine, hostile, refused = [], 0, 0
    for k in range(n_honest):
        tx._share(_kf("robot2", k, 7, dim, family))
        m = cdr(tx.to_message(out[-1], Msg()))
        genuine.append(m)
        rx.receive(m)
        for j in range(10):
            kind = j % 5
            if kind == 0:
                bad = cdr(encode(_kf("robot2", k + 1, 7, dim, family), Msg()))                      # unsigned
            elif kind == 1:
                bad = cdr(encode(_kf("robot2", 2**64 - 1, 7, dim, family), Msg()))
                sign(b"not-the-fleet-key-0123", bad)                                              # another key
            elif kind == 2:
                bad = genuine[int(rng.integers(len(genuine)))]                                    # a replay
            elif kind == 3:
                bad = cdr(tx.to_message(out[-1], Msg()))
                bad.model_version += 1                                                            # tampered
            else:
                bad = cdr(encode(_kf("robot2", 0, int(rng.integers(1, 2**63)), dim, family), Msg()))  # new session
            hostile += 1
            refused += not rx.receive(bad)
    c, d = rx.stats.counts(), rx.stats.drops()
    return {"honest_sent": n_honest, "honest_stored": c.get("fleet_keyframes", 0), "hostile_sent": hostile,
            "hostile_refused": refused, "refused_by_reason": d, "robot_restarts": c.get("fleet_robot_restarts", 0)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.fleet_attack", description=__doc__.split("\n")[0])
    ap.add_argument("--keyframes", type=int, default=3000)
    ap.add_argument("--features", type=int, default=20000)
    ap.add_argument("--robots", type=int, default=16)
    ap.add_argument("--max-mib", type=float, default=64.0)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    if args.keyframes < 1 or args.robots < 1 or not args.max_mib > 0 or not 0 < args.features <= 20000:
        ap.error("--keyframes and --robots must be >= 1, --max-mib > 0, --features in 1..20000")
    out = {"args": vars(args), "bytes": bytes_attack(args), "forged": forged_flood()}
    print(json.dumps(out, indent=1))
    if args.json:
        write_json(args.json, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
