"""``airloop-bags play``: publish a bag's messages over ROS 2 with their original timing.

    airloop-bags play BAG [--rate 1.0] [--loop] [--topics /a /b] [--remap /a:=/b ...]
                          [--start S] [--duration S] [--clock-hz 100] [--best-effort]
                          [--qos-depth 100] [--wait-for-subscribers N [--wait-timeout 30]]
    python -m bags_tools.play BAG ...   (same options)

Timing: a message logged at bag time t is published at wall time
``w0 + (t - t0) / rate``, where t0 = bag start + ``--start``; the window is
``[t0, t0 + duration)``. Messages go out as the bag's serialized CDR bytes
(``Publisher.publish(bytes)``), byte for byte, with their original header
stamps; only the topic name can change (``--remap``).

/clock (rosgraph_msgs/Clock) carries bag time: once right before each message
(value t) and between messages every 1/clock-hz seconds of bag time (default
100 Hz; 0 disables /clock). Values never decrease within one pass; with
``--loop`` every pass replays the original stamps, so bag time jumps back to
t0 at the start of each pass, as ``ros2 bag play --loop`` does.

QoS: every topic is published reliable, volatile, keep-last ``--qos-depth``
(default 100). A reliable publisher serves both reliable and best-effort
(sensor-data) subscriptions, and replay into tests or learners loses nothing;
``--best-effort`` switches the data topics to best effort. Latched topics (the
bag recorded a transient-local offered QoS for them, and /airloop/environment and
/tf_static always, as tf2's static broadcaster offers it) are published reliable and transient local, so a transient-local
subscriber that joins later still receives their last ``--qos-depth`` messages
(the first environment name of a bag is not lost to discovery). At the end of the
bag the player waits (up to 5 s) until reliable subscribers acknowledged
everything (Fast DDS acknowledges on its heartbeat, so this takes up to ~3 s);
a stop by signal skips that wait.

``--wait-for-subscribers N`` holds playback until every topic it publishes
(/clock included) has at least N subscriptions, failing after
``--wait-timeout`` seconds. SIGINT / SIGTERM stop playback cleanly (exit 0).
Before playing, every CRC of the bag's MCAP file is checked: a corrupt bag
is refused with the first bad record named, before anything is published.
Errors (missing or corrupt bag, unknown topic, bad option) are one line on
stderr and a non-zero exit.
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
import threading
import time
from dataclasses import dataclass

from bags_tools.arguments import non_negative_number, positive_number

NODE_NAME = "airloop_bag_player"
CLOCK_TOPIC = "/clock"
ACK_TIMEOUT_S = 5.0


def parse_remap(text: str) -> tuple[str, str]:
    """'/a:=/b' -> ('/a', '/b')."""
    src, sep, dst = str(text).partition(":=")
    if not sep or not src.strip() or not dst.strip():
        raise argparse.ArgumentTypeError(f"remap must look like /from:=/to, got {text!r}")
    return src.strip(), dst.strip()


def _count(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}")
    return v


def _configure(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    p.add_argument("bag", help="rosbag2 folder (MCAP or sqlite3)")
    p.add_argument("--rate", type=positive_number, default=1.0, help="playback speed factor (default 1.0)")
    p.add_argument("--loop", action="store_true", help="replay until interrupted")
    p.add_argument("--topics", nargs="+", default=None, metavar="TOPIC",
                   help="play only these topics (bag names; commas also separate)")
    p.add_argument("--remap", action="append", type=parse_remap, default=[], metavar="FROM:=TO",
                   help="publish bag topic FROM on TO (repeatable)")
    p.add_argument("--start", type=non_negative_number, default=0.0, help="skip the first S seconds of the bag")
    p.add_argument("--duration", type=positive_number, default=None, help="play only S seconds from --start")
    p.add_argument("--clock-hz", type=non_negative_number, default=100.0,
                   help="/clock ticks per second of bag time between messages (0: no /clock)")
    p.add_argument("--best-effort", action="store_true", help="publish data topics best effort (default reliable)")
    p.add_argument("--qos-depth", type=_count, default=100, help="keep-last history depth (default 100)")
    p.add_argument("--wait-for-subscribers", type=_count, default=0, metavar="N",
                   help="wait until every published topic has N subscribers")
    p.add_argument("--wait-timeout", type=positive_number, default=30.0, help="seconds to wait for subscribers")
    p.add_argument("--quiet", action="store_true", help="no summary line")
    return p


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register the ``play`` subcommand (handler: :func:`run`)."""
    p = subparsers.add_parser("play", help="publish a bag over ROS 2 with /clock",
                              description="Publish a bag's messages on their topics with the original "
                                          "timing (scaled by --rate) and /clock.")
    _configure(p)
    p.set_defaults(func=run)
    return p


@dataclass(frozen=True)
class Selection:
    """What one pass plays: bag topic -> (published topic, type) and the [lo, hi) window in ns."""

    outputs: dict
    lo_ns: int
    hi_ns: int


