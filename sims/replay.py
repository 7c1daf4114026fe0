"""``sims replay IN.mcap [--rate R | --as-fast-as-possible] [--keys ...]``.

IN may also be a ROS 2 bag of the dVRK's topics (a rosbag2 folder, or its .mcap or
.db3): its kinematics frames are replayed on ``kinematics``, as the bridge builds them.

Republishes a recording's messages, unchanged (stamps included: the services ramp on
the source stamps and judge staleness on their own clock), on the same keys rebased into
the current namespace, with the original timing: message i goes out at
``start + (log_time_i - log_time_0) / rate``, on an absolute schedule so it does not
drift. The downstream services run on it live. ``--as-fast-as-possible`` blocks on
congestion instead of dropping (a slow subscriber's own queue may still overflow: it
counts that in its stats).

Keys are relative to the recording's namespace (``kinematics``, ``intent/**``) or full.
By default every recorded key but ``stats/**``: the stats describe processes that are
gone, and republished they would pass for live services (``sims top``); name them in
``--keys`` to replay them too.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import msgpack
import zenoh
from pydantic import BaseModel

from sims import keys
from sims.bridge_dvrk.rosbag import is_rosbag, read_bag
from sims.bus import Publisher
from sims.codec import encode
from sims.config import Settings
from sims.errors import ConfigError, InputError
from sims.recording import RecordingReader
from sims.runtime import Node, install_signal_handlers, instance_name

LEAD_S = 0.5  # after the first key has a subscriber: the routes to the others settle too
MATCH_TIMEOUT_S = 5.0  # a recording replayed to nobody still plays, after this wait


@dataclass
class ReplaySummary:
    path: Path
    published: int = 0
    keys: int = 0
    seconds: float = 0.0
    late_ms_max: float = 0.0
    stopped: bool = False
    warnings: int = 0

    def line(self) -> str:
        how = "stopped" if self.stopped else "replayed"
        return (f"{how}: {self.published} messages on {self.keys} keys in {self.seconds:.1f} s from {self.path} "
                f"(latest {self.late_ms_max:.1f} ms behind schedule)")


class KeySelector:
    """Which recorded topics to replay: zenoh key-expression patterns, each relative to
    the recording's namespace or full (``sims/...``)."""

    def __init__(self, patterns: list[str] | None) -> None:
        self._default = not patterns
        try:
            self._exprs = [(p.startswith(keys.ROOT + "/"), zenoh.KeyExpr(p.strip("/"))) for p in patterns or []]
        except Exception as exc:  # noqa: BLE001 - zenoh rejects a malformed key expression with its own error
            raise ConfigError(f"setting 'keys': {exc}") from None
        self._cache: dict[str, bool] = {}

    def __call__(self, topic: str) -> bool:
        if self._default:
            return keys.relative(topic).split("/")[0] != "stats"
        hit = self._cache.get(topic)
        if hit is None:
            hit = any(e.intersects(zenoh.KeyExpr(topic if full else keys.relative(topic))) for full, e in self._exprs)
            self._cache[topic] = hit
        return hit


def wait_for_subscriber(node: Node, pub: Publisher, timeout_s: float = MATCH_TIMEOUT_S) -> bool:
    end = time.time_ns() + timeout_s * 1e9
    # a Zenoh bus's publisher is zenoh's: its matching_status (the stub says bool; it is a
    # MatchingStatus with .matching); the in-memory bus (tests of services) has none
    while not pub.matching_status.matching and time.time_ns() < end and not node.stop.is_set():  # type: ignore[attr-defined]
        node.serve_until(time.time_ns() + 20_000_000)
    return pub.matching_status.matching  # type: ignore[attr-defined]


@dataclass(frozen=True)
class _Record:
    topic: str
    message: BaseModel
    log_time_ns: int


class BagFrames:
    """A ROS 2 bag of the dVRK's topics, read as a recording of its kinematics frames
    (built as the live bridge builds them, see bridge_dvrk/rosbag.py)."""

    NAMESPACE = "bag"

    def __init__(self, path: Path, settings: Settings) -> None:
        self.bag = read_bag(path, settings.dvrk)
        self.topic = keys.kinematics(self.NAMESPACE)
        self.topics = {self.topic}
        self.warnings = [f"dropped {n} {why}" for why, n in sorted(self.bag.dropped.items())]

    def messages(self, select: Callable[[str], bool] | None = None) -> Iterator[_Record]:
        if select is None or select(self.topic):
            for f in self.bag.frames:
                yield _Record(self.topic, f, f.header.stamp_ns)

    def why(self) -> str:
        return ""


def _open(path: Path, settings: Settings) -> RecordingReader | BagFrames:
    return BagFrames(Path(path), settings) if is_rosbag(path) else RecordingReader(path)


def _payload(message: BaseModel | object) -> bytes:
    return encode(message) if isinstance(message, BaseModel) else msgpack.packb(message, use_bin_type=True)


def replay(settings: Settings, path: Path, rate: float = 1.0, as_fast_as_possible: bool = False,
           key_patterns: list[str] | None = None) -> ReplaySummary:
    if not rate > 0:
        raise ConfigError(f"setting 'rate': must be > 0 (got {rate})")
    reader = _open(path, settings)  # a file that is not a recording fails before going live
    select = KeySelector(key_patterns)
    summary = ReplaySummary(Path(path))
    node = Node(settings, "replay", instance_name())
    install_signal_handlers(node.stop)
    with node:
        ns = node.ns
        publishers: dict[str, Publisher] = {}

        def publisher(key: str) -> Publisher:
            if key not in publishers:
                if as_fast_as_possible:
                    assert node.session is not None
                    publishers[key] = node.session.declare_publisher(
                        key, congestion_control=zenoh.CongestionControl.BLOCK)
                else:
                    publishers[key] = node.publisher(key)
            return publishers[key]

        first_log: int | None = None
        start_ns = 0
        t0 = time.monotonic()
        try:
            for rec in reader.messages(select):
                if node.stop.is_set():
                    summary.stopped = True
                    break
                if first_log is None:
                    # the first message waits for a subscriber, then a lead for the routes
                    # to every other one: a message sent before its routes is lost
                    wait_for_subscriber(node, publisher(keys.rebase(rec.topic, ns)))
                    start_ns = time.time_ns() + round(LEAD_S * 1e9)
                    node.serve_until(start_ns)
                    t0 = time.monotonic()
                    first_log = rec.log_time_ns
                if not as_fast_as_possible:
                    due = start_ns + (rec.log_time_ns - first_log) / rate
                    node.serve_until(due)
                    if node.stop.is_set():
                        summary.stopped = True
                        break
                    summary.late_ms_max = max(summary.late_ms_max, (time.time_ns() - due) * 1e-6)
                publisher(keys.rebase(rec.topic, ns)).put(_payload(rec.message))
                node.published += 1
                summary.published += 1
            summary.seconds = time.monotonic() - t0
            summary.keys = len(publishers)
            node.extra["finished"] = 1
            if not node.stop.is_set():
                node.serve_until(time.time_ns() + 200_000_000)  # the last messages and stats go out
        finally:
            for pub in publishers.values():
                if as_fast_as_possible:
                    pub.undeclare()
    summary.warnings = len(reader.warnings)
    if summary.published == 0 and not summary.stopped:
        chosen = " ".join(key_patterns or []) or "any key"
        raise InputError(f"{path}: no messages to replay ({chosen}; recorded: "
                         f"{', '.join(sorted(reader.topics)) or 'none'}){reader.why()}")
    return summary
