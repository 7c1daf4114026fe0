"""The simulated dVRK / virtual surgeon (bridge_dvrk.sim)."""

from __future__ import annotations

import itertools
import math
from collections import defaultdict
from collections.abc import Iterable, Iterator

import numpy as np
import pytest

from sims.bridge_dvrk.sim import LEADER_HOME, WORKSPACE_RADIUS, SimSurgeon
from sims.messages import KinematicsFrame
from sims.services.feature_extractor.features import FeatureExtractor

ARMS = ("left", "right")


def stream(seed: int = 0, rate_hz: float = 60.0, seconds: float = 120.0, msf: float = 0.3) -> Iterator[KinematicsFrame]:
    sim = SimSurgeon(seed=seed, rate_hz=rate_hz)
    for k in range(round(seconds * rate_hz)):
        yield sim.step(msf, k, round((k + 1) * 1e9 / rate_hz))


def run(seed: int = 0, rate_hz: float = 60.0, seconds: float = 120.0, msf: float = 0.3) -> list[KinematicsFrame]:
    return list(stream(seed, rate_hz, seconds, msf))


def no_tremor(sim: SimSurgeon) -> SimSurgeon:
    for arm in sim._arms:
        arm.tremor = [(0.0, w, ph) for _, w, ph in arm.tremor]
    return sim


def segments(frames: Iterable[KinematicsFrame], rate_hz: float) -> list[tuple[str, float]]:
    out: list[tuple[str, float]] = []
    for k, f in enumerate(frames):
        if not out or out[-1][0] != f.phase:
            out.append((f.phase, (k + 1) / rate_hz))
    return out


@pytest.fixture(scope="module")
def frames60() -> list[KinematicsFrame]:
    return run(seed=0, rate_hz=60.0, seconds=120.0)


def test_same_seed_same_frames() -> None:
    a = run(seed=7, seconds=20.0)
    b = run(seed=7, seconds=20.0)
    assert [f.model_dump() for f in a] == [f.model_dump() for f in b]


def test_different_seeds_differ() -> None:
    a = run(seed=1, seconds=5.0)
    b = run(seed=2, seconds=5.0)
    assert a[-1].left.leader.position != b[-1].left.leader.position
    assert [f.phase for f in a] != [f.phase for f in b] or a[0].left.leader.rotation != b[0].left.leader.rotation


def test_frames_are_valid_messages(frames60: list[KinematicsFrame]) -> None:
    for k, f in enumerate(frames60[:200]):
        again = KinematicsFrame.model_validate(f.model_dump())
        assert again == f
        assert f.header.seq == k and f.header.stamp_ns == round((k + 1) * 1e9 / 60.0)
        assert f.stale is False and f.clutch == (f.phase == "clutch")
        for name in ARMS:
            arm = f.arm(name)
            assert arm.following is True
            for side in (arm.leader, arm.follower):
                assert side.velocity is not None
                for vec in (side.position, side.rotation, side.velocity):
                    assert type(vec) is tuple and all(type(x) is float for x in vec)


def test_every_phase_appears_within_120s(frames60: list[KinematicsFrame]) -> None:
    assert {f.phase for f in frames60} == {"fine", "neutral", "coarse", "clutch"}
    durations = defaultdict(list)
    segs = [*segments(frames60, 60.0), ("end", 120.0)]
    for (phase, t0), (_, t1) in itertools.pairwise(segs):
        durations[phase].append(t1 - t0)
    for phase in ("fine", "neutral", "coarse"):
        assert len(durations[phase]) >= 5
    assert max(durations["clutch"]) <= 0.8 + 1e-9


def test_rotations_are_proper(frames60: list[KinematicsFrame]) -> None:
    for f in frames60[::7]:
        for name in ARMS:
            arm = f.arm(name)
            r = np.array(arm.leader.rotation).reshape(3, 3)
            assert np.allclose(r @ r.T, np.eye(3), atol=1e-9)
            assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-9)
            assert arm.follower.rotation == arm.leader.rotation


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_leaders_stay_in_workspace(seed: int) -> None:
    for f in stream(seed=seed, seconds=150.0):
        for name, home in zip(ARMS, LEADER_HOME):
            assert math.dist(f.arm(name).leader.position, home) <= WORKSPACE_RADIUS + 1e-3


