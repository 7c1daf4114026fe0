"""FeatureExtractor: f1 speed, f2 tool alignment, f3 dual-arm coordination.

Every expected value is computed by hand in the comments.
"""

from __future__ import annotations

import math

import pytest

from sims.messages import ArmKinematics, Features, Header, KinematicsFrame, Side
from sims.services.feature_extractor.features import (
    FeatureExtractor,
    FeatureParams,
    alignment_feature,
    speed_feature,
    tool_axis,
)

IDENTITY = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)  # tool axis (0, 0, 1)
# R = Rz(90) @ Rx(90) = [[0,0,1],[1,0,0],[0,1,0]] (row-major below):
# third COLUMN = (1, 0, 0), third ROW = (0, 1, 0), so a row/column mix-up shows.
R_COL3_X = (0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0)


def side(v=(0.0, 0.0, 0.0), pos=(0.0, 0.0, 0.0), rot=IDENTITY, with_velocity=True) -> Side:
    return Side(position=pos, rotation=rot, velocity=v if with_velocity else None)


def frame(seq, t_s, left_leader, right_leader, left_follower=None, right_follower=None) -> KinematicsFrame:
    return KinematicsFrame(
        header=Header(seq=seq, stamp_ns=round(t_s * 1e9)),
        left=ArmKinematics(leader=left_leader, follower=left_follower or side()),
        right=ArmKinematics(leader=right_leader, follower=right_follower or side()),
    )


def vx(speed):
    return side(v=(speed, 0.0, 0.0))


# ---------------------------------------------------------------- f1


def test_f1_value():
    # |v| = sqrt(0.03^2 + 0.04^2) = 0.05; 0.05 / 0.2 = 0.25
    assert speed_feature((0.03, 0.04, 0.0), 0.2) == pytest.approx(0.25, abs=1e-12)
    # |v| = 0.1 -> 0.1 / 0.2 = 0.5
    assert speed_feature((0.0, -0.1, 0.0), 0.2) == pytest.approx(0.5, abs=1e-12)


def test_f1_saturates_at_one():
    # |v| = sqrt(0.3^2 + 0.4^2) = 0.5 > v_ref = 0.2 -> min(2.5, 1) = 1
    assert speed_feature((0.3, 0.4, 0.0), 0.2) == 1.0
    # exactly v_ref -> 1
    assert speed_feature((0.2, 0.0, 0.0), 0.2) == pytest.approx(1.0)


def test_f1_through_extractor():
    ex = FeatureExtractor("left")
    # left leader v = (0.03, 0.04, 0) -> |v| 0.05 -> f1 = 0.25
    f1, _, _ = ex.update(frame(0, 0.0, side(v=(0.03, 0.04, 0.0)), vx(0.0)))
    assert f1 == pytest.approx(0.25)


def test_f1_uses_v_ref_param():
    ex = FeatureExtractor("left", FeatureParams(v_ref=0.5))
    # |v| = 0.1 / 0.5 = 0.2
    f1, _, _ = ex.update(frame(0, 0.0, vx(0.1), vx(0.0)))
    assert f1 == pytest.approx(0.2)


# ---------------------------------------------------------------- f2


def test_tool_axis_is_third_column_of_row_major():
    assert tool_axis(IDENTITY) == (0.0, 0.0, 1.0)
    # R_COL3_X: entries [2], [5], [8] = 1, 0, 0
    assert tool_axis(R_COL3_X) == (1.0, 0.0, 0.0)


def test_f2_along_axis_is_zero():
    # v parallel to d: |v.d| / (|v||d|) = 1 -> f2 = 0
    assert alignment_feature((0.0, 0.0, 0.1), (0.0, 0.0, 1.0), 1e-6) == pytest.approx(0.0, abs=1e-12)
    # anti-parallel: |cos| = 1 -> 0
    assert alignment_feature((0.0, 0.0, -0.1), (0.0, 0.0, 1.0), 1e-6) == pytest.approx(0.0, abs=1e-12)


def test_f2_across_axis_is_one():
    # v perpendicular to d: v.d = 0 -> f2 = 1
    assert alignment_feature((0.1, 0.0, 0.0), (0.0, 0.0, 1.0), 1e-6) == pytest.approx(1.0)
    assert alignment_feature((0.0, 0.2, 0.0), (0.0, 0.0, 2.0), 1e-6) == pytest.approx(1.0)


def test_f2_at_45_degrees():
    # v = (0.1, 0, 0.1), d = (0, 0, 1): cos = 0.1 / (0.1*sqrt(2) * 1) = 1/sqrt(2)
    # f2 = 1 - 1/sqrt(2) = 0.29289321881...
    assert alignment_feature((0.1, 0.0, 0.1), (0.0, 0.0, 1.0), 1e-6) == pytest.approx(
        1.0 - 1.0 / math.sqrt(2.0), abs=1e-12
    )