def select(topic_types: dict, start_ns: int, end_ns: int, topics=None, remaps=(), start_s: float = 0.0,
           duration_s: float | None = None) -> Selection:
    """Validate the options against the bag and resolve topics and the time window."""
    chosen = list(topic_types)
    if topics is not None:
        wanted = [t for item in topics for t in str(item).split(",") if t]
        missing = [t for t in wanted if t not in topic_types]
        if missing:
            raise KeyError(f"topic(s) not in the bag: {', '.join(missing)} (bag topics: {', '.join(sorted(topic_types))})")
        chosen = [t for t in topic_types if t in set(wanted)]
    mapping = {}
    for src, dst in remaps:
        if src not in topic_types:
            raise KeyError(f"remap source {src} is not a topic of the bag (bag topics: {', '.join(sorted(topic_types))})")
        if src in mapping and mapping[src] != dst:
            raise ValueError(f"topic {src} remapped twice: to {mapping[src]} and {dst}")
        mapping[src] = dst
    outputs = {t: (mapping.get(t, t), topic_types[t]) for t in chosen}
    seen: dict = {}
    for t, (out, _) in outputs.items():
        if out == CLOCK_TOPIC:
            raise ValueError(f"topic {t} would be published on {CLOCK_TOPIC}, which the player owns")
        if out in seen:
            raise ValueError(f"topics {seen[out]} and {t} would both be published on {out}")
        seen[out] = t
    span = end_ns - start_ns
    lo = start_ns + int(round(start_s * 1e9))
    if lo > end_ns:
        raise ValueError(f"--start {start_s:g} s is beyond the end of the bag ({span / 1e9:.3f} s long)")
    hi = end_ns + 1 if duration_s is None else min(lo + int(round(duration_s * 1e9)), end_ns + 1)
    return Selection(outputs, lo, hi)


def wall_offset(t_ns: int, t0_ns: int, rate: float) -> float:
    """Wall seconds after playback start at which bag time t is due: (t - t0) / rate."""
    return (t_ns - t0_ns) / 1e9 / rate


def message_class(msgtype: str, topic: str):
    """The rclpy message class of 'pkg/msg/Name' (ValueError naming the topic when missing)."""
    parts = msgtype.split("/")
    if len(parts) != 3:
        raise ValueError(f"topic {topic} has a malformed message type {msgtype!r}")
    pkg, kind, name = parts
    try:
        return getattr(importlib.import_module(f"{pkg}.{kind}"), name)
    except (ImportError, AttributeError):
        raise ValueError(f"message type {msgtype} of topic {topic} is not available to rclpy here; "
                         f"install its interface package or leave the topic out with --topics") from None


def _time_msg(ns: int):
    from builtin_interfaces.msg import Time

    return Time(sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))


class Player:
    """Publishes one bag; ``play_pass`` returns the number of messages sent."""

    def __init__(self, node, reader, sel: Selection, rate: float, clock_hz: float, best_effort: bool,
                 depth: int, stop: threading.Event, latched=frozenset()):
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
        from rosgraph_msgs.msg import Clock

        self.node, self.reader, self.sel, self.rate, self.stop = node, reader, sel, rate, stop
        depth = max(int(depth), 1)
        data_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, durability=DurabilityPolicy.VOLATILE,
                              reliability=ReliabilityPolicy.BEST_EFFORT if best_effort else ReliabilityPolicy.RELIABLE)
        clock_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, durability=DurabilityPolicy.VOLATILE,
                               reliability=ReliabilityPolicy.RELIABLE)
        latched_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                                 durability=DurabilityPolicy.TRANSIENT_LOCAL, reliability=ReliabilityPolicy.RELIABLE)
        classes = {t: message_class(mt, t) for t, (_, mt) in sel.outputs.items()}
        self.pubs = {t: node.create_publisher(classes[t], out, latched_qos if t in latched else data_qos)
                     for t, (out, _) in sel.outputs.items()}
        self.clock_period_ns = int(round(1e9 / clock_hz)) if clock_hz > 0 else 0
        self.clock_pub = node.create_publisher(Clock, CLOCK_TOPIC, clock_qos) if clock_hz > 0 else None
        self._Clock = Clock
        self.last_clock = None

    def all_publishers(self) -> dict:
        pubs = {self.sel.outputs[t][0]: p for t, p in self.pubs.items()}
        if self.clock_pub is not None:
            pubs[CLOCK_TOPIC] = self.clock_pub
        return pubs

    def wait_for_subscribers(self, n: int, timeout_s: float) -> None:
        if n <= 0:
            return
        deadline = time.monotonic() + timeout_s
        pubs = self.all_publishers()
        while True:
            short = {topic: p.get_subscription_count() for topic, p in pubs.items()}
            short = {topic: c for topic, c in short.items() if c < n}
            if not short:
                return
            if self.stop.is_set():
                raise InterruptedError("stopped while waiting for subscribers")
            if time.monotonic() >= deadline:
                got = ", ".join(f"{t} ({c})" for t, c in sorted(short.items()))
                raise TimeoutError(f"timed out after {timeout_s:g} s waiting for {n} subscriber(s) on: {got}")
            time.sleep(0.01)

    def _clock(self, ns: int) -> None:
        if self.clock_pub is None or (self.last_clock is not None and ns <= self.last_clock):
            return
        self.clock_pub.publish(self._Clock(clock=_time_msg(ns)))
        self.last_clock = ns

    def play_pass(self) -> int:
        sel, rate = self.sel, self.rate
        t0 = sel.lo_ns
        w0 = time.monotonic()
        self.last_clock = None
        next_tick = t0
        sent = 0
        for conn, t, raw in self.reader.messages(topics=list(sel.outputs)):
            if t < sel.lo_ns:
                continue
            if t >= sel.hi_ns:
                break
            due = w0 + wall_offset(t, t0, rate)
            while True:
                if self.stop.is_set():
                    return sent
                now = time.monotonic()
                if now >= due:
                    break
                wake = due
                if self.clock_period_ns:
                    bag_now = t0 + int((now - w0) * rate * 1e9)
                    if bag_now >= next_tick:
                        self._clock(min(bag_now, t))
                        next_tick = bag_now + self.clock_period_ns
                    wake = min(due, w0 + wall_offset(next_tick, t0, rate))
                time.sleep(max(0.0, min(wake - now, 0.05)))
            self._clock(t)
            self.pubs[conn.topic].publish(bytes(raw))
            sent += 1
            next_tick = max(next_tick, t + self.clock_period_ns)
        return sent

    def flush(self) -> None:
        from rclpy.duration import Duration

        deadline = time.monotonic() + ACK_TIMEOUT_S
        for p in self.all_publishers().values():
            left = max(0.0, deadline - time.monotonic())
            p.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9)))


