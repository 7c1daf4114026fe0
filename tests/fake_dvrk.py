"""A fake dVRK for the tests: a Zenoh session that speaks the robot's real wire format.

Written from rmw_zenoh's docs/design.md and zenoh-bridge-ros2dds' docs, independently
of bridge_dvrk.ros (which it checks):

- rmw_zenoh: data on ``{domain}/{topic}/{pkg}::msg::dds_::{Type}_/{hash}`` with the
  33-byte attachment; liveliness tokens ``@ros2_lv/...`` for its node, its publishers
  and its set_scale subscription; it reads the graph from the tokens and, like dVRK,
  publishes a topic only when a subscription for it (same name and type) is in it.
- ros2dds: data on ``{namespace}/{topic}``, raw CDR, no tokens.

The console part subscribes to set_scale (the console's and each PSM teleop's) on the
exact key its ROS subscription would, decodes every sample with rosbags and reports the
applied scale on each teleop's ``/{MTM}_{PSM}/scale`` (and the console's request echo on
/console/teleop/scale). This fake is one peer on the test's loopback bus: for the robot
PC's real topology (rmw_zenohd, localhost-only nodes, latched events) see robot_pc.py.
Production code never imports this module.
"""

from __future__ import annotations

import json
import math
import struct
import threading
import time
from dataclasses import dataclass, field

import zenoh
from rosbags.typesys import Stores, get_typestore

POSE = "geometry_msgs/msg/PoseStamped"
TWIST = "geometry_msgs/msg/TwistStamped"
JOY = "sensor_msgs/msg/Joy"
BOOL = "std_msgs/msg/Bool"
FLOAT64 = "std_msgs/msg/Float64"

ENTITY_KINDS = ("NN", "MP", "MS", "SS", "SC")
PAIRS = ("MTML_PSM2", "MTMR_PSM1")
SET_SCALES = ("/console/teleop/set_scale", *(f"/{p}/set_scale" for p in PAIRS))


def dds(ros_type: str) -> str:
    pkg, kind, name = ros_type.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def _qos_ok(qos: str) -> bool:
    """rmw_zenoh's keyexpr_to_qos: 6 ':'-parts; history, deadline, lifespan with 2
    ','-parts, liveliness with 3; numbers or empty (= default)."""
    parts = qos.split(":")
    if len(parts) < 6:
        return False
    need = {2: 2, 3: 2, 4: 2, 5: 3}
    for i, n in need.items():
        sub = parts[i].split(",")
        if len(sub) < n or not all(s == "" or s.isdigit() for s in sub):
            return False
    return all(p == "" or p.isdigit() for p in parts[:2])


@dataclass(frozen=True)
class Entity:
    """A parsed rmw_zenoh liveliness token (liveliness_utils.cpp, Entity::make)."""

    key: str
    domain: int
    zid: str
    nid: str
    id: str
    kind: str
    namespace: str
    node: str
    topic: str | None = None
    type: str | None = None
    hash: str | None = None
    qos: str | None = None


def parse_token(key: str) -> Entity:
    """As rmw_zenoh's graph cache reads a token; ValueError where it would reject it."""
    parts = key.split("/")
    if len(parts) < 9 or any(p == "" for p in parts):
        raise ValueError(f"token needs >= 9 non-empty parts: {key}")
    if parts[0] != "@ros2_lv" or parts[5] not in ENTITY_KINDS:
        raise ValueError(f"bad admin space or entity kind: {key}")
    demangle = lambda s: s.replace("%", "/")
    common = dict(key=key, domain=int(parts[1]), zid=parts[2], nid=parts[3], id=parts[4], kind=parts[5],
                  namespace=demangle(parts[7]), node=demangle(parts[8]))
    if parts[5] == "NN":
        return Entity(**common)
    if len(parts) != 13 or not _qos_ok(parts[12]):
        raise ValueError(f"entity token needs topic, type, hash and a valid QoS: {key}")
    return Entity(**common, topic=demangle(parts[9]), type=parts[10], hash=parts[11], qos=parts[12])


@dataclass
class SetScale:
    value: float
    key: str
    received_s: float  # monotonic
    attachment: tuple[int, int, bytes] | None  # seq, stamp_ns, gid


