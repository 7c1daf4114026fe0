"""A seeded, deterministic simulated dVRK driven by a virtual surgeon.

:class:`SimSurgeon` stands in for the robot: every :meth:`SimSurgeon.step` advances
the simulation by one tick of ``1 / rate_hz`` seconds and returns a
:class:`~sims.messages.KinematicsFrame` for both arms, with the ground-truth phase.
It is pure (no I/O, no wall clock); the same seed gives the same frames.

Virtual surgeon (the leaders, i.e. the hand controllers)
    The surgeon's hands go through a repeating, randomised sequence of phases.
    Each cycle is ``A -> neutral -> B -> neutral`` with ``(A, B)`` a random order of
    ``(coarse, fine)`` (the first neutral is dropped 30 % of the time). Phase
    durations: coarse 1.5-3 s, neutral 1.5-3 s, fine 2-4 s. Within a phase each
    hand makes back-to-back straight minimum-jerk sub-movements (bell-shaped speed,
    zero velocity at both ends, so phase changes are smooth):

    ========  ==================  =============================  =====================
    phase     sub-movement        peak speed (m/s)               direction vs tool z
    ========  ==================  =============================  =====================
    coarse    0.5-1.0 s           dominant arm 0.15-0.25,        across (90 deg)
                                  other arm 0.03-0.06
    neutral   0.6-1.2 s           0.04-0.07, arms within 10 %    45-60 deg
    fine      0.8-1.5 s           0.003-0.012, arms within 15 %  along (0 deg)
    ========  ==================  =============================  =====================

    The dominant arm of a coarse phase is drawn per phase. Within the allowed set of
    directions the surgeon prefers the one pointing home, the more so the further
    the hand is from home.

Tool orientation
    Each leader's rotation rolls slowly about the current motion direction (which
    keeps the angle between motion and tool axis exact during a sub-movement),
    0.02-0.12 rad/s, faster (0.2-0.5 rad/s) in the first sub-movement of a phase so
    the orientation is softly re-drawn at phase changes; it rotates about a random
    axis during a clutch.

Workspace and clutch
    Each leader must stay within 0.12 m of its home (left (-0.1, 0, 0), right
    (0.1, 0, 0)). When a planned sub-movement would leave it even in the homeward
    direction, the surgeon clutches: phase ``"clutch"`` for 0.4-0.8 s, ``clutch=True``,
    both leaders move back toward home (peak 0.08-0.14 m/s) while the followers
    hold; then the interrupted phase resumes for its remaining time. A voluntary
    clutch also happens every 20-40 s.

Tremor
    Physiological tremor (two 8-12 Hz sinusoids per axis, ~1e-4 m in all) is added
    to the leader positions. The reported leader velocity is the exact derivative
    of the voluntary motion, i.e. the derivative of the reported position up to the
    tremor (< 0.01 m/s).

Followers (the tools, patient-side frame)
    As the dVRK teleoperation does: follower rotation = leader rotation; each tick
    the follower position moves by ``msf * (leader position delta)`` and its
    velocity is ``msf * leader velocity``, both zero when clutched (``msf`` is the
    argument of :meth:`SimSurgeon.step`). Start at left (-0.05, 0, -0.1), right
    (0.05, 0, -0.1); ``following`` is always True, ``stale`` always False.

Timing is in seconds: all random draws happen at sub-movement boundaries, which are
fixed in time, so the trajectory does not depend on ``rate_hz`` (1-1000 Hz) except
through sampling.
"""

from __future__ import annotations

import math
from collections import deque
from typing import cast

import numpy as np

from sims.messages import ArmKinematics, Header, KinematicsFrame, Phase, Rot9, Side, Vec3

WORKSPACE_RADIUS = 0.12
LEADER_HOME = ((-0.1, 0.0, 0.0), (0.1, 0.0, 0.0))
FOLLOWER_START = ((-0.05, 0.0, -0.1), (0.05, 0.0, -0.1))

PHASE_DURATION = {"coarse": (1.5, 3.0), "neutral": (1.5, 3.0), "fine": (2.0, 4.0)}
SUBMOVE_DURATION = {"coarse": (0.5, 1.0), "neutral": (0.6, 1.2), "fine": (0.8, 1.5)}
COARSE_DOMINANT_SPEED = (0.15, 0.25)
COARSE_OTHER_SPEED = (0.03, 0.06)
NEUTRAL_SPEED, NEUTRAL_SPREAD = (0.04, 0.07), 0.10
FINE_SPEED, FINE_SPREAD = (0.003, 0.012), 0.15
NEUTRAL_ANGLE_DEG = (45.0, 60.0)
CLUTCH_DURATION = (0.4, 0.8)
CLUTCH_SPEED = (0.08, 0.14)
CLUTCH_TARGET_RADIUS = 0.02
VOLUNTARY_CLUTCH_INTERVAL = (20.0, 40.0)
DRIFT_RATE = (0.02, 0.12)  # rad/s
REDRAW_RATE = (0.2, 0.5)  # rad/s, first sub-movement of a phase
CLUTCH_ROTATION = 0.3  # rad, max per clutch
TREMOR_AMPLITUDE = 4e-5  # m, per sinusoid (two per axis)
TREMOR_FREQ = (8.0, 12.0)  # Hz

