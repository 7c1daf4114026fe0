"""The three kinematic features of the SIMS paper, pure and synchronous.

Each feature is normalised to [0, 1]; small = fine, large = coarse.

- f1 linear speed:       min(|v| / v_ref, 1)
- f2 tool alignment:     1 - |v.d| / (|v| |d|), d = tool z axis (third column of R);
                         0 (fine) when |v| < min_speed, where there is no direction
- f3 dual-arm coordination over samples k = t-N .. t inclusive (fewer at the start):
                         sum_k |mL - mR| / (sum_k (mL + mR) + eps)

v and d come from the same side (leader by default: the follower's motion is scaled
by the MSF, so computing on it would feed the MSF back into its own input).

A frame is admitted first (:meth:`FeatureExtractor.admit`, live and offline alike): by
the seq and source rule of ``sims/streams.py`` (a restart of the stream starts the
velocity filter and the f3 window afresh), and only if every number the features use
(both arms' velocities, or positions for a finite difference, and this arm's tool axis)
is within ``KINEMATICS_LIMIT`` (1e3 m, m/s): no dVRK moves near that, and within it no
feature can overflow to inf or NaN (an input of 1e308 would).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING

from sims.messages import Arm, Features, KinematicsFrame, Side
from sims.streams import NEXT, RESTART, StreamGate

if TYPE_CHECKING:
    from sims.config import Settings

EPS = 1e-9
KINEMATICS_LIMIT = 1e3  # |x| of any position (m), rotation entry or velocity (m/s)
OUT_OF_RANGE = "out_of_range"

Vec = tuple[float, float, float]


def speed_feature(v: Vec, v_ref: float) -> float:
    return min(math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]) / v_ref, 1.0)


def alignment_feature(v: Vec, d: Vec, min_speed: float) -> float:
    nv = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    nd = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
    if nv < min_speed or nd == 0.0:
        return 0.0
    cos = abs(v[0] * d[0] + v[1] * d[1] + v[2] * d[2]) / (nv * nd)
    return max(0.0, 1.0 - min(cos, 1.0))


def tool_axis(rotation: tuple[float, ...]) -> Vec:
    """Third column of a row-major 3x3 rotation matrix."""
    return (rotation[2], rotation[5], rotation[8])


@dataclass(frozen=True)
class FeatureParams:
    v_ref: float = 0.2
    min_speed: float = 1e-6
    window: int = 30
    fd_alpha: float = 0.5
    velocity_source: str = "leader"
    stale_timeout_s: float = 0.25
    seq_window: int = 1000


def _in_range(values: tuple[float, ...], limit: float = KINEMATICS_LIMIT) -> bool:
    return -limit <= min(values) and max(values) <= limit


class _Velocity:
    """The source's velocity if it has one, else a low-pass filtered finite difference."""

    def __init__(self, alpha: float) -> None:
        self._alpha = alpha
        self._last_pos: Vec | None = None
        self._last_t: float | None = None
        self._v: Vec = (0.0, 0.0, 0.0)

    def update(self, side: Side, t: float) -> Vec:
        v = side.velocity
        if v is None:
            p = side.position
            if self._last_pos is None or self._last_t is None or t <= self._last_t:
                v = self._v
            else:
                dt = t - self._last_t
                lp, w = self._last_pos, self._v
                raw = ((p[0] - lp[0]) / dt, (p[1] - lp[1]) / dt, (p[2] - lp[2]) / dt)
                a = self._alpha
                v = (a * raw[0] + (1.0 - a) * w[0], a * raw[1] + (1.0 - a) * w[1], a * raw[2] + (1.0 - a) * w[2])
        self._last_pos, self._last_t, self._v = side.position, t, v
        return v


class FeatureExtractor:
    """Features of one arm from a stream of kinematics frames (both arms needed for f3)."""

    def __init__(self, arm: Arm, params: FeatureParams | None = None) -> None:
        self.arm = arm
        self.params = params or FeatureParams()
        self.gate = StreamGate(self.params.stale_timeout_s, self.params.seq_window)
        self.starts = 0  # streams begun: the first, then each restart
        self._leader = self.params.velocity_source == "leader"
        self._is_left = arm == "left"
        self._fresh_state()

    def _fresh_state(self) -> None:
        self._vel_left = _Velocity(self.params.fd_alpha)
        self._vel_right = _Velocity(self.params.fd_alpha)
        n = self.params.window + 1  # t-N .. t inclusive
        self._diff: deque[float] = deque(maxlen=n)
        self._total: deque[float] = deque(maxlen=n)

    def admit(self, frame: KinematicsFrame, now_ns: int) -> str | None:
        """None if ``frame`` may be turned into features (call :meth:`update` next), else
        why not: OUT_OF_RANGE or a refusal of the seq and source rule. ``now_ns``: the
        arrival clock live, the frame's stamp offline."""
        # what the features use: both arms' velocity (or positions, for a finite
        # difference) on the chosen side, and this arm's tool axis
        left, right = frame.left, frame.right
        ls, rs = (left.leader, right.leader) if self._leader else (left.follower, right.follower)
        lv, rv, rot = ls.velocity, rs.velocity, (ls if self._is_left else rs).rotation
        if not (_in_range(ls.position if lv is None else lv) and _in_range(rs.position if rv is None else rv)
                and _in_range((rot[2], rot[5], rot[8]))):
            return OUT_OF_RANGE
        h = frame.header
        verdict = self.gate.check(h.source, h.seq, now_ns)
        if verdict == RESTART:
            self._fresh_state()  # a new stream (or the first): nothing of an old one carries over
            self.starts += 1
            return None
        return None if verdict == NEXT else verdict

    def update(self, frame: KinematicsFrame) -> tuple[float, float, float]:
        # both arms' speeds for f3; this arm's velocity and tool axis for f1, f2
        p = self.params
        left, right = frame.left, frame.right
        ls, rs = (left.leader, right.leader) if self._leader else (left.follower, right.follower)
        t = frame.header.stamp_ns * 1e-9
        vl = self._vel_left.update(ls, t)
        vr = self._vel_right.update(rs, t)
        sl = math.sqrt(vl[0] * vl[0] + vl[1] * vl[1] + vl[2] * vl[2])
        sr = math.sqrt(vr[0] * vr[0] + vr[1] * vr[1] + vr[2] * vr[2])
        if self._is_left:
            side, v, speed = ls, vl, sl
        else:
            side, v, speed = rs, vr, sr
        f1 = min(speed / p.v_ref, 1.0)  # speed_feature, with the speed already at hand
        f2 = alignment_feature(v, tool_axis(side.rotation), p.min_speed)
        diff, total = self._diff, self._total
        diff.append(abs(sl - sr))
        total.append(sl + sr)
        f3 = min(sum(diff) / (sum(total) + EPS), 1.0)
        return f1, f2, f3

    def step(self, frame: KinematicsFrame) -> Features:
        f1, f2, f3 = self.update(frame)
        return Features.model_construct(header=frame.header, arm=self.arm, f1=f1, f2=f2, f3=f3)

    @classmethod
    def from_settings(cls, arm: Arm, settings: Settings) -> FeatureExtractor:
        return cls(
            arm,
            FeatureParams(
                v_ref=settings.v_ref,
                min_speed=settings.min_speed,
                window=settings.window,
                fd_alpha=settings.fd_alpha,
                velocity_source=settings.velocity_source,
                stale_timeout_s=settings.stale_timeout_s,
                seq_window=settings.seq_window,
            ),
        )