@dataclass
class FakeDvrk:
    endpoint: str
    scheme: str = "rmw_zenoh"  # or "ros2dds"
    domain: int = 0
    namespace: str | None = None  # zenoh-bridge-ros2dds 'namespace'
    distro: str = "jazzy"
    echo_scale: bool = True  # the console reports the scale it applied
    set_scales: list[SetScale] = field(default_factory=list)
    graph: dict[str, Entity] = field(default_factory=dict)
    bad_set_scale: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.ts = get_typestore(Stores.ROS2_HUMBLE if self.distro == "humble" else Stores.ROS2_JAZZY)
        self.zid = ""
        self._seq: dict[str, int] = {}
        self._lock = threading.Lock()
        self._held: list = []
        self.override_scale: float | None = None  # the console applies this instead

    # wire format ------------------------------------------------------------------------
    def type_hash(self, ros_type: str) -> str:
        return "TypeHashNotSupported" if self.distro == "humble" else self.ts.hash_rihs01(ros_type)

    def key(self, topic: str, ros_type: str) -> str:
        if self.scheme == "rmw_zenoh":
            return f"{self.domain}/{topic.strip('/')}/{dds(ros_type)}/{self.type_hash(ros_type)}"
        prefix = f"{self.namespace.strip('/')}/" if self.namespace else ""
        return prefix + topic.strip("/")

    def cdr(self, ros_type: str, **fields: object) -> bytes:
        return bytes(self.ts.serialize_cdr(self.ts.types[ros_type](**fields), ros_type, little_endian=True))

    def _gid(self, topic: str) -> bytes:
        return (topic.encode() * 16)[:16]

    def _attachment(self, topic: str) -> bytes | None:
        if self.scheme != "rmw_zenoh":
            return None
        self._seq[topic] = self._seq.get(topic, 0) + 1
        return struct.pack("<qqB16s", self._seq[topic], time.time_ns(), 16, self._gid(topic))

    # lifecycle --------------------------------------------------------------------------
    def __enter__(self) -> FakeDvrk:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("connect/endpoints", json.dumps([self.endpoint]))
        conf.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"]))
        self.session = zenoh.open(conf)
        self.zid = str(self.session.info.zid())
        if self.scheme == "rmw_zenoh":
            self._held.append(self.session.liveliness().declare_subscriber(
                f"@ros2_lv/{self.domain}/**", self._on_token, history=True))
            self._declare_tokens()
        for topic in SET_SCALES:
            self._held.append(self.session.declare_subscriber(self.key(topic, FLOAT64), self._on_set_scale))
        return self

    def __exit__(self, *exc: object) -> None:
        for thing in reversed(self._held):
            thing.undeclare()
        self.session.close()

    def _declare_tokens(self) -> None:
        base = f"@ros2_lv/{self.domain}/{self.zid}/0"
        qos = "::,10:,:,:,,"
        tokens = [f"{base}/0/NN/%/%/console"]
        pubs = [("/MTML/measured_cp", POSE), ("/MTMR/measured_cp", POSE), ("/PSM1/measured_cp", POSE),
                ("/PSM2/measured_cp", POSE), ("/console/clutch", JOY), ("/console/teleop/scale", FLOAT64),
                ("/MTML_PSM2/scale", FLOAT64), ("/MTMR_PSM1/scale", FLOAT64)]
        for i, (topic, typ) in enumerate(pubs, start=1):
            tokens.append(f"{base}/{i}/MP/%/%/console/{topic.replace('/', '%')}/{dds(typ)}/{self.type_hash(typ)}/{qos}")
        for i, topic in enumerate(SET_SCALES, start=90):
            tokens.append(f"{base}/{i}/MS/%/%/console/{topic.replace('/', '%')}/{dds(FLOAT64)}/{self.type_hash(FLOAT64)}/{qos}")
        for t in tokens:
            self._held.append(self.session.liveliness().declare_token(t))

    # the ROS graph (rmw_zenoh) ---------------------------------------------------------------
    def _on_token(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        with self._lock:
            if sample.kind == zenoh.SampleKind.DELETE:
                self.graph.pop(key, None)
                return
            try:
                self.graph[key] = parse_token(key)
            except ValueError:
                self.graph[key] = Entity(key=key, domain=-1, zid="", nid="", id="", kind="INVALID",
                                         namespace="", node="")

    def entities(self, kind: str | None = None, other_than_me: bool = True) -> list[Entity]:
        with self._lock:
            found = list(self.graph.values())
        return [e for e in found if (kind is None or e.kind == kind) and (not other_than_me or e.zid != self.zid)]

    def has_subscriber(self, topic: str, ros_type: str) -> bool:
        """rmw_zenoh's count of matched subscriptions: same topic name and type."""
        return any(e.topic == topic and e.type == dds(ros_type) for e in self.entities("MS"))

    # publishing, as the dVRK does ------------------------------------------------------------
    def publish(self, topic: str, ros_type: str, payload: bytes, key: str | None = None) -> bool:
        """Publish one sample; like dVRK (rmw_zenoh) only when someone subscribes."""
        if self.scheme == "rmw_zenoh" and key is None and not self.has_subscriber(topic, ros_type):
            return False
        self.session.put(key or self.key(topic, ros_type), payload, attachment=self._attachment(topic))
        return True

    def pose(self, arm: str, position: tuple, quat_xyzw: tuple) -> bool:
        T = self.ts.types
        msg = T[POSE](
            header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id=arm),
            pose=T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](x=position[0], y=position[1], z=position[2]),
                orientation=T["geometry_msgs/msg/Quaternion"](x=quat_xyzw[0], y=quat_xyzw[1], z=quat_xyzw[2], w=quat_xyzw[3]),
            ),
        )
        return self.publish(f"/{arm}/measured_cp", POSE, bytes(self.ts.serialize_cdr(msg, POSE, little_endian=True)))

    def twist(self, arm: str, linear: tuple) -> bool:
        T = self.ts.types
        v3 = T["geometry_msgs/msg/Vector3"]
        msg = T[TWIST](
            header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id=arm),
            twist=T["geometry_msgs/msg/Twist"](linear=v3(x=linear[0], y=linear[1], z=linear[2]), angular=v3(x=0.0, y=0.0, z=0.0)),
        )
        return self.publish(f"/{arm}/measured_cv", TWIST, bytes(self.ts.serialize_cdr(msg, TWIST, little_endian=True)))

    def clutch(self, pressed: bool) -> bool:
        import numpy as np

        T = self.ts.types
        msg = T[JOY](
            header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id=""),
            axes=np.array([], dtype=np.float32), buttons=np.array([1 if pressed else 0], dtype=np.int32),
        )
        return self.publish("/console/clutch", JOY, bytes(self.ts.serialize_cdr(msg, JOY, little_endian=True)))

    def following(self, mtm: str, psm: str, value: bool) -> bool:
        return self.publish(f"/{mtm}_{psm}/following", BOOL, self.cdr(BOOL, data=value))

    def report_scale(self, value: float, pairs: tuple[str, ...] = PAIRS) -> bool:
        """The teleops' applied scale (someone, or the console, set it)."""
        return all([self.publish(f"/{pair}/scale", FLOAT64, self.cdr(FLOAT64, data=value)) for pair in pairs])

    # the console's set_scale subscription ---------------------------------------------------
    def _on_set_scale(self, sample: zenoh.Sample) -> None:
        raw = sample.payload.to_bytes()
        try:
            value = float(self.ts.deserialize_cdr(raw, FLOAT64).data)  # type: ignore[attr-defined]  # a decoded ROS message
        except Exception as exc:  # the test asserts this list stays empty  # noqa: BLE001
            self.bad_set_scale.append(f"{type(exc).__name__}: {exc}")
            return
        att = None
        if sample.attachment is not None:
            data = sample.attachment.to_bytes()
            if len(data) == 33 and data[16] == 16:
                att = struct.unpack("<qqB16s", data)
                att = (att[0], att[1], att[3])
            else:
                self.bad_set_scale.append(f"attachment of {len(data)} bytes")
        elif self.scheme == "rmw_zenoh":
            self.bad_set_scale.append("no attachment: rmw_zenoh would drop this sample")
        if not math.isfinite(value):
            self.bad_set_scale.append(f"non-finite set_scale {value}")
        with self._lock:
            self.set_scales.append(SetScale(value, str(sample.key_expr), time.monotonic(), att))
        if self.echo_scale:
            applied = value if self.override_scale is None else self.override_scale
            key = str(sample.key_expr)
            if "console" in key:  # the console sets every teleop, then echoes the request
                self.report_scale(applied)
                self.publish("/console/teleop/scale", FLOAT64, self.cdr(FLOAT64, data=value))
            else:
                self.report_scale(applied, tuple(p for p in PAIRS if f"/{p}/" in f"/{key}/"))

    def values(self) -> list[float]:
        with self._lock:
            return [s.value for s in self.set_scales]