_MJ_PEAK = 1.875  # peak / mean speed of a minimum-jerk profile

Vec = list[float]


def _norm(v: Vec) -> float:
    return math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])


def _unit(v: Vec) -> Vec:
    n = _norm(v)
    return [v[0] / n, v[1] / n, v[2] / n]


def _dot(a: Vec, b: Vec) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _orthonormalize(r: Vec) -> Vec:
    """Gram-Schmidt on the rows of a row-major 3x3 matrix; keeps det +1."""
    x = _unit(r[0:3])
    y = r[3:6]
    d = _dot(x, y)
    y = _unit([y[0] - d * x[0], y[1] - d * x[1], y[2] - d * x[2]])
    z = [x[1] * y[2] - x[2] * y[1], x[2] * y[0] - x[0] * y[2], x[0] * y[1] - x[1] * y[0]]
    return x + y + z


def _matmul(a: Vec, b: Vec) -> Vec:
    return [
        sum(a[3 * i + k] * b[3 * k + j] for k in range(3)) for i in range(3) for j in range(3)
    ]


class _Arm:
    """One arm's state: current leader sub-movement, follower pose, tremor."""

    __slots__ = ("angle", "disp", "fpos", "home", "last_lpos", "p0", "r0", "ra", "rb", "tremor")

    def __init__(self, home: Vec, rot: Vec, fpos: Vec, tremor: list[tuple[float, float, float]]) -> None:
        self.home = home
        self.p0 = list(home)
        self.disp = [0.0, 0.0, 0.0]
        self.set_rotation(rot, [0.0, 0.0, 1.0], 0.0)
        self.fpos = list(fpos)
        self.last_lpos: Vec3 | None = None
        self.tremor = tremor  # (amplitude, omega, phase) for axis 0,0,1,1,2,2

    def set_rotation(self, r0: Vec, axis: Vec, angle: float) -> None:
        """R(theta) = (I + sin(theta) K + (1 - cos(theta)) K^2) R0, K = [axis]x."""
        self.r0 = r0
        x, y, z = axis
        k = [0.0, -z, y, z, 0.0, -x, -y, x, 0.0]
        self.ra = _matmul(k, r0)
        self.rb = _matmul(k, self.ra)
        self.angle = angle

    def rotation(self, s: float) -> Vec:
        th = self.angle * s
        sn, cs = math.sin(th), 1.0 - math.cos(th)
        r0, ra, rb = self.r0, self.ra, self.rb
        return [r0[i] + sn * ra[i] + cs * rb[i] for i in range(9)]

    def end_position(self) -> Vec:
        return [self.p0[i] + self.disp[i] for i in range(3)]

    def tool_axis(self) -> Vec:
        r = self.r0
        return [r[2], r[5], r[8]]


