"""The bridge: a kinematics source on one side, the MSF sink on the other.

Sources: ``sim`` (the simulated dVRK, closed loop: its followers move by the MSF the
arbiter publishes), ``replay`` (a JIGSAWS file or a SIMS recording, published with
the recording's own timing, re-based to now), and ``rmw_zenoh`` / ``ros2dds`` (a real
dVRK's ROS 2 topics over Zenoh; the MSF goes back to its console's set_scale, see
docs/dvrk.md). Frames are published on an absolute schedule, so the rate does not drift.
"""

from __future__ import annotations

import contextlib
import queue
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import zenoh

from bridge_dvrk.replay import read_frames, restamp
from bridge_dvrk.sim import SimSurgeon
from sims import keys
from sims.codec import encode
from sims.config import Settings
from sims.errors import ConfigError, DecodeError
from sims.messages import KinematicsFrame, Scale
from sims.runtime import Composition, Node, install_signal_handlers, instance_name
from sims.streams import new_source_id, with_source

if TYPE_CHECKING:  # the ROS side (rosbags, scipy) loads only for the ROS sources
    from bridge_dvrk.assembler import FrameAssembler
    from bridge_dvrk.ros import DvrkReader, Topic
    from bridge_dvrk.scale_sink import ScaleSink

REPLAY_LEAD_NS = 200_000_000  # after the first subscriber appears: let the others find us too
SOURCES = ("sim", "replay", "rmw_zenoh", "ros2dds")
ROS_SOURCES = ("rmw_zenoh", "ros2dds")


