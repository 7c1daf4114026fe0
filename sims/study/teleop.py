"""The follower and the clutch, as dVRK's teleoperation moves them (pure, plain floats).

Per arm, while following: the follower's setpoint moves by ``msf x`` the hand's
displacement since the last sample (translation only is scaled, as the dVRK teleop does);
while clutched it holds, and at release the teleop re-anchors on the hand where it is
then, so the follower does not jump. The PSM tracks its setpoint as a critically damped
second-order system of natural frequency ``follower_bandwidth_hz`` (a servo loop does not
follow a 10 Hz tremor one-to-one), integrated exactly for a setpoint held over a sample.

The instrument's shaft passes through a remote centre of motion (RCM) above the board,
so the tool z axis (the third column of the rotation) is the unit vector from the RCM to
the tip; the hand controller's orientation is aligned with the tool's, as the dVRK does,
so leader and follower share that rotation.
"""

from __future__ import annotations

import math

from sims.messages import ARMS, Arm, Rot9

Vec = tuple[float, float, float]


def shaft_rotation(tip: Vec, rcm: Vec) -> Rot9:
    """Row-major rotation whose z axis points from the RCM to the tip."""
    zx, zy, zz = tip[0] - rcm[0], tip[1] - rcm[1], tip[2] - rcm[2]
    n = math.sqrt(zx * zx + zy * zy + zz * zz)
    zx, zy, zz = zx / n, zy / n, zz / n
    # x: horizontal and perpendicular to the shaft (the shaft is never vertical here:
    # the RCM is off to the side of the board); y = z cross x
    xx, xy = -zy, zx
    m = math.hypot(xx, xy)
    if m < 1e-9:
        xx, xy = 1.0, 0.0
        m = 1.0
    xx, xy, xz = xx / m, xy / m, 0.0
    yx, yy, yz = zy * xz - zz * xy, zz * xx - zx * xz, zx * xy - zy * xx
    return (xx, yx, zx, xy, yy, zy, xz, yz, zz)


class Teleop:
    """Both arms' followers, driven by the hands, the clutch and the current MSF."""

    def __init__(self, follower_start: dict[str, Vec], rcm: dict[str, Vec], hands: dict[str, Vec],
                 bandwidth_hz: float, dt: float) -> None:
        self.rcm = rcm
        self.setpoint = {a: list(follower_start[a]) for a in ARMS}
        self.position = {a: list(follower_start[a]) for a in ARMS}
        self.velocity = {a: [0.0, 0.0, 0.0] for a in ARMS}
        self._anchor: dict[str, Vec] | None = dict(hands)
        self._w = 2.0 * math.pi * bandwidth_hz
        self._dt = dt
        self._decay = math.exp(-self._w * dt)

    def step(self, hands: dict[str, Vec], clutch: bool, msf: float) -> None:
        """Advance one sample: hands are this sample's hand positions."""
        if clutch:
            self._anchor = None
        else:
            if self._anchor is None:  # re-anchor at release
                self._anchor = dict(hands)
            for a in ARMS:
                h, h0, sp = hands[a], self._anchor[a], self.setpoint[a]
                sp[0] += msf * (h[0] - h0[0])
                sp[1] += msf * (h[1] - h0[1])
                sp[2] += msf * (h[2] - h0[2])
            self._anchor = dict(hands)
        w, dt, decay = self._w, self._dt, self._decay
        for a in ARMS:
            x, v, u = self.position[a], self.velocity[a], self.setpoint[a]
            for i in range(3):
                e0 = x[i] - u[i]
                if -1e-12 < e0 < 1e-12 and -1e-9 < v[i] < 1e-9:
                    # settled: stop here, before the decay reaches subnormal floats (slow)
                    x[i], v[i] = u[i], 0.0
                    continue
                b = v[i] + w * e0
                x[i] = u[i] + (e0 + b * dt) * decay
                v[i] = (v[i] - w * b * dt) * decay

    def tip(self, arm: Arm) -> Vec:
        p = self.position[arm]
        return (p[0], p[1], p[2])

    def rotation(self, arm: Arm) -> Rot9:
        return shaft_rotation(self.tip(arm), self.rcm[arm])
