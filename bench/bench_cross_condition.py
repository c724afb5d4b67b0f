"""Can the geometric verifier match the meadow across conditions? Summer keyframes vs winter, fog, night.

For world seed ``--seed``: every 2nd of the first ``--frames`` summer frames is a map keyframe; every
6th frame of each other meadow environment (the same layout, another condition) whose ground-truth
pose is within ``--max-dist`` m and ``--max-yaw`` deg of a map keyframe is verified against that
keyframe (a true pair), and against ``--wrong`` map keyframes drawn at random among those at least
``--wrong-dist`` m away (wrong pairs). meadow_summer against itself (a later stretch) is the control.

``--mode``:
- ``features``: the node's verifier with its defaults (features ``--features``, RGB-D PnP);
- ``depth``: depth geometry alone (``verification.depth_registration``: point-to-plane ICP between
  the keyframes' depth clouds);
- ``both``: the node's verifier with depth clouds in the features, so the depth registration is
  its fallback when the feature path finds too few matches or inliers.

Printed per condition: true pairs, their outcomes (accepted or the rejection reason), how many
accepted are correct (within 0.5 m and 5 deg of the ground-truth relative pose), wrong pairs and
their outcomes (every accepted wrong pair is a false accept), the median time per verification, and
the median NEES of the correct metric poses (the covariance's calibration: 5.3 if it fits).

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.bench_cross_condition [--seed 5] [--features orb|sift]
        [--mode features|depth|both] [--wrong 2]
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
import time

import cv2
import numpy as np

from airloop_core.geometry import matrix_rotation_angle_deg, pose_to_matrix, relative_pose
from airloop_core.groundtruth import pose_differences
from airloop_core.verification.depth_registration import RegistrationConfig, depth_samples, register
from airloop_core.verification.features import FeatureConfig, FeatureExtractor
from airloop_core.verification.frames import OPTICAL_BODY_T_CAMERA, camera_to_body
from airloop_core.verification.verifier import Verifier, VerifierConfig
from bags_tools.synth import world
from bags_tools.synth.mounting import MOUNT
from bench.results import write_text

CONDITIONS = ("meadow_summer", "meadow_fog", "meadow_night", "meadow_winter")


# --dump: every statistic the registration judges by, of every pair, with the gates open
OPEN = RegistrationConfig(min_constraint=1e-12, min_overlap=0.0, min_balanced_overlap=0.0, max_free_space_violation=1.0)


class _Depth:
    """--mode depth: the registration alone, in the verifier's body-frame convention."""

    def __init__(self, config=None):
        self.config = config
        self.accepted, self.reason, self.T, self.mode, self.reg = False, "", None, "depth", None

    def verify(self, q, m, K, size):
        reg = register(q, m, K, size, self.config)
        self.accepted, self.reason, self.reg = reg.accepted, reg.reason, reg
        cov = np.eye(6) if reg.covariance is None else reg.covariance * VerifierConfig().depth_covariance_scale
        self.T, self.covariance = camera_to_body(reg.T_t_s, cov, OPTICAL_BODY_T_CAMERA)
        return self


def _pose_error(T_est, pose_match, pose_query):
    gt = pose_to_matrix(relative_pose(pose_match, pose_query))
    return (float(np.linalg.norm(T_est[:3, 3] - gt[:3, 3])), matrix_rotation_angle_deg(gt[:3, :3].T @ T_est[:3, :3]))