class ScaleInput:
    """The latest MSF from the arbiter, bounded; stale after the timeout."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.msf = settings.msf_start
        self.seen_ns: int | None = None

    def on_scale(self, scale: Scale) -> None:
        s = self.settings
        self.msf = min(max(scale.msf, s.msf_min), s.msf_max)
        self.seen_ns = time.time_ns()

    def stale(self, now_ns: int) -> bool:
        return self.seen_ns is None or now_ns - self.seen_ns > self.settings.stale_timeout_s * 1e9


def _sim_frames(settings: Settings, scale: ScaleInput) -> Iterator[tuple[int, KinematicsFrame | None]]:
    sim = SimSurgeon(seed=settings.seed, rate_hz=settings.rate_hz)
    period_ns = round(1e9 / settings.rate_hz)
    start = time.time_ns()
    seq = 0
    while True:
        due = start + seq * period_ns
        yield due, None  # wait until due, then build the frame with the newest MSF
        yield due, sim.step(scale.msf, seq, time.time_ns())
        seq += 1


def _replay_frames(frames: list[KinematicsFrame]) -> Iterator[tuple[int, KinematicsFrame | None]]:
    start = time.time_ns() + REPLAY_LEAD_NS
    for frame in restamp(frames, start):
        yield frame.header.stamp_ns, frame


def main(
    settings: Settings,
    source: str = "sim",
    input_path: Path | None = None,
    duration_s: float | None = None,
    composition: Composition | None = None,
) -> None:
    if source not in SOURCES:
        raise ConfigError(f"setting 'source': unknown source {source!r} (available: {', '.join(SOURCES)})")
    if source == "replay" and input_path is None:
        raise ConfigError("setting 'input': --source replay needs --input FILE")
    if source in ROS_SOURCES:
        _ros_main(settings, source, duration_s, composition)
        return
    scale = ScaleInput(settings)
    recorded = read_frames(input_path) if source == "replay" else None  # a bad file fails before going live
    with Node(settings, "bridge", instance_name(source), composition) as node:
        source_id = node.extra["source"] = new_source_id(source)
        node.subscribe(keys.msf(node.ns), Scale, scale.on_scale)
        pub = node.publisher(keys.kinematics(node.ns))
        if recorded is not None:
            # a recording has a beginning: do not play it to nobody
            from sims.replay import wait_for_subscriber

            wait_for_subscriber(node, pub)
            frames = _replay_frames(recorded)
        else:
            frames = _sim_frames(settings, scale)
        # the Node's worker serves the MSF subscription between frames
        deadline = None if duration_s is None else time.monotonic() + duration_s
        install_signal_handlers(node.stop)
        for due, frame in frames:
            if node.stop.is_set() or (deadline is not None and time.monotonic() > deadline):
                break
            node.serve_until(due)
            if frame is None:
                continue
            pub.put(encode(with_source(frame, source_id)))  # a new identity each start: see sims/streams.py
            node.published += 1
            node.extra.update(seq=frame.header.seq, msf=scale.msf, msf_stale=int(scale.stale(time.time_ns())))
            if frame.phase is not None:
                node.extra["phase"] = frame.phase
        node.extra["finished"] = 1
        node.serve_until(time.time_ns() + 200_000_000)  # let the last stats and scale go out


# -- a real dVRK over ROS 2 ---------------------------------------------------------------

Inbox = queue.Queue  # (topic, key, payload, arrival in monotonic s)


def _to_inbox(inbox: Inbox, topic: Topic, node: Node) -> Callable[[zenoh.Sample], None]:
    # runs on Zenoh's thread: only hand the bytes on; they are decoded on the bridge's own
    def on_sample(sample: zenoh.Sample) -> None:
        try:
            inbox.put_nowait((topic, str(sample.key_expr), sample.payload.to_bytes(), time.monotonic()))
        except queue.Full:
            node.drop("queue_full")

    return on_sample


def _take(item: tuple, reader: DvrkReader, assembler: FrameAssembler, sink: ScaleSink, node: Node) -> None:
    topic, key, payload, arrived = item
    node.received += 1
    try:
        value = reader.read(topic, key, payload)
    except DecodeError as exc:
        node.drop(exc.reason)
        return
    if topic.role == "pose":
        assembler.pose(topic.arm, topic.side, *value, arrived)
    elif topic.role == "twist":
        assembler.velocity(topic.arm, topic.side, value, arrived)
    elif topic.role == "gripper":
        assembler.gripper(topic.arm, value, arrived)
    elif topic.role == "following":
        assembler.following(topic.arm, value)
    elif topic.role == "clutch":
        assembler.clutch_pressed(value)
    elif topic.role == "scale":
        sink.readback(value, arrived)
        node.extra["scale_readback"] = value


def _ros_main(settings: Settings, source: str, duration_s: float | None, composition: Composition | None = None) -> None:
    from bridge_dvrk.assembler import FrameAssembler
    from bridge_dvrk.ros import Cdr, DvrkReader, DvrkTopics, publisher_gid, scheme_for
    from bridge_dvrk.scale_sink import ScaleSink

    d = settings.dvrk
    cdr = Cdr(d.ros_distro)
    scheme = scheme_for(source, d, cdr)
    topics = DvrkTopics.from_settings(d)
    reader = DvrkReader(cdr, scheme)
    assembler = FrameAssembler(d.input_timeout_s)
    sink = ScaleSink(settings.msf_min, settings.msf_max, d.deadband, d.set_scale_rate_hz,
                     d.scale_tolerance, d.readback_settle_s)
    scale = ScaleInput(settings)
    inbox: Inbox = queue.Queue(maxsize=settings.queue_size)
    with Node(settings, "bridge", instance_name(source), composition) as node, contextlib.ExitStack() as held:
        assert node.session is not None
        zid = str(node.session.info.zid())
        node.subscribe(keys.msf(node.ns), Scale, scale.on_scale)
        for topic in topics.inputs:
            sub = node.session.declare_subscriber(scheme.subscribe_key(topic), _to_inbox(inbox, topic, node))
            held.callback(sub.undeclare)
        for token in scheme.tokens(zid, topics):  # rmw_zenoh: the dVRK publishes only to subscribers
            held.callback(node.session.liveliness().declare_token(token).undeclare)
        outs = [(node.publisher(scheme.data_key(t)), publisher_gid(zid, t)) for t in topics.set_scale]
        frames = node.publisher(keys.kinematics(node.ns))
        source_id = node.extra["source"] = new_source_id(source)
        held_by = dict.fromkeys(("stale", "clutch", "nonfinite", "deadband", "rate"), 0)
        seq = sent = stale_frames = mismatches = 0
        mismatch: bool | None = None

        install_signal_handlers(node.stop)
        period_ns, start, tick = round(1e9 / settings.rate_hz), time.time_ns(), 0
        deadline = None if duration_s is None else time.monotonic() + duration_s
        while not node.stop.is_set() and (deadline is None or time.monotonic() <= deadline):
            tick += 1
            node.serve_until(start + tick * period_ns)  # meanwhile: the arbiter's MSF, stats
            with contextlib.suppress(queue.Empty):
                while True:
                    _take(inbox.get_nowait(), reader, assembler, sink, node)
            now_s, now_ns = time.monotonic(), time.time_ns()
            frame = assembler.frame(seq, now_ns, now_s)
            if frame is not None:
                frames.put(encode(with_source(frame, source_id)))
                node.published += 1
                seq += 1
                stale_frames += frame.stale
            decision = sink.step(scale.msf, now_s, clutch=assembler.clutch, stale=scale.stale(now_ns))
            if decision.sent is None:
                held_by[decision.reason] += 1
            else:
                sent += 1
                payload = cdr.float64(decision.sent)
                for publisher, gid in outs:
                    publisher.put(payload, attachment=scheme.attachment(sent, time.time_ns(), gid))
            now_mismatch = sink.mismatch(now_s)
            mismatches += bool(now_mismatch) and not mismatch
            mismatch = now_mismatch
            node.extra.update(
                seq=seq, msf=scale.msf, msf_stale=int(scale.stale(now_ns)), clutch=int(assembler.clutch),
                waiting_for_poses=int(not assembler.ready), stale_frames=stale_frames,
                set_scale_sent=sent, set_scale=sink.last_sent, scale_mismatches=mismatches,
                scale_mismatch=None if mismatch is None else int(mismatch),
                **{f"held_{reason}": n for reason, n in held_by.items()},
            )
        node.extra["finished"] = 1
        node.serve_until(time.time_ns() + 200_000_000)  # let the last stats go out
