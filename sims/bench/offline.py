"""Offline throughput of the pipeline, beside a naive per-sample baseline that calls
scikit-fuzzy's ``cmeans_predict`` for every membership, in the same run."""

from __future__ import annotations

import statistics
import time
from typing import cast

import numpy as np
import skfuzzy

from sims.config import load_settings
from sims.estimators import Estimate, IntentEstimator
from sims.messages import ARMS, FcmModel, KinematicsFrame, Vec3
from sims.model import load_model
from sims.offline import Pipeline, closed_loop_sim
from sims.services.intent_estimator.fcm import fuse


class NaiveFcmEstimator(IntentEstimator):
    """The same model and fusion, memberships from skfuzzy's cmeans_predict, one call
    per feature per sample: what a straightforward implementation does."""

    name = "naive-fcm"

    def __init__(self, model: FcmModel) -> None:
        self.model = model
        self.model_version = model.version
        self._c = [np.asarray(model.centers[f], dtype=float).reshape(3, 1) for f in ("f1", "f2", "f3")]

    def estimate(self, f1: float, f2: float, f3: float) -> Estimate:
        u = []
        for x, c in zip((f1, f2, f3), self._c):
            um = skfuzzy.cluster.cmeans_predict(np.array([[x]]), c, self.model.m, error=1e-9, maxiter=2, seed=0)[0]
            u.append(tuple(float(v) for v in um[:, 0]))
        return fuse(cast("tuple[Vec3, Vec3, Vec3]", tuple(u)), self.model.weights)  # three features, three clusters


def frames(seconds: float = 120.0) -> list[KinematicsFrame]:
    return list(closed_loop_sim(load_settings(), seconds))


def fps(frames: list[KinematicsFrame], naive: bool = False, runs: int = 5, limit: int | None = None) -> float:
    settings = load_settings()
    data = frames[:limit] if limit else frames
    rates = []
    for _ in range(runs):
        est = {a: NaiveFcmEstimator(load_model()) for a in ARMS} if naive else None
        pipeline = Pipeline(settings, est)
        t0 = time.perf_counter()
        for frame in data:
            pipeline.step(frame)
        rates.append(len(data) / (time.perf_counter() - t0))
    return statistics.median(rates)
