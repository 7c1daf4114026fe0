"""The offline pipeline: the same pure classes as the live services, in one loop.

Time is the frames' own source stamps (staleness included), so a recording run here
and the same recording replayed through the live services give the same MSF trace.
"""

from __future__ import annotations

import csv
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import NamedTuple

from sims.bridge_dvrk.replay import at_source_rate, read_frames
from sims.bridge_dvrk.sim import SimSurgeon
from sims.config import Settings
from sims.errors import InputError
from sims.estimators import IntentEstimator, create
from sims.messages import ARMS, Arm, KinematicsFrame
from sims.services.feature_extractor.features import FeatureExtractor
from sims.services.msf_arbiter.ramp import MsfArbiter, RampParams

COLUMNS = ("seq", "t", "arm", "f1", "f2", "f3", "u_fine", "u_neutral", "u_coarse", "label", "confidence",
           "msf_arm", "msf")


class Row(NamedTuple):
    seq: int
    t: float
    arm: Arm
    f1: float
    f2: float
    f3: float
    u_fine: float
    u_neutral: float
    u_coarse: float
    label: int
    confidence: float
    msf_arm: float
    msf: float


class Pipeline:
    """Extractor + estimator per arm, one arbiter: frame in, one row per arm out."""

    def __init__(self, settings: Settings, estimators: Mapping[Arm, IntentEstimator] | None = None) -> None:
        impl = settings.arbiter_estimator
        self.extractors = {a: FeatureExtractor.from_settings(a, settings) for a in ARMS}
        self.estimators = estimators or {a: create(impl, settings, a) for a in ARMS}
        self.arbiter = MsfArbiter(RampParams.from_settings(settings))

    def step(self, frame: KinematicsFrame) -> list[Row]:
        # what each live service does with a frame, in its order, on the frames' clock:
        # the extractor drops stale, out-of-range and refused frames, the estimator an
        # estimate that breaks its contract, the arbiter what its rule refuses
        if frame.stale:
            return []
        h = frame.header
        partial = []
        for arm in ARMS:
            extractor = self.extractors[arm]
            if extractor.admit(frame, h.stamp_ns) is not None:
                continue
            f1, f2, f3 = extractor.update(frame)
            estimate = self.estimators[arm].checked(f1, f2, f3)
            if estimate is None:
                continue
            scores, label, confidence = estimate
            self.arbiter.update(arm, h.seq, h.stamp_ns, label, confidence, h.stamp_ns, h.source)
            if self.arbiter.refused:
                continue  # live, a refused intent gives no scale either
            partial.append((arm, f1, f2, f3, scores, label, confidence))
        msf = self.arbiter.msf
        t = h.stamp_ns * 1e-9
        return [
            Row(h.seq, t, arm, f1, f2, f3, s[0], s[1], s[2], label, conf, self.arbiter.arms[arm].msf, msf)
            for arm, f1, f2, f3, s, label, conf in partial
        ]

    def run(self, frames: Iterable[KinematicsFrame]) -> Iterator[Row]:
        for frame in frames:
            yield from self.step(frame)


def write_trace(path: Path | str, rows: Iterable[Row]) -> int:
    n = 0
    try:
        with open(path, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(COLUMNS)
            for row in rows:
                w.writerow(row)
                n += 1
    except OSError as exc:
        raise InputError(f"cannot write {path}: {exc.strerror or exc}") from None
    return n


def closed_loop_sim(settings: Settings, duration_s: float) -> Iterator[KinematicsFrame]:
    """The simulated dVRK driven by the offline pipeline's own MSF (no Zenoh)."""
    sim = SimSurgeon(seed=settings.seed, rate_hz=settings.rate_hz)
    pipeline = Pipeline(settings)
    period_ns = round(1e9 / settings.rate_hz)
    for seq in range(int(duration_s * settings.rate_hz)):
        frame = sim.step(pipeline.arbiter.msf, seq, seq * period_ns)
        pipeline.step(frame)
        yield frame


PROGRESS_MIN_FRAMES = 5000  # below this a run takes well under a second: no bar


def run_file(settings: Settings, input_path: Path, out: Path, progress: bool = True) -> tuple[int, int]:
    """``sims offline``: a JIGSAWS file, an MCAP recording or a ROS 2 bag to a trace CSV;
    returns (frames, rows). A progress bar on stderr for long inputs (on a terminal)."""
    Pipeline(settings)  # a bad model fails before a long read
    frames = read_frames(input_path, settings.dvrk)
    pipeline = Pipeline(at_source_rate(settings, frames))  # the source's rate, for the first step too
    if progress and len(frames) >= PROGRESS_MIN_FRAMES:
        from tqdm import tqdm  # about 40 ms, for a long input only (the study's workers import this module)

        frames_in: Iterable[KinematicsFrame] = tqdm(frames, desc="offline", unit=" frames", disable=None)
    else:
        frames_in = frames
    return len(frames), write_trace(out, pipeline.run(frames_in))
