"""``airloop-bags inspect``: what a bag holds, verified by reading every message.

Reports topics, types, message counts, first/last log times, duration, rates
(``(count - 1) / (last - first)``) and the environments (the strings on
/airloop/environment with the log times at which they start). Every message is
read, and every CRC of the MCAP file checked first, so a truncated or corrupt
file fails with BagFormatError naming the first bad record instead of a
partial report (exit status non-zero); counts that disagree with metadata.yaml
fail the same way. ``integrity`` says what the CRC check covered.
"""

from __future__ import annotations

import json
import sys

from bags_tools import typestore as ts
from bags_tools.bag_reader import BagFormatError, open_reader
from bags_tools.progress import progress
from bags_tools.records import TOPIC_ENVIRONMENT


def inspect_bag(path, *, env_topic: str = TOPIC_ENVIRONMENT, quiet: bool | None = None) -> dict:
    """Summary dict of a bag (see module doc); stamps in float seconds."""
    with open_reader(path, verify=True) as r:
        stats = {c.topic: {"type": c.msgtype, "count": 0, "first": None, "last": None, "expected": c.msgcount}
                 for c in r.connections}
        envs = []
        for conn, t, raw in progress(r.messages(), total=r.message_count, desc="reading", quiet=quiet):
            s = stats[conn.topic]
            s["count"] += 1
            s["first"] = t if s["first"] is None else min(s["first"], t)
            s["last"] = t if s["last"] is None else max(s["last"], t)
            if conn.topic == env_topic and conn.msgtype == ts.STRING:
                envs.append({"name": r.deserialize(raw, conn.msgtype).data, "start": t / 1e9})
        for topic, s in stats.items():
            if s["count"] != s["expected"]:
                raise BagFormatError(
                    f"corrupt or truncated bag {path}: {topic} has {s['count']} readable messages, "
                    f"metadata says {s['expected']}"
                )
        topics = []
        for topic, s in stats.items():
            span = ((s["last"] - s["first"]) / 1e9) if s["count"] else 0.0
            topics.append({
                "topic": topic, "type": s["type"], "count": s["count"],
                "first": None if s["first"] is None else s["first"] / 1e9,
                "last": None if s["last"] is None else s["last"] / 1e9,
                # Environment switches are events, not a stream: no rate.
                "rate_hz": (s["count"] - 1) / span
                if s["count"] > 1 and span > 0 and topic != env_topic else None,
            })
        firsts = [s["first"] for s in stats.values() if s["first"] is not None]
        lasts = [s["last"] for s in stats.values() if s["last"] is not None]
        start = min(firsts) / 1e9 if firsts else None
        end = max(lasts) / 1e9 if lasts else None
        return {
            "path": str(r.path),
            "message_count": sum(s["count"] for s in stats.values()),
            "start": start,
            "end": end,
            "duration": (end - start) if firsts else 0.0,
            "topics": topics,
            "environments": envs,
            "integrity": [i.describe() for i in r.integrity],
        }


def format_report(info: dict) -> str:
    lines = [f"bag:         {info['path']}"]
    if info["start"] is not None:
        lines.append(f"start / end: {info['start']:.9f} s / {info['end']:.9f} s")
    lines.append(f"duration:    {info['duration']:.3f} s")
    lines.append(f"messages:    {info['message_count']}")
    width = max([len(t["topic"]) for t in info["topics"]] + [5])
    tw = max([len(t["type"]) for t in info["topics"]] + [4])
    lines.append("topics:")
    for t in info["topics"]:
        rate = f"{t['rate_hz']:.3f} Hz" if t["rate_hz"] is not None else "-"
        lines.append(f"  {t['topic']:<{width}}  {t['type']:<{tw}}  {t['count']:>8}  {rate}")
    lines.append(f"environments: {len(info['environments'])}")
    for e in info["environments"]:
        lines.append(f"  {e['start']:.9f} s  {e['name']}")
    for text in info.get("integrity", []):
        lines.append(f"integrity:   {text}")
    return "\n".join(lines)


def _run(a):
    info = inspect_bag(a.bag, env_topic=a.env_topic, quiet=a.quiet)
    print(json.dumps(info, indent=2) if a.json else format_report(info), file=sys.stdout)
    return info


def add_parser(subparsers):
    p = subparsers.add_parser("inspect", help="show topics, counts, rates and environments of a bag",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("bag", help="rosbag2 folder")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.add_argument("--env-topic", default=TOPIC_ENVIRONMENT, help="environment boundary topic")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run)
    return p
