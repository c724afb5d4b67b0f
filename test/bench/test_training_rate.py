"""bench.training_rate and its parts (_counts, _replay, _report): the image stamp read from raw CDR, latency
pairing, percentiles, re-embedding lag, the training counters (null where the node has none), drops, the
end-of-replay status, /proc sampling of a real child process, one replay's row and the aggregation over seeds
into the fixed JSON keys; then one short real run of the command over DDS (both modes, one seed)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import pytest

from airloop_ros.replay.bag_replay import ReplayResult
from bench import training_rate as T
from bench import training_rate_counts as C
from bench import training_rate_replay as R
from bench import training_rate_report as P
from bench.process_stat import child_pid
from bench.results import jsonable


# --------------------------------------------------------------------------- stamps from raw CDR
def test_header_stamp_is_read_from_a_really_serialized_image():
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import Image

    m = Image()
    m.header.stamp.sec, m.header.stamp.nanosec = 1_700_000_123, 456_789_012
    m.header.frame_id = "camera"
    m.height, m.width, m.encoding, m.step = 2, 3, "rgb8", 9
    m.data = bytes(range(18))
    assert C.header_stamp_ns(serialize_message(m)) == 1_700_000_123_456_789_012


def test_header_stamp_of_a_loop_candidate_and_of_big_endian_cdr():
    from airloop_msgs.msg import LoopCandidate
    from rclpy.serialization import serialize_message

    c = LoopCandidate()
    c.header.stamp.sec, c.header.stamp.nanosec = 7, 999_999_999
    assert C.header_stamp_ns(serialize_message(c)) == 7_999_999_999
    big = bytes([0, 0, 0, 0]) + (5).to_bytes(4, "big") + (250).to_bytes(4, "big") + b"\0" * 8
    assert C.header_stamp_ns(big) == 5_000_000_250
    with pytest.raises(ValueError):
        C.header_stamp_ns(b"\0\1\0\0\1\0")


# --------------------------------------------------------------------------- percentiles, latency, lag
def test_percentile_interpolates_and_is_none_when_empty():
    xs = list(range(1, 101))
    assert C.percentile(xs, 50) == pytest.approx(50.5)
    assert C.percentile(xs, 99) == pytest.approx(99.01)
    assert C.percentile([3.0], 99) == 3.0
    assert C.percentile([], 50) is None


def test_latency_pairs_each_candidate_with_its_query_images_arrival():
    arrivals = {1_000: 10.0, 2_000: 10.1, 3_000: 10.2}
    cands = [(10.05, 1_000), (10.30, 2_000), (10.25, 1_000), (11.0, 9_999)]  # the last: image never seen
    lat, unpaired = C.pair_latencies(cands, arrivals)
    assert lat == pytest.approx([0.05, 0.20, 0.25])
    assert unpaired == 1
    assert C.pair_latencies([], arrivals) == ([], 0)


def test_reembed_lag_is_query_version_minus_match_version():
    lags = C.reembed_lags([(40, 40), (45, 20), (50, 49), (10, 12)])
    assert lags == [0, 25, 1, -2]
    s = C.lag_summary(lags)
    assert s == {"candidates": 4, "lagging": 2, "share": 0.5, "mean": 6.0, "max": 25}
    assert C.lag_summary([]) == {"candidates": 0, "lagging": 0, "share": None, "mean": None, "max": None}


# --------------------------------------------------------------------------- node counters
# a training status as the node publishes it today (no schedule keys) and with the lead's keys
TODAY = {"enabled": "True", "method": "airloop", "model_version": "31", "steps": "31", "steps_per_s": "2.100",
         "memory_fill": "40", "error": ""}
WITH_SCHEDULE = dict(TODAY, steps="52", steps_owed="50", steps_owed_done="40", steps_unservable="3",
                     steps_forgiven="8",
                     steps_extra="4", steps_idle="8", mode="process", learner_pid="4242", learner_restarts="0",
                     learner_keyframes_lost="0")


def test_training_counts_are_null_where_the_node_has_no_such_key():
    c = C.training_counts(TODAY)
    assert c["steps"] == 31 and c["model_version"] == 31
    assert c["steps_owed"] is None and c["steps_extra"] is None and c["mode"] is None
    assert c["learner_pid"] is None and c["learner_restarts"] is None and c["steps_unservable"] is None
    assert c["steps_forgiven"] is None
    # no steps_owed_done: every step of such a node was paid from the schedule's credit
    assert (c["done"], c["done_from"]) == (31, "steps")
    empty = C.training_counts(None)
    assert empty["steps"] is None and empty["done"] is None and empty["done_from"] is None
    # thread mode: an empty learner_pid
    assert C.training_counts(dict(WITH_SCHEDULE, mode="thread", learner_pid=""))["learner_pid"] is None


def test_training_counts_read_the_schedule_keys():
    c = C.training_counts(WITH_SCHEDULE)
    assert (c["steps"], c["steps_owed"], c["steps_owed_done"], c["steps_unservable"], c["steps_forgiven"],
            c["steps_extra"], c["steps_idle"], c["mode"], c["learner_pid"], c["learner_restarts"]) \
        == (52, 50, 40, 3, 8, 4, 8, "process", 4242, 0)
    assert (c["done"], c["done_from"]) == (40, "steps_owed_done")   # not steps: extra and idle ones are no debt


def test_paid_and_share():
    assert C.paid(40, 8) == 48 and C.paid(None, 8) is None and C.paid(40, None) is None
    assert C.share(48, 50) == pytest.approx(0.96) and C.share(None, 50) is None and C.share(3, 0) is None


def test_drop_counts_add_the_frames_that_never_arrived_to_the_queue_drops():
    inputs = {"images": "290", "image_queue": "0", "dropped_total": "9", "dropped.image_queue_full": "3",
              "dropped.verification_queue_full": "5", "dropped.memory_queue_full": "1"}
    d = C.drop_counts(inputs, 300)
    assert d["images"] == 290 and d["images_missing"] == 10 and d["image_queue_full"] == 3
    assert d["images_dropped"] == 13
    assert d["verification_jobs_dropped"] == 5 and d["memory_dropped"] == 1
    assert d["dropped"] == {"image_queue_full": 3, "verification_queue_full": 5, "memory_queue_full": 1}
    clean = C.drop_counts({"images": "300"}, 300)
    assert clean["images_dropped"] == 0 and clean["verification_jobs_dropped"] == 0


def test_the_end_of_replay_status_is_the_first_at_or_after_the_last_image():
    timed = [(1.0, {"steps": "1"}), (2.0, {"steps": "5"}), (3.0, {"steps": "9"})]
    assert C.first_after(timed, 1.5) == {"steps": "5"}
    assert C.first_after(timed, 2.0) == {"steps": "5"}
    assert C.first_after(timed, 9.0) == {"steps": "9"}   # none that late: the last one
    assert C.first_after([], 1.0) is None


def test_default_mode_is_the_parameters_shipped_default(monkeypatch):
    from airloop_ros import settings as params

    spec = params.ParamSpec("training.mode", "process", "where the learner runs", choices=("thread", "process"))
    others = tuple(p for p in params.PARAMS if p.name != "training.mode")
    monkeypatch.setattr(params, "PARAMS", others + (spec,))
    assert C.default_mode() == ("process", "airloop_ros.settings.PARAMS")
    monkeypatch.setattr(params, "PARAMS", others)
    mode, source = C.default_mode()
    assert mode == "thread" and source.startswith("fallback")


def test_default_mode_is_the_presets_where_it_sets_one():
    assert C.default_mode({"training.mode": "process", "preset_name": "config/x.yaml"}) == ("process", "config/x.yaml")
    assert C.default_mode({"training.enabled": True})[1] == "airloop_ros.settings.PARAMS"


# --------------------------------------------------------------------------- /proc
def test_a_child_is_found_by_its_command_line_and_sampled():
    p = subprocess.Popen([sys.executable, "-c", "import time; b = bytearray(64 << 20); time.sleep(30)",
                          "-r", "__node:=training_rate_test_child"])
    try:
        deadline = time.monotonic() + 20
        sample = None
        while time.monotonic() < deadline:
            sample = R.proc_sample(p.pid)
            if sample and sample["hwm_mib"] > 64:
                break
            time.sleep(0.05)
        assert child_pid("__node:=training_rate_test_child") == p.pid
        assert child_pid("__node:=training_rate_no_such_child") is None
        assert sample["hwm_mib"] > 64 and sample["rss_mib"] > 64 and sample["cpu_s"] >= 0
        track = R.ProcTrack()
        track.add(p.pid, sample)
        track.add(p.pid, dict(sample, hwm_mib=1.0, cpu_s=sample["cpu_s"] + 1))  # newest CPU, highest peak
        assert track.peak_mib() == round(sample["hwm_mib"], 1)
        assert track.cpu_s() == round(sample["cpu_s"] + 1, 2)
        track.add(p.pid + 1, dict(sample, start=sample["start"] + 1, cpu_s=2.0, hwm_mib=500.0))  # a restart
        assert track.cpu_s() == round(sample["cpu_s"] + 3, 2) and track.peak_mib() == 500.0
    finally:
        p.kill()
        p.wait()
    assert R.proc_sample(p.pid) is None
    assert R.ProcTrack().cpu_s() is None and R.ProcTrack().peak_mib() is None


# --------------------------------------------------------------------------- one replay, then seeds
def _candidate(query_ns, version, match_version):
    from airloop_msgs.msg import LoopCandidate

    c = LoopCandidate()
    c.query_stamp.sec, c.query_stamp.nanosec = divmod(query_ns, 1_000_000_000)
    c.model_version, c.match_model_version = version, match_version
    return c


def _replay_row(seed, mode, latency_pairs, training, inputs, frames=6, cpu=(10.0, None), rss=(800.0, None)):
    col = R.Collector()
    col.images = {ns: t for ns, t, _ in latency_pairs}
    t_cand = {}
    for ns, t, lat in latency_pairs:
        if lat is not None:
            t_cand[ns] = t + lat
    for ns, (v, mv) in zip(sorted(t_cand), [(30, 30), (35, 10), (40, 39), (40, 40)]):
        col.candidates.append((t_cand[ns], ns, v, mv))
    col.on_candidate("someone_else", _candidate(1, 1, 1))   # another node's: not counted
    col.training = training
    for track, value, pid in ((col.node_track, cpu[0], 100), (col.learner_track, cpu[1], 200)):
        if value is not None:
            track.add(pid, {"start": 1, "cpu_s": value, "rss_mib": 1.0,
                            "hwm_mib": rss[0] if pid == 100 else rss[1]})
    res = ReplayResult()
    res.inputs[R.NODE] = inputs
    res.keyframes[R.NODE] = [(i, "meadow_summer") for i in range(100)]
    res.cpu_s[R.NODE] = 9.5
    return R.mode_row(seed, mode, frames, col, res, 42.0, 0.5)


def test_mode_row_reads_the_counters_at_the_end_of_the_replay():
    s = 1_000_000_000
    pairs = [(s, 0.0, 0.030), (2 * s, 1.0, 0.050), (3 * s, 2.0, None), (4 * s, 10.0, 0.010)]
    training = [(5.0, dict(WITH_SCHEDULE, steps="20", steps_owed="30", steps_owed_done="15")),
                (10.2, dict(WITH_SCHEDULE, steps="44", steps_owed="50", steps_owed_done="38",  # end of the replay
                            steps_unservable="2", steps_forgiven="5", steps_extra="1", steps_idle="0")),
                (15.0, dict(WITH_SCHEDULE, steps="70", steps_owed="50", steps_owed_done="45",  # after settling
                            steps_idle="20"))]
    inputs = {"images": "5", "dropped.image_queue_full": "1", "dropped.verification_queue_full": "2"}
    row = _replay_row(7, "process", pairs, training, inputs, cpu=(10.0, 30.0), rss=(800.0, 600.0))
    assert (row["owed_steps"], row["done_steps"], row["all_steps"], row["extra_steps"]) == (50, 38, 44, 1)
    assert row["owed_share"] == pytest.approx(0.76) and row["done_from"] == "steps_owed_done"
    assert row["paid_steps"] == 43 and row["paid_share"] == pytest.approx(0.86)   # done + forgiven
    assert row["unservable_steps"] == 2 and row["forgiven_steps"] == 5
    assert (row["owed_steps_final"], row["done_steps_final"], row["all_steps_final"]) == (50, 45, 70)
    assert row["replay_s"] == 10.0 and row["steps_per_s"] == pytest.approx(4.4)
    assert row["mode_reported"] == "process" and row["learner_pid"] == 4242 and row["learner_restarts"] == 0
    assert row["images_dropped"] == 2 and row["images_missing"] == 1 and row["verification_jobs_dropped"] == 2
    assert row["candidates"] == 3 and row["latency_unpaired"] == 0
    assert sorted(row["latencies_ms"]) == pytest.approx([10.0, 30.0, 50.0])
    assert row["latency_p50_ms"] == pytest.approx(30.0)
    assert row["reembed_lags"] == [0, 25, 1] and row["reembed_lag"]["share"] == pytest.approx(2 / 3)
    assert row["cpu_s"] == {"node": 10.0, "learner": 30.0}
    assert row["peak_rss_mib"] == {"node": 800.0, "learner": 600.0}
    assert row["owed_steps_schedule_check"] == 50.0 and row["keyframes"] == 100


def test_mode_row_of_todays_thread_path_reports_null_not_numbers():
    s = 1_000_000_000
    pairs = [(s, 0.0, 0.020), (2 * s, 1.0, None)]
    row = _replay_row(7, "thread", pairs, [(1.5, dict(TODAY))], {"images": "6"})
    assert row["owed_steps"] is None and row["owed_share"] is None and row["extra_steps"] is None
    assert row["paid_steps"] is None and row["paid_share"] is None
    assert row["done_steps"] == 31 and row["done_from"] == "steps"
    assert row["mode_reported"] is None and row["learner_pid"] is None
    assert row["cpu_s"]["learner"] is None and row["peak_rss_mib"]["learner"] is None


def test_aggregate_sums_over_seeds_and_pools_the_latencies():
    s = 1_000_000_000
    t_late = [(9.0, dict(WITH_SCHEDULE, steps="46", steps_owed="50", steps_owed_done="45", steps_extra="1"))]
    # seed 1: three candidates at 10, 20, 30 ms; seed 2: one at 500 ms
    a = _replay_row(1, "process", [(s, 0.0, 0.010), (2 * s, 1.0, 0.020), (3 * s, 2.0, 0.030)], t_late,
                    {"images": "6", "dropped.image_queue_full": "2"}, cpu=(10.0, 30.0), rss=(800.0, 600.0))
    b = _replay_row(2, "process", [(s, 0.0, 0.500), (2 * s, 1.0, None)], t_late,
                    {"images": "5", "dropped.verification_queue_full": "4"}, cpu=(12.0, 31.0), rss=(850.0, 590.0))
    m = C.aggregate([a, b])
    assert m["owed_steps"] == 100 and m["done_steps"] == 90 and m["owed_share"] == pytest.approx(0.9)
    assert m["images_dropped"] == 3 and m["verification_jobs_dropped"] == 4
    # pooled: [10, 20, 30, 500] -> p99 near the one slow candidate, not the mean of per-seed p99s
    assert m["latency_p99_ms"] == pytest.approx(C.percentile([10, 20, 30, 500], 99))
    assert m["latency_p50_ms"] == pytest.approx(25.0)
    assert m["latency_p99_ms_worst_seed"] == pytest.approx(500.0)
    assert m["latency_candidates"] == 4
    assert m["cpu_s"] == {"node": 22.0, "learner": 61.0}
    assert m["peak_rss_mib"] == {"node": 850.0, "learner": 600.0}
    assert m["paid_steps"] == 106 and m["paid_share"] == pytest.approx(1.06)   # 8 forgiven per seed
    assert m["all_steps"] == 92 and m["extra_steps"] == 2
    assert m["steps_per_s"] == pytest.approx(92 / (a["replay_s"] + b["replay_s"]))
    assert m["reembed_lag"]["candidates"] == 4 and m["seeds"] == [1, 2]


def test_aggregate_is_null_where_any_seed_lacks_the_counter():
    s = 1_000_000_000
    a = _replay_row(1, "thread", [(s, 0.0, 0.010)], [(1.0, dict(TODAY))], {"images": "6"})
    b = _replay_row(2, "thread", [(s, 0.0, 0.010)], [(1.0, dict(WITH_SCHEDULE))], {"images": "6"})
    m = C.aggregate([a, b])
    assert m["owed_steps"] is None and m["owed_share"] is None
    assert m["done_steps"] == 31 + 40 and m["done_from"] == ["steps", "steps_owed_done"]
    assert m["cpu_s"]["learner"] is None


def test_the_document_carries_the_fixed_keys():
    s = 1_000_000_000
    seeds = []
    for seed in (1, 2, 3):
        modes = {m: _replay_row(seed, m, [(s, 0.0, 0.010)], [(1.0, dict(WITH_SCHEDULE, mode=m))], {"images": "6"})
                 for m in C.MODES}
        seeds.append({"seed": seed, "order": list(C.MODES), "frames": 6, "modes": modes, "wall_s": 84.0})
    doc = json.loads(json.dumps(jsonable(T.build_doc(seeds, {"seeds": [1, 2, 3]}))))
    assert doc["default_mode"] in C.MODES
    for m in C.MODES:
        for key in ("owed_steps", "done_steps", "images_dropped", "latency_p99_ms"):
            assert key in doc["modes"][m], (m, key)
        assert doc["modes"][m]["owed_steps"] == 150 and doc["modes"][m]["done_steps"] == 120
    assert "| thread |" in P.table(doc) and "| 3 | process |" in P.table(doc)


def test_arguments_are_checked():
    with pytest.raises(SystemExit):
        T.main(["--seeds", "1", "1"])
    with pytest.raises(SystemExit):
        T.main(["--frames", "0"])
    with pytest.raises(SystemExit):
        T.main(["--envs", " , "])


# --------------------------------------------------------------------------- the command, for real
def test_a_short_real_run_writes_the_fixed_keys(tmp_path):
    """One seed, 40 frames per environment (8 s of bag per mode), both modes over DDS: ~40 s."""
    out = tmp_path / "tr.json"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    p = subprocess.run([sys.executable, "-m", "bench.training_rate", "--seeds", "3", "--frames", "40",
                        "--json", str(out)], env=env, capture_output=True, text=True, timeout=300,
                       cwd=os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    doc = json.loads(out.read_text())
    assert doc["default_mode"] in C.MODES
    assert [s["order"] for s in doc["seeds"]] == [["thread", "process"]]
    for m in C.MODES:
        agg, row = doc["modes"][m], doc["seeds"][0]["modes"][m]
        assert {"owed_steps", "done_steps", "images_dropped", "latency_p99_ms"} <= set(agg)
        assert row["frames"] == 80 and row["images"] + row["images_missing"] == 80
        assert agg["done_steps"] is not None and agg["done_steps"] >= 0
        assert row["cpu_s"]["node"] > 0 and row["peak_rss_mib"]["node"] > 100
        assert row["replay_s"] > 5
        if row["mode_reported"] is not None:
            assert row["mode_reported"] == m