def _nees(T_est, cov, pose_match, pose_query) -> float:
    """e^T cov^-1 e of the right-perturbation error T_true = T_est Exp(e) (chi-square, 6 DoF, if cov fits)."""
    D = np.linalg.inv(T_est) @ pose_to_matrix(relative_pose(pose_match, pose_query))
    e = np.r_[D[:3, 3], cv2.Rodrigues(D[:3, :3])[0].ravel()]
    return float(e @ np.linalg.solve(cov, e))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_cross_condition", description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--features", choices=("orb", "sift"), default="orb")
    ap.add_argument("--mode", choices=("features", "depth", "both"), default="features")
    ap.add_argument("--frames", type=int, default=240)
    ap.add_argument("--max-dist", type=float, default=1.5)
    ap.add_argument("--max-yaw", type=float, default=20.0)
    ap.add_argument("--wrong", type=int, default=2, help="wrong pairs per query")
    ap.add_argument("--wrong-dist", type=float, default=8.0)
    ap.add_argument("--conditions", nargs="+", default=list(CONDITIONS), choices=CONDITIONS)
    ap.add_argument("--dump", default=None, help="--mode depth: JSON lines of every pair's registration "
                                                 "statistics, registered with the acceptance gates open")
    args = ap.parse_args(argv)
    if args.dump and args.mode != "depth":
        ap.error("--dump needs --mode depth")
    dump = [] if args.dump else None   # JSON lines, written at the end
    fcfg = FeatureConfig(kind=args.features, cloud_points=1024 if args.mode == "both" else 0)
    fx = FeatureExtractor(fcfg)
    keyframes = list(world.generate(args.seed, ["meadow_summer"], args.frames))[::2]
    K, size = keyframes[0].K, keyframes[0].depth.shape
    if args.mode == "depth":
        feats = [depth_samples(r.depth) for r in keyframes]
        ver = _Depth(OPEN if dump is not None else None)
        check = lambda q, m: ver.verify(q, m, K, size)  # noqa: E731
        describe = lambda r: depth_samples(r.depth)  # noqa: E731
    else:
        feats = [fx.extract(r.image, r.depth) for r in keyframes]
        v = Verifier()
        check = lambda q, m: v.verify(q, m, K)  # noqa: E731
        describe = lambda r: fx.extract(r.image, r.depth)  # noqa: E731
    # the camera's own poses: the default mounting the verifier and _Depth use describes them
    poses = np.array([MOUNT.camera_pose(r.pose) for r in keyframes])
    rng = np.random.default_rng(args.seed)
    print(f"seed {args.seed}, mode {args.mode}, features {args.features}, {len(keyframes)} map keyframes", flush=True)
    for cond in args.conditions:
        true_out, wrong_out, modes = collections.Counter(), collections.Counter(), collections.Counter()
        pairs = correct = n_wrong = 0
        times, nees = [], []
        for r in list(world.generate(args.seed, [cond], args.frames, start_stamp=2e9))[1::6]:
            qp = MOUNT.camera_pose(r.pose)
            d, dyaw = pose_differences(poses, qp)
            q = describe(r)
            m = int(np.argmin(d + 0.05 * dyaw))
            if d[m] <= args.max_dist and dyaw[m] <= args.max_yaw:
                pairs += 1
                t0 = time.perf_counter()
                res = check(q, feats[m])
                times.append(time.perf_counter() - t0)
                true_out["accepted" if res.accepted else res.reason] += 1
                T = res.T if args.mode == "depth" else res.T_match_query
                te, re = _pose_error(T, poses[m], qp) if T is not None else (np.inf, np.inf)
                if res.accepted:
                    correct += int(te < 0.5 and re < 5.0)
                    modes[res.mode] += 1
                    if te < 0.5 and re < 5.0 and res.mode in ("rgbd", "depth"):
                        nees.append(_nees(T, res.covariance, poses[m], qp))
                _dump(dump, cond, "true", res, te, re, d[m])
            far = np.nonzero(d >= args.wrong_dist)[0]
            for w in rng.choice(far, min(args.wrong, len(far)), replace=False):
                n_wrong += 1
                t0 = time.perf_counter()
                res = check(q, feats[int(w)])
                times.append(time.perf_counter() - t0)
                wrong_out["accepted" if res.accepted else res.reason] += 1
                _dump(dump, cond, "wrong", res, np.inf, np.inf, d[int(w)])
        print(f"{cond}: true pairs {pairs}, {dict(true_out)}, correct {correct}, accepted by {dict(modes)} | "
              f"wrong pairs {n_wrong}, {dict(wrong_out)}, false accepts {wrong_out['accepted']} | "
              f"median {1000 * np.median(times):.0f} ms per verification | NEES of the correct ones: median "
              f"{np.median(nees) if nees else float('nan'):.1f} (chi-square 6 DoF: 5.3)", flush=True)
    if dump is not None:
        write_text(args.dump, "".join(dump))
    return 0


def _dump(lines, cond, kind, res, te, re, dist):
    if lines is None:
        return
    g = res.reg
    lines.append(json.dumps({"condition": cond, "pair": kind, "distance_m": round(float(dist), 2), "reason": g.reason,
                        "inliers": g.inliers, "overlap": g.overlap, "balanced_overlap": g.balanced_overlap,
                        "constraint": g.constraint, "violation": g.free_space_violation, "rmse_m": g.rmse_m, "t_err_m": min(te, 1e9),
                        "r_err_deg": min(re, 1e9)}) + "\n")


if __name__ == "__main__":
    sys.exit(main())