@pytest.mark.parametrize("msf", [0.2, 0.4])
def test_follower_moves_by_msf_times_leader(msf: float) -> None:
    frames = run(seed=3, seconds=60.0, msf=msf)
    clutched = clutch_motion = 0
    for prev, cur in itertools.pairwise(frames):
        for name in ARMS:
            lp, lc = prev.arm(name).leader, cur.arm(name).leader
            fp, fc = prev.arm(name).follower, cur.arm(name).follower
            dl = np.subtract(lc.position, lp.position)
            df = np.subtract(fc.position, fp.position)
            if cur.clutch:
                clutched += 1
                clutch_motion += prev.clutch and np.linalg.norm(dl) > 1e-4
                assert np.all(df == 0.0)
                assert fc.velocity == (0.0, 0.0, 0.0)
            else:
                np.testing.assert_allclose(df, msf * dl, atol=1e-12)
                np.testing.assert_allclose(fc.velocity, msf * np.array(lc.velocity), atol=1e-15)
    assert clutched > 0 and clutch_motion > 0  # the leaders move while the followers hold


@pytest.mark.parametrize("rate_hz", [60.0, 1000.0])
def test_velocity_is_derivative_of_position(rate_hz: float) -> None:
    dt = 1.0 / rate_hz
    seconds = 40.0 if rate_hz < 100 else 6.0
    # exact without tremor
    sim = no_tremor(SimSurgeon(seed=5, rate_hz=rate_hz))
    frames = [sim.step(0.3, k, k) for k in range(int(seconds * rate_hz))]
    tol = 2e-3 if rate_hz < 100 else 1e-5  # trapezoid rule error, O(dt^2 * jerk)
    worst = 0.0
    for a, b in itertools.pairwise(frames):
        for name in ARMS:
            fd = np.subtract(b.arm(name).leader.position, a.arm(name).leader.position) / dt
            mid = (np.add(a.arm(name).leader.velocity, b.arm(name).leader.velocity)) / 2
            worst = max(worst, float(np.max(np.abs(fd - mid))))
    assert worst < tol
    # with tremor: within the tremor's velocity (< 1 cm/s)
    frames = run(seed=5, rate_hz=rate_hz, seconds=seconds)
    for a, b in itertools.pairwise(frames):
        for name in ARMS:
            fd = np.subtract(b.arm(name).leader.position, a.arm(name).leader.position) / dt
            mid = (np.add(a.arm(name).leader.velocity, b.arm(name).leader.velocity)) / 2
            assert np.max(np.abs(fd - mid)) < tol + 0.01


def test_motion_is_smooth() -> None:
    prev = None
    for b in stream(seed=4, rate_hz=1000.0, seconds=10.0):
        a, prev = prev, b
        if a is None:
            continue
        for name in ARMS:
            acc = np.subtract(b.arm(name).leader.velocity, a.arm(name).leader.velocity) * 1000.0
            assert np.linalg.norm(acc) < 4.0  # m/s^2, a hand's order of magnitude


def test_features_separate_phases(frames60: list[KinematicsFrame]) -> None:
    fx = FeatureExtractor("left")
    by_phase = defaultdict(list)
    for f in frames60:
        by_phase[f.phase].append(fx.update(f))
    mean = {p: np.mean(v, axis=0) for p, v in by_phase.items()}
    coarse, neutral, fine = mean["coarse"], mean["neutral"], mean["fine"]
    assert coarse[0] > 2 * fine[0] and neutral[0] > 2 * fine[0] and coarse[0] > neutral[0]
    assert coarse[1] > 0.95 and fine[1] < 0.05 and 0.25 < neutral[1] < 0.55
    assert coarse[2] > 0.4 and coarse[2] > 3 * fine[2] and coarse[2] > 3 * neutral[2]


def test_timing_does_not_depend_on_rate(frames60: list[KinematicsFrame]) -> None:
    fast = segments(stream(seed=0, rate_hz=1000.0, seconds=60.0), 1000.0)
    slow = segments(frames60[:3600], 60.0)
    assert len(slow) > 15
    assert [p for p, _ in fast] == [p for p, _ in slow]
    for (_, t_fast), (_, t_slow) in zip(fast, slow):
        assert abs(t_fast - t_slow) <= 1.0 / 60.0 + 1e-9


def test_low_rate_works() -> None:
    sim = SimSurgeon(seed=0, rate_hz=1.0)
    frames = [sim.step(0.3, k, k * 10**9) for k in range(120)]
    assert {f.phase for f in frames} >= {"fine", "neutral", "coarse"}
    with pytest.raises(ValueError):
        SimSurgeon(rate_hz=0.5)
