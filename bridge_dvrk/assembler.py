"""Latest dVRK samples in, one KinematicsFrame a tick out.

The robot's topics arrive at their own rates and times; the pipeline wants one frame a
tick with both arms. :class:`FrameAssembler` keeps the newest sample of each input with
its arrival time (monotonic seconds, passed in: pure, no clock) and builds the frame:

- positions and rotations from each side's measured_cp (leader = MTM, follower = PSM);
- velocity from measured_cv when a fresh one is there, else None, so that the feature
  extractor differentiates positions rather than trusting an old twist;
- ``stale`` when any pose is older than ``input_timeout_s``: the frame still goes out
  (the pipeline then fails safe) but is never passed off as fresh;
- clutch and following are events, not streams (the console publishes them on change,
  latched), so they hold their last value and never go stale; following is False until
  told (the teleop starts not following), the clutch released.

No frame exists until every pose has arrived once: there is nothing true to put in it.
"""

from __future__ import annotations

from typing import cast

from sims.messages import ARMS, Arm, ArmKinematics, Header, KinematicsFrame, Rot9, Side, Vec3

SIDES = ("leader", "follower")


class FrameAssembler:
    def __init__(self, input_timeout_s: float) -> None:
        if not input_timeout_s > 0:
            raise ValueError("input_timeout_s must be > 0")
        self.input_timeout_s = input_timeout_s
        self._pose: dict[tuple[str, str], tuple[Vec3, Rot9, float]] = {}
        self._velocity: dict[tuple[str, str], tuple[Vec3, float]] = {}
        self._following: dict[str, bool] = {arm: False for arm in ARMS}
        self.following_known: set[str] = set()
        self._gripper: dict[str, tuple[float, float]] = {}
        self.clutch = False

    # samples ----------------------------------------------------------------------------
    def pose(self, arm: Arm, side: str, position: Vec3, rotation: Rot9, now_s: float) -> None:
        self._pose[(arm, side)] = (position, rotation, now_s)

    def velocity(self, arm: Arm, side: str, linear: Vec3, now_s: float) -> None:
        self._velocity[(arm, side)] = (linear, now_s)

    def gripper(self, arm: Arm, angle: float, now_s: float) -> None:
        self._gripper[arm] = (angle, now_s)

    def following(self, arm: Arm, following: bool) -> None:
        self._following[arm] = following
        self.following_known.add(arm)

    def is_following(self, arm: Arm) -> bool:
        return self._following[arm]

    def missing_poses(self) -> list[tuple[str, str]]:
        """(arm, side) of every pose not yet seen."""
        return [(arm, side) for arm in ARMS for side in SIDES if (arm, side) not in self._pose]

    def clutch_pressed(self, pressed: bool) -> None:
        self.clutch = pressed

    def take(self, role: str, arm: Arm | None, side: str | None, value: object, now_s: float) -> bool:
        """One decoded robot sample by its topic's role (see bridge_dvrk.ros.Topic); False
        for a role that is not kinematics (the scales), which the caller handles.

        The role says what ``value`` is (bridge_dvrk.ros.read_message) and whether the
        topic has an arm and a side; the casts below state that contract."""
        a, sd = cast(Arm, arm), cast(str, side)
        if role == "pose":
            position, rotation = cast("tuple[Vec3, Rot9]", value)
            self.pose(a, sd, position, rotation, now_s)
        elif role == "twist":
            self.velocity(a, sd, cast(Vec3, value), now_s)
        elif role == "gripper":
            self.gripper(a, cast(float, value), now_s)
        elif role == "following":
            self.following(a, cast(bool, value))
        elif role == "clutch":
            self.clutch_pressed(cast(bool, value))
        else:
            return False
        return True

    # frames -----------------------------------------------------------------------------
    @property
    def ready(self) -> bool:
        return all((arm, side) in self._pose for arm in ARMS for side in SIDES)

    def stale(self, now_s: float) -> bool:
        return not self.ready or any(now_s - t > self.input_timeout_s for _, _, t in self._pose.values())

    def _side(self, arm: Arm, side: str, now_s: float) -> Side:
        position, rotation, _ = self._pose[(arm, side)]
        twist = self._velocity.get((arm, side))
        velocity = twist[0] if twist is not None and now_s - twist[1] <= self.input_timeout_s else None
        return Side(position=position, rotation=rotation, velocity=velocity)

    def _fresh_gripper(self, arm: Arm, now_s: float) -> float | None:
        g = self._gripper.get(arm)
        return g[0] if g is not None and now_s - g[1] <= self.input_timeout_s else None

    def frame(self, seq: int, stamp_ns: int, now_s: float) -> KinematicsFrame | None:
        """The frame for this tick, or None before every pose has arrived once."""
        if not self.ready:
            return None
        arms = {
            arm: ArmKinematics(
                leader=self._side(arm, "leader", now_s),
                follower=self._side(arm, "follower", now_s),
                following=self._following[arm],
                gripper=self._fresh_gripper(arm, now_s),
            )
            for arm in ARMS
        }
        return KinematicsFrame(
            header=Header(seq=seq, stamp_ns=stamp_ns),
            left=arms["left"],
            right=arms["right"],
            clutch=self.clutch,
            stale=self.stale(now_s),
        )