def test_f2_below_min_speed_is_zero():
    # |v| = 1e-7 < 1e-6: no direction -> 0 (even though v is across the axis)
    assert alignment_feature((1e-7, 0.0, 0.0), (0.0, 0.0, 1.0), 1e-6) == 0.0
    assert alignment_feature((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 1e-6) == 0.0


def test_f2_through_extractor_uses_column_not_row():
    ex = FeatureExtractor("left")
    # d = third column of R_COL3_X = (1,0,0); v = (0.1,0,0) along it -> f2 = 0
    # (the third row (0,1,0) would give f2 = 1)
    _, f2, _ = ex.update(frame(0, 0.0, side(v=(0.1, 0.0, 0.0), rot=R_COL3_X), vx(0.0)))
    assert f2 == pytest.approx(0.0, abs=1e-12)
    ex = FeatureExtractor("left")
    # v = (0, 0.1, 0) across (1,0,0) -> f2 = 1
    _, f2, _ = ex.update(frame(0, 0.0, side(v=(0.0, 0.1, 0.0), rot=R_COL3_X), vx(0.0)))
    assert f2 == pytest.approx(1.0)


def test_f2_below_min_speed_through_extractor():
    ex = FeatureExtractor("left")
    _, f2, _ = ex.update(frame(0, 0.0, side(v=(5e-7, 0.0, 0.0)), vx(0.0)))
    assert f2 == 0.0


# ---------------------------------------------------------------- f3


def test_f3_hand_computed_window_n2():
    """N = 2: samples t-2..t inclusive (3 samples), fewer at the start."""
    ex = FeatureExtractor("left", FeatureParams(window=2))
    speeds = [(0.1, 0.1), (0.2, 0.0), (0.3, 0.1), (0.0, 0.4), (0.1, 0.1)]
    # per sample: |L-R| and L+R
    #   t0: 0.0, 0.2   t1: 0.2, 0.2   t2: 0.2, 0.4   t3: 0.4, 0.4   t4: 0.0, 0.2
    expected = [
        0.0 / 0.2,  # t0 (only one sample): 0 / 0.2 = 0
        (0.0 + 0.2) / (0.2 + 0.2),  # t1 (two samples): 0.2 / 0.4 = 0.5
        (0.0 + 0.2 + 0.2) / (0.2 + 0.2 + 0.4),  # t2 full: 0.4 / 0.8 = 0.5
        (0.2 + 0.2 + 0.4) / (0.2 + 0.4 + 0.4),  # t3 slides (t1..t3): 0.8 / 1.0 = 0.8
        (0.2 + 0.4 + 0.0) / (0.4 + 0.4 + 0.2),  # t4 (t2..t4): 0.6 / 1.0 = 0.6
    ]
    # without sliding, t3 would be 0.8 / 1.2 = 0.667 and t4 0.8 / 1.4 = 0.571
    got = [ex.update(frame(k, k / 60, vx(l_), vx(r)))[2] for k, (l_, r) in enumerate(speeds)]
    assert got == pytest.approx(expected, rel=1e-6, abs=1e-9)


def test_f3_same_for_both_arms_and_zero_when_still():
    exl = FeatureExtractor("left", FeatureParams(window=2))
    exr = FeatureExtractor("right", FeatureParams(window=2))
    f = frame(0, 0.0, vx(0.0), vx(0.0))
    # 0 / (0 + 1e-9) = 0
    assert exl.update(f)[2] == 0.0
    assert exr.update(f)[2] == 0.0
    # one arm moving, other still: |0.1 - 0| / (0.1 + 0) -> (0 + 0.1) / (0 + 0.1) = 1
    f = frame(1, 1 / 60, vx(0.1), vx(0.0))
    assert exl.update(f)[2] == pytest.approx(1.0)
    assert exr.update(f)[2] == pytest.approx(1.0)


def test_f3_default_window_30_keeps_31_samples():
    ex = FeatureExtractor("left")
    # 31 samples with L=0.1, R=0.1 (diff 0, total 0.2), then one with L=0.2, R=0 (diff 0.2, total 0.2)
    for k in range(31):
        ex.update(frame(k, k / 60, vx(0.1), vx(0.1)))
    f3 = ex.update(frame(31, 31 / 60, vx(0.2), vx(0.0)))[2]
    # window = t-30..t = 31 samples: 30 of (0, 0.2) and the new (0.2, 0.2)
    # f3 = 0.2 / (30*0.2 + 0.2) = 0.2 / 6.2 = 0.0322580645...
    assert f3 == pytest.approx(0.2 / 6.2, rel=1e-6)


# ---------------------------------------------------------------- velocity


def test_velocity_from_frame_ignores_positions():
    ex = FeatureExtractor("left")
    # positions jump wildly, but the frame has a velocity: v = 0.1 -> f1 = 0.5
    ex.update(frame(0, 0.0, side(v=(0.1, 0.0, 0.0), pos=(0.0, 0.0, 0.0)), vx(0.0)))
    f1, _, _ = ex.update(frame(1, 0.1, side(v=(0.1, 0.0, 0.0), pos=(5.0, 0.0, 0.0)), vx(0.0)))
    assert f1 == pytest.approx(0.5)


def test_velocity_finite_difference_when_absent():
    ex = FeatureExtractor("left")  # fd_alpha = 0.5

    def fr(k, t, x):
        return frame(k, t, side(pos=(x, 0.0, 0.0), with_velocity=False), vx(0.0))

    # first frame: no previous position -> v = 0 -> f1 = 0
    assert ex.update(fr(0, 0.0, 0.0))[0] == 0.0
    # raw = (0.01 - 0) / 0.1 = 0.1; v = 0.5*0.1 + 0.5*0 = 0.05; f1 = 0.05/0.2 = 0.25
    assert ex.update(fr(1, 0.1, 0.01))[0] == pytest.approx(0.25)
    # raw = (0.03 - 0.01) / 0.1 = 0.2; v = 0.5*0.2 + 0.5*0.05 = 0.125; f1 = 0.625
    assert ex.update(fr(2, 0.2, 0.03))[0] == pytest.approx(0.625)


def test_finite_difference_without_filter_and_direction():
    ex = FeatureExtractor("left", FeatureParams(fd_alpha=1.0))

    def fr(k, t, z):
        return frame(k, t, side(pos=(0.0, 0.0, z), with_velocity=False), vx(0.0))

    ex.update(fr(0, 0.0, 0.0))
    # raw = 0.004 / 0.1 = 0.04 m/s along z (the tool axis): f1 = 0.2, f2 = 0
    f1, f2, _ = ex.update(fr(1, 0.1, 0.004))
    assert f1 == pytest.approx(0.2)
    assert f2 == pytest.approx(0.0, abs=1e-9)


def test_finite_difference_speed_feeds_f3():
    ex = FeatureExtractor("right", FeatureParams(fd_alpha=1.0, window=2))
    left = side(pos=(0.0, 0.0, 0.0), with_velocity=False)  # never moves
    ex.update(frame(0, 0.0, left, side(pos=(0.0, 0.0, 0.0), with_velocity=False)))
    # right raw = 0.01/0.1 = 0.1, left 0: sums diff (0 + 0.1) / total (0 + 0.1) = 1
    # f1 (right) = 0.1 / 0.2 = 0.5
    f1, _, f3 = ex.update(frame(1, 0.1, left, side(pos=(0.01, 0.0, 0.0), with_velocity=False)))
    assert f1 == pytest.approx(0.5)
    assert f3 == pytest.approx(1.0)


def test_velocity_source_follower():
    params = FeatureParams(velocity_source="follower")
    ex = FeatureExtractor("left", params)
    # leader: v = 0.1 across the identity axis (f1 0.5, f2 1) -- must be ignored
    # follower: v = (0.04, 0, 0) along its own tool axis (1,0,0) -> f1 = 0.04/0.2 = 0.2, f2 = 0
    f = frame(
        0,
        0.0,
        side(v=(0.1, 0.0, 0.0)),
        vx(0.0),
        left_follower=side(v=(0.04, 0.0, 0.0), rot=R_COL3_X),
        right_follower=side(v=(0.0, 0.0, 0.0)),
    )
    f1, f2, f3 = ex.update(f)
    assert f1 == pytest.approx(0.2)
    assert f2 == pytest.approx(0.0, abs=1e-12)
    # f3 from followers: |0.04 - 0| / (0.04 + 0) = 1
    assert f3 == pytest.approx(1.0)


def test_leader_is_default_source():
    ex = FeatureExtractor("left")
    f = frame(0, 0.0, side(v=(0.1, 0.0, 0.0)), vx(0.0), left_follower=side(v=(0.0, 0.0, 0.0)))
    f1, f2, _ = ex.update(f)
    assert f1 == pytest.approx(0.5)  # 0.1 / 0.2
    assert f2 == pytest.approx(1.0)  # across (0,0,1)


def test_right_arm_extractor_uses_right_side():
    ex = FeatureExtractor("right")
    # right leader v = (0, 0, 0.02) along identity axis: f1 = 0.1, f2 = 0
    f1, f2, _ = ex.update(frame(0, 0.0, vx(0.2), side(v=(0.0, 0.0, 0.02))))
    assert f1 == pytest.approx(0.1)
    assert f2 == pytest.approx(0.0, abs=1e-12)


def test_step_returns_features_message():
    ex = FeatureExtractor("left")
    f = frame(7, 0.5, vx(0.1), vx(0.1))
    out = ex.step(f)
    assert isinstance(out, Features)
    assert out.arm == "left"
    assert out.header == f.header
    # f1 0.5, f2 1 (across z), f3 0 (equal speeds)
    assert (out.f1, out.f2, out.f3) == pytest.approx((0.5, 1.0, 0.0), abs=1e-9)
    # and it is a valid Features message
    Features.model_validate(out.model_dump())
