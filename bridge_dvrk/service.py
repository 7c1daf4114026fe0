"""The bridge: a kinematics source on one side, the MSF sink on the other.

Sources: ``sim`` (the simulated dVRK, closed loop: its followers move by the MSF the
arbiter publishes), ``replay`` (a JIGSAWS file or a SIMS recording, published with
the recording's own timing, re-based to now), and ``rmw_zenoh`` / ``ros2dds`` (a real
dVRK's ROS 2 topics over Zenoh; the MSF goes back to its console's set_scale, see
docs/dvrk.md). Frames are published on an absolute schedule, so the rate does not drift.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import time
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import zenoh

from sims.bridge_dvrk.replay import read_frames, restamp
from sims.bridge_dvrk.sim import SimSurgeon
from sims import keys
from sims.codec import encode
from sims.config import Settings
from sims.errors import ConfigError, DecodeError
from sims.messages import LABELS, Intent, KinematicsFrame, Scale
from sims.runtime import Composition, Node, Percentiles, install_signal_handlers, instance_name
from sims.streams import new_source_id, with_source
from sims.topology import SOURCES

if TYPE_CHECKING:  # the ROS side (rosbags, scipy) loads only for the ROS sources
    from sims.bridge_dvrk.assembler import FrameAssembler
    from sims.bridge_dvrk.robot import RobotLink
    from sims.bridge_dvrk.ros import DvrkReader, Topic
    from sims.bridge_dvrk.scale_sink import ScaleSink

log = logging.getLogger("sims.bridge")

REPLAY_LEAD_NS = 200_000_000  # after the first subscriber appears: let the others find us too
ROS_SOURCES = ("rmw_zenoh", "ros2dds")


class ScaleInput:
    """The latest MSF from the arbiter, bounded; stale after the timeout.

    Only a scale computed from this bridge's own frames is applied: one whose header
    names another source (a second pipeline's arbiter in the namespace) is dropped and
    counted (``foreign_source``). An empty source (an arbiter failing safe before its
    first intent, or a tool) is accepted."""

    def __init__(self, settings: Settings, source: str = "", drop: Callable[[str], None] | None = None) -> None:
        self.settings = settings
        self.msf = self.msf_left = self.msf_right = settings.msf_start
        self.seen_ns: int | None = None
        self.source = source  # this bridge's identity
        self._drop = drop

    def on_scale(self, scale: Scale) -> bool:
        """Take the arbiter's scale; False when it is not this bridge's (dropped)."""
        if self.source and scale.header.source not in ("", self.source):
            if self._drop is not None:
                self._drop("foreign_source")
            return False
        s = self.settings
        bound = lambda v: min(max(v, s.msf_min), s.msf_max)  # noqa: E731
        self.msf, self.msf_left, self.msf_right = bound(scale.msf), bound(scale.msf_left), bound(scale.msf_right)
        self.seen_ns = time.time_ns()
        return True

    def for_arm(self, arm: str | None, rule: str) -> float:
        """The MSF for one teleop: the paper's larger of the two (``max``), or its own."""
        if arm is None or rule == "max":
            return self.msf
        return self.msf_left if arm == "left" else self.msf_right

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
    recorded = read_frames(input_path, settings.dvrk) if source == "replay" else None  # a bad file fails before going live
    with Node(settings, "bridge", instance_name(source), composition) as node:
        source_id = node.extra["source"] = new_source_id(source)
        scale = ScaleInput(settings, source_id, node.drop)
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
STILL_WAITING_S = 10.0  # a state the bridge has waited in this long is a warning, not a note


class RosInputs:
    """Decoded robot samples into the assembler and the sinks, counted per topic."""

    def __init__(self, settings: Settings, link: RobotLink, assembler: FrameAssembler,
                 sinks: dict[str | None, ScaleSink], node: Node) -> None:
        self.d = settings.dvrk
        self.link = link
        self.assembler = assembler
        self.sinks = sinks
        self.node = node
        self.stamp_lag_ms = Percentiles(512)
        self._reader: DvrkReader | None = None

    def take(self, item: tuple) -> None:
        topic, key, payload, arrived = item
        node, state = self.node, self.link.state
        node.received += 1
        state.received[topic.name] += 1
        try:
            if self._reader is None or self._reader.cdr is not self.link.cdr:
                from sims.bridge_dvrk.ros import DvrkReader

                self._reader = DvrkReader(self.link.cdr, self.link.scheme)
            value, stamp_ns = self._reader.read(topic, key, payload)
            if stamp_ns is not None:
                lag_s = time.time_ns() * 1e-9 - stamp_ns * 1e-9
                self.stamp_lag_ms.add(lag_s * 1e3)
                if self.d.max_stamp_age_s is not None and lag_s > self.d.max_stamp_age_s:
                    raise DecodeError("old_stamp", f"{topic.name}: stamped {lag_s:.3f} s ago")
        except DecodeError as exc:
            node.drop(exc.reason)
            state.dropped.setdefault(topic.name, Counter())[exc.reason] += 1
            return
        if self.assembler.take(topic.role, topic.arm, topic.side, value, arrived):
            return
        if topic.role == "scale":
            # a teleop's applied scale: its own sink's read-back (with the console's
            # set_scale, both teleops' scales are that one sink's)
            sink = self.sinks.get(topic.arm) or self.sinks.get(None)
            if sink is not None:
                sink.readback(value, arrived)
            node.extra[f"scale_readback_{topic.arm}"] = value
        elif topic.role == "console_scale":
            node.extra["console_scale"] = value  # the console's echo of a request, not what was applied


class ResultsToRos:
    """The arbiter's MSF and the driving estimator's intents, out to the robot's ROS graph
    as /sims/... topics (bridge_dvrk.ros.results_topics), as they arrive."""

    def __init__(self, link: RobotLink, scale: ScaleInput) -> None:
        self.link = link
        self.scale = scale

    def on_scale(self, s: Scale) -> None:
        if not self.scale.on_scale(s) or self.link.cdr is None:
            return
        cdr = self.link.cdr
        self.link.publish_result("msf", None, cdr.float64(self.scale.msf))
        self.link.publish_result("arm_msf", "left", cdr.float64(self.scale.msf_left))
        self.link.publish_result("arm_msf", "right", cdr.float64(self.scale.msf_right))

    def on_intent(self, i: Intent) -> None:
        cdr = self.link.cdr
        if cdr is None or (self.scale.source and i.header.source not in ("", self.scale.source)):
            return
        self.link.publish_result("intent", i.arm, cdr.intent(i.label, i.confidence, i.scores))
        self.link.publish_result("label", i.arm, cdr.string(LABELS[i.label]))


def _ros_main(settings: Settings, source: str, duration_s: float | None, composition: Composition | None = None) -> None:
    from sims.bridge_dvrk.assembler import FrameAssembler
    from sims.bridge_dvrk.robot import RobotLink, diagnose
    from sims.bridge_dvrk.ros import DvrkTopics
    from sims.bridge_dvrk.scale_sink import ScaleSink

    d = settings.dvrk
    topics = DvrkTopics.from_settings(d)
    assembler = FrameAssembler(d.input_timeout_s)
    sinks = {t.arm: ScaleSink(settings.msf_min, settings.msf_max, d.deadband, d.set_scale_rate_hz,
                              d.scale_tolerance, d.readback_settle_s) for t in topics.set_scale}
    pairs = {"left": f"{d.left_mtm}_{d.left_psm}", "right": f"{d.right_mtm}_{d.right_psm}"}
    inbox: Inbox = queue.Queue(maxsize=settings.queue_size)
    with Node(settings, "bridge", instance_name(source), composition) as node, contextlib.ExitStack() as held:

        def to_inbox(topic: Topic, key: str, payload: bytes) -> None:  # Zenoh's thread
            try:
                inbox.put_nowait((topic, key, payload, time.monotonic()))
            except queue.Full:
                node.drop("queue_full")

        link = held.enter_context(RobotLink(d, source, topics, to_inbox))
        inputs = RosInputs(settings, link, assembler, sinks, node)
        source_id = node.extra["source"] = new_source_id(source)
        scale = ScaleInput(settings, source_id, node.drop)
        results = ResultsToRos(link, scale)
        node.subscribe(keys.msf(node.ns), Scale, results.on_scale)
        for arm in settings.arms:
            node.subscribe(keys.intent(node.ns, arm, settings.arbiter_estimator), Intent, results.on_intent)
        frames = node.publisher(keys.kinematics(node.ns))
        held_by: Counter[str] = Counter()
        seq = sent = stale_frames = mismatches = 0
        mismatch: dict[str | None, bool | None] = dict.fromkeys(sinks)
        waiting: list[str] = []
        waiting_since = time.monotonic()
        warned = False

        def report() -> None:
            """Once a stats period, not every tick: what the bridge waits for (logged when it
            changes, a warning once it has lasted), and the extras of its stats."""
            nonlocal waiting, waiting_since, warned
            now_s = time.monotonic()
            msf_stale = scale.stale(time.time_ns())
            link.state.not_following = tuple(p for arm, p in pairs.items() if not assembler.is_following(arm))
            link.state.msf_stale = msf_stale
            now_waiting = diagnose(link.state)
            if now_waiting != waiting:
                waiting, waiting_since, warned = now_waiting, now_s, False
                log.info("bridge: %s", "; ".join(waiting) if waiting else "all inputs arriving")
            elif waiting and not warned and now_s - waiting_since > STILL_WAITING_S:
                warned = True
                log.warning("bridge: still waiting after %.0f s: %s", STILL_WAITING_S, "; ".join(waiting))
            known = [m for m in mismatch.values() if m is not None]
            node.extra.update(
                seq=seq, msf=scale.msf, msf_stale=int(msf_stale), clutch=int(assembler.clutch),
                following_left=int(assembler.is_following("left")), following_right=int(assembler.is_following("right")),
                waiting_for_poses=int(not assembler.ready), stale_frames=stale_frames,
                set_scale_sent=sent, scale_mismatches=mismatches,
                scale_mismatch=int(any(known)) if known else None,
                robot_linked=int(link.state.linked), robot_nodes=link.state.robot_nodes,
                ros_distro=link.state.distro, stamp_lag_ms_p50=inputs.stamp_lag_ms.p(0.5),
                waiting="; ".join(waiting),
                **{f"held_{reason}": n for reason, n in held_by.items()},
            )

        node.before_stats(report)
        install_signal_handlers(node.stop)
        period_ns, start, tick = round(1e9 / settings.rate_hz), time.time_ns(), 0
        deadline = None if duration_s is None else time.monotonic() + duration_s
        while not node.stop.is_set() and (deadline is None or time.monotonic() <= deadline):
            tick += 1
            node.serve_until(start + tick * period_ns)  # meanwhile: the arbiter's MSF, stats
            link.poll()
            with contextlib.suppress(queue.Empty):
                while True:
                    inputs.take(inbox.get_nowait())
            now_s, now_ns = time.monotonic(), time.time_ns()
            frame = assembler.frame(seq, now_ns, now_s)
            if frame is not None:
                frames.put(encode(with_source(frame, source_id)))
                node.published += 1
                seq += 1
                stale_frames += frame.stale
            msf_stale = scale.stale(now_ns)
            for topic, publisher, gid in link.outputs:
                arm = topic.arm
                following = (assembler.is_following(arm) if arm is not None
                             else any(assembler.is_following(a) for a in pairs))
                decision = sinks[arm].step(scale.for_arm(arm, d.scale_rule), now_s, clutch=assembler.clutch,
                                           stale=msf_stale, following=following)
                if decision.sent is None:
                    held_by[decision.reason] += 1
                    continue
                sent += 1
                link.put(topic, publisher, gid, link.cdr.float64(decision.sent), sent)
                node.extra[f"set_scale_{arm or 'console'}"] = decision.sent
            for arm, sink in sinks.items():
                now_mismatch = sink.mismatch(now_s)
                mismatches += bool(now_mismatch) and not mismatch[arm]
                mismatch[arm] = now_mismatch
        node.extra["finished"] = 1
        node.serve_until(time.time_ns() + 200_000_000)  # let the last stats go out