class SimSurgeon:
    """Simulated dVRK with a virtual surgeon; see the module docstring for the model."""

    def __init__(self, seed: int = 0, rate_hz: float = 60.0) -> None:
        if not 1.0 <= rate_hz <= 1000.0:
            raise ValueError("rate_hz must be within [1, 1000]")
        self.rate_hz = float(rate_hz)
        self._rng = np.random.default_rng(seed)
        self._tick = 0
        rng = self._rng
        self._arms: list[_Arm] = []
        for home, fstart in zip(LEADER_HOME, FOLLOWER_START):
            q = [float(rng.normal()) for _ in range(4)]
            n = math.sqrt(sum(c * c for c in q))
            w, x, y, z = (c / n for c in q)
            rot = [
                1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
                2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
                2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
            ]  # fmt: skip
            tremor = [
                (TREMOR_AMPLITUDE, 2.0 * math.pi * float(rng.uniform(*TREMOR_FREQ)), float(rng.uniform(0, 2 * math.pi)))
                for _ in range(6)
            ]
            self._arms.append(_Arm(list(home), rot, list(fstart), tremor))
        self._queue: deque[Phase] = deque()
        self._next_voluntary_clutch = float(rng.uniform(*VOLUNTARY_CLUTCH_INTERVAL))
        self._kind = self._pop_phase()
        self._phase_end = float(rng.uniform(*PHASE_DURATION[self._kind]))
        self._new_phase = True
        self._dominant = int(rng.integers(2))
        self._resume: tuple[Phase, float] | None = None
        self._t0 = 0.0
        self._t1 = 0.0
        self._plan(0.0)

    # -- public ------------------------------------------------------------------

    @property
    def phase(self) -> Phase:
        """Current ground-truth phase: "fine", "neutral", "coarse" or "clutch"."""
        return self._kind

    @property
    def time_s(self) -> float:
        """Simulated time of the last frame, in seconds."""
        return self._tick / self.rate_hz

    def step(self, msf: float, seq: int, stamp_ns: int) -> KinematicsFrame:
        """Advance one tick of 1/rate_hz seconds and return the frame (both arms)."""
        self._tick += 1
        t = self._tick / self.rate_hz
        while t >= self._t1:
            self._advance()
        dur = self._t1 - self._t0
        tau = (t - self._t0) / dur
        tau2 = tau * tau
        s = tau2 * tau * (10.0 + tau * (-15.0 + 6.0 * tau))
        ds = 30.0 * tau2 * (1.0 - tau) * (1.0 - tau) / dur
        clutch = self._kind == "clutch"
        fmsf = 0.0 if clutch else float(msf)
        arms = []
        for arm in self._arms:
            p0, d, tr = arm.p0, arm.disp, arm.tremor
            lpos = (
                p0[0] + d[0] * s + tr[0][0] * math.sin(tr[0][1] * t + tr[0][2]) + tr[1][0] * math.sin(tr[1][1] * t + tr[1][2]),  # noqa: E501 - one axis a line
                p0[1] + d[1] * s + tr[2][0] * math.sin(tr[2][1] * t + tr[2][2]) + tr[3][0] * math.sin(tr[3][1] * t + tr[3][2]),  # noqa: E501 - one axis a line
                p0[2] + d[2] * s + tr[4][0] * math.sin(tr[4][1] * t + tr[4][2]) + tr[5][0] * math.sin(tr[5][1] * t + tr[5][2]),  # noqa: E501 - one axis a line
            )  # fmt: skip
            lvel = (d[0] * ds, d[1] * ds, d[2] * ds)
            rot = cast(Rot9, tuple(arm.rotation(s)))  # a 3x3 matrix, row-major: nine by construction
            last = arm.last_lpos
            fp = arm.fpos
            if last is not None and fmsf != 0.0:
                fp[0] += fmsf * (lpos[0] - last[0])
                fp[1] += fmsf * (lpos[1] - last[1])
                fp[2] += fmsf * (lpos[2] - last[2])
            arm.last_lpos = lpos
            arms.append(
                ArmKinematics.model_construct(
                    leader=Side.model_construct(position=lpos, rotation=rot, velocity=lvel),
                    follower=Side.model_construct(
                        position=(fp[0], fp[1], fp[2]),
                        rotation=rot,
                        velocity=(fmsf * lvel[0], fmsf * lvel[1], fmsf * lvel[2]),
                    ),
                    following=True,
                )
            )
        return KinematicsFrame.model_construct(
            header=Header.model_construct(seq=seq, stamp_ns=stamp_ns),
            left=arms[0],
            right=arms[1],
            clutch=clutch,
            stale=False,
            phase=self._kind,
        )

    # -- planning ------------------------------------------------------------------

    def _pop_phase(self) -> Phase:
        if not self._queue:
            rng = self._rng
            pair: tuple[Phase, Phase] = ("coarse", "fine") if rng.random() < 0.5 else ("fine", "coarse")
            a, b = pair
            cycle: list[Phase] = [a, "neutral", b, "neutral"]
            if rng.random() < 0.3:
                del cycle[1]
            self._queue.extend(cycle)
        return self._queue.popleft()

    def _start_phase(self, kind: Phase, t0: float) -> None:
        self._kind = kind
        self._phase_end = t0 + float(self._rng.uniform(*PHASE_DURATION[kind]))
        self._new_phase = True
        self._dominant = int(self._rng.integers(2))

    def _advance(self) -> None:
        """Finish the current sub-movement at its end time and plan the next one."""
        t0 = self._t1
        for arm in self._arms:
            arm.p0 = arm.end_position()
            arm.disp = [0.0, 0.0, 0.0]
            arm.set_rotation(_orthonormalize(arm.rotation(1.0)), [0.0, 0.0, 1.0], 0.0)
        if self._kind == "clutch":
            assert self._resume is not None
            kind, remaining = self._resume
            self._resume = None
            self._kind = kind
            self._phase_end = t0 + remaining
        if self._phase_end - t0 < SUBMOVE_DURATION[self._kind][0]:
            self._start_phase(self._pop_phase(), t0)
        self._plan(t0)

    def _plan(self, t0: float) -> None:
        rng = self._rng
        if t0 >= self._next_voluntary_clutch:
            self._next_voluntary_clutch = t0 + float(rng.uniform(*VOLUNTARY_CLUTCH_INTERVAL))
            self._plan_clutch(t0)
            return
        kind = self._kind
        lo, hi = SUBMOVE_DURATION[kind]
        dur = float(rng.uniform(lo, hi))
        remaining = self._phase_end - t0
        if remaining - dur < lo:
            dur = remaining
        if kind == "coarse":
            speeds = [float(rng.uniform(*COARSE_OTHER_SPEED)) for _ in range(2)]
            speeds[self._dominant] = float(rng.uniform(*COARSE_DOMINANT_SPEED))
        else:
            rng_speed, spread = (NEUTRAL_SPEED, NEUTRAL_SPREAD) if kind == "neutral" else (FINE_SPEED, FINE_SPREAD)
            base = float(rng.uniform(*rng_speed))
            speeds = [base * float(rng.uniform(1.0 - spread, 1.0 + spread)) for _ in range(2)]
        rate_range = REDRAW_RATE if self._new_phase else DRIFT_RATE
        plans = []
        for arm, speed in zip(self._arms, speeds):
            rand_dir = [float(rng.normal()) for _ in range(3)]
            alpha = math.radians(float(rng.uniform(*NEUTRAL_ANGLE_DEG)))
            sign = 1.0 if rng.random() < 0.5 else -1.0
            rate = float(rng.uniform(*rate_range)) * (1.0 if rng.random() < 0.5 else -1.0)
            amp = speed * dur / _MJ_PEAK
            disp = None
            for homeward in (False, True):
                u = self._direction(arm, kind, rand_dir, alpha, sign, homeward)
                cand = [u[i] * amp for i in range(3)]
                end = [arm.p0[i] + cand[i] - arm.home[i] for i in range(3)]
                if _norm(end) <= WORKSPACE_RADIUS:
                    disp = cand
                    break
            if disp is None:
                self._plan_clutch(t0)
                return
            plans.append((disp, u, rate * dur))
        for arm, (disp, u, angle) in zip(self._arms, plans):
            arm.disp = disp
            arm.set_rotation(arm.r0, u, angle)
        self._new_phase = False
        self._t0, self._t1 = t0, t0 + dur

    def _direction(self, arm: _Arm, kind: str, rand_dir: Vec, alpha: float, sign: float, homeward: bool) -> Vec:
        z = arm.tool_axis()
        h = [arm.home[i] - arm.p0[i] for i in range(3)]
        ratio = _norm(h) / WORKSPACE_RADIUS
        hz = _dot(h, z)
        hp = [h[i] - hz * z[i] for i in range(3)]
        nhp = _norm(hp)
        if (homeward or ratio > 0.4) and abs(hz) > 1e-9:
            sign = 1.0 if hz > 0.0 else -1.0
        if kind == "fine":
            return [sign * z[i] for i in range(3)]
        gz = _dot(rand_dir, z)
        e = [rand_dir[i] - gz * z[i] for i in range(3)]
        ne = _norm(e)
        if ne < 1e-9:  # degenerate draw: any perpendicular
            e = [z[1], -z[0], 0.0] if abs(z[2]) < 0.9 else [0.0, z[2], -z[1]]
            ne = _norm(e)
        e = [c / ne for c in e]
        if nhp > 1e-9:
            w = 1e6 if homeward else 4.0 * ratio * ratio
            e = _unit([e[i] + w * hp[i] / nhp for i in range(3)])
        if kind == "coarse":
            return e
        ca, sa = math.cos(alpha), math.sin(alpha)
        return [ca * sign * z[i] + sa * e[i] for i in range(3)]

    def _plan_clutch(self, t0: float) -> None:
        rng = self._rng
        if self._kind != "clutch":
            self._resume = (self._kind, max(self._phase_end - t0, 0.0))
        self._kind = "clutch"
        dur = float(rng.uniform(*CLUTCH_DURATION))
        max_amp = float(rng.uniform(*CLUTCH_SPEED)) * dur / _MJ_PEAK
        for arm in self._arms:
            off = [float(rng.normal()) for _ in range(3)]
            off = _unit(off) if _norm(off) > 1e-12 else [0.0, 0.0, 0.0]
            r = CLUTCH_TARGET_RADIUS * float(rng.random())
            delta = [arm.home[i] + r * off[i] - arm.p0[i] for i in range(3)]
            n = _norm(delta)
            if n > max_amp:
                delta = [c * max_amp / n for c in delta]
            axis = _unit([float(rng.normal()) for _ in range(3)])
            arm.disp = delta
            arm.set_rotation(arm.r0, axis, float(rng.uniform(-CLUTCH_ROTATION, CLUTCH_ROTATION)))
        self._t0, self._t1 = t0, t0 + dur