def latched_topics(connections) -> set:
    """Bag topics to publish latched: recorded with a transient-local offered QoS, the environment and
    /tf_static (a bag converted from ROS 1 or recorded without QoS metadata has none recorded)."""
    from rosbags.interfaces import QosDurability

    from bags_tools.records import TOPIC_ENVIRONMENT, TOPIC_TF_STATIC

    out = set()
    for c in connections:
        profiles = getattr(c.ext, "offered_qos_profiles", None) or []
        if c.topic in (TOPIC_ENVIRONMENT, TOPIC_TF_STATIC) or any(q.durability == QosDurability.TRANSIENT_LOCAL
                                                                  for q in profiles):
            out.add(c.topic)
    return out


def run(args) -> int:
    """Play ``args.bag`` (see module docstring). Raises on bad input; returns 0 when done."""
    from bags_tools.bag_reader import open_reader

    # FileNotFoundError / BagFormatError (a bad CRC included) before ROS starts.
    reader = open_reader(args.bag, verify=True)
    try:
        if reader.message_count == 0:
            raise ValueError(f"bag {args.bag} has no messages")
        sel = select(reader.topics(), reader.start_ns, reader.end_ns, args.topics, args.remap,
                     args.start, args.duration)
        for t, (_, mt) in sel.outputs.items():
            message_class(mt, t)  # fail on a missing type before starting ROS
        return _play(args, reader, sel)
    finally:
        reader.close()


def _play(args, reader, sel: Selection) -> int:
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    stop = threading.Event()
    handlers = {}

    def on_signal(signum, _frame):
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        handlers[sig] = signal.signal(sig, on_signal)
    context = rclpy.Context()
    rclpy.init(args=[NODE_NAME], context=context, signal_handler_options=SignalHandlerOptions.NO)
    try:
        node = rclpy.create_node(NODE_NAME, context=context, start_parameter_services=False)
        try:
            player = Player(node, reader, sel, args.rate, args.clock_hz, args.best_effort, args.qos_depth, stop,
                            latched_topics(reader.connections))
            try:
                player.wait_for_subscribers(args.wait_for_subscribers, args.wait_timeout)
            except InterruptedError:
                return 0
            w0 = time.monotonic()
            sent = passes = 0
            while not stop.is_set():
                sent += player.play_pass()
                passes += 1
                if not args.loop:
                    break
            wall = time.monotonic() - w0
            if not stop.is_set():  # a signal means "stop now": no waiting for acknowledgements
                player.flush()
            if not args.quiet:
                span = (min(sel.hi_ns, reader.end_ns + 1) - sel.lo_ns) / 1e9
                print(f"play: {sent} messages on {len(sel.outputs)} topics, {passes} pass(es), "
                      f"bag window {span:.3f} s, wall {wall:.3f} s, rate {args.rate:g}", file=sys.stderr)
            return 0
        finally:
            node.destroy_node()
    finally:
        rclpy.shutdown(context=context)
        for sig, h in handlers.items():
            signal.signal(sig, h)


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry point: ``python -m bags_tools.play BAG ...``; one-line errors."""
    parser = _configure(argparse.ArgumentParser(prog="airloop-bags play",
                                                description="Publish a bag over ROS 2 with /clock."))
    args = parser.parse_args(argv)
    try:
        return run(args)
    except KeyboardInterrupt:
        return 130
    except Exception as e:  # noqa: BLE001 - the CLI contract: one line, no traceback
        text = e.args[0] if isinstance(e, KeyError) and e.args else str(e)
        print(f"airloop-bags play: error: {' '.join(str(text).split()) or type(e).__name__}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
