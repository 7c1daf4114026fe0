"""Trainer benchmark: refit time on 10 minutes of 60 Hz data, and the estimator's
latency (features published -> intent received) with and without a refit running
beside it, measured side by side in one run."""

from __future__ import annotations

import statistics
import subprocess
import sys
import time

import numpy as np

from sims import keys
from sims.bridge_dvrk.sim import SimSurgeon
from sims.codec import encode
from sims.config import load_settings
from sims.messages import Features, Header, Intent
from sims.runtime import Node, percentile
from sims.services.feature_extractor.features import FeatureExtractor
from sims.services.trainer.fit import fit_model, refit
from sims.services.trainer.selection import SequenceBuffer

RATE_HZ = 60.0
MINUTES = 10


def ten_minutes_of_features(seed: int = 11) -> np.ndarray:
    sim = SimSurgeon(seed=seed, rate_hz=RATE_HZ)
    ex = FeatureExtractor("left")
    period = round(1e9 / RATE_HZ)
    return np.array([ex.update(sim.step(0.3, k, k * period)) for k in range(int(MINUTES * 60 * RATE_HZ))])


def refit_times(data: np.ndarray, runs: int = 3) -> dict:
    settings = load_settings()
    t = settings.trainer
    buf = SequenceBuffer(t.min_points, t.max_points, t.qcd_threshold)
    seqs = [s for s in (buf.add(*row) for row in data) if s is not None]
    full, trainer = [], []
    for _ in range(runs):
        t0 = time.perf_counter()
        fit_model(data)
        full.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        refit(seqs, settings, version=2)
        trainer.append(time.perf_counter() - t0)
    return {"samples": len(data), "sequences": len(seqs), "fit_all_s": statistics.median(full),
            "trainer_refit_s": statistics.median(trainer), "runs": runs}


REFIT_LOOP = """
import time, numpy as np
from sims.bench.trainer import ten_minutes_of_features
from sims.services.trainer.fit import fit_model
from sims.runtime import background_priority
background_priority()  # as the trainer's refit thread does
data = ten_minutes_of_features()
end = time.time() + {seconds}
n = 0
while time.time() < end:
    fit_model(data, seed=n); n += 1
"""


def estimator_latency(port: int, seconds: float, with_refit: bool) -> dict:
    ns = f"benchtrain{port}"
    settings = load_settings(namespace=ns, zenoh={"connect": [f"tcp/127.0.0.1:{port}"]})
    args = ["--connect", f"tcp/127.0.0.1:{port}", "--namespace", ns]
    est = subprocess.Popen([sys.executable, "-m", "sims", "run", "intent-estimator", "--arm", "left", *args])
    load = None
    lat: list[float] = []
    try:
        with Node(settings, "bench", "trainer") as node:
            node.subscribe(keys.intent(ns, "left", "fcm"), Intent,
                           lambda i: lat.append((time.time_ns() - i.header.stamp_ns) / 1000.0))
            pub = node.publisher(keys.features(ns, "left"))
            node.serve_until(time.time_ns() + 3e9)  # discovery
            if with_refit:
                load = subprocess.Popen([sys.executable, "-c", REFIT_LOOP.format(seconds=seconds + 30)])
                node.serve_until(time.time_ns() + 8e9)  # the loop has built its data and is fitting
            rng = np.random.default_rng(0)
            warm = 60
            for seq in range(int(seconds * RATE_HZ)):
                f = rng.random(3)
                msg = Features(header=Header(seq=seq, stamp_ns=time.time_ns()), arm="left", f1=f[0], f2=f[1], f3=f[2])
                pub.put(encode(msg))
                node.serve_until(time.time_ns() + 1e9 / RATE_HZ)
                if seq == warm:
                    lat.clear()
            node.serve_until(time.time_ns() + 0.5e9)
    finally:
        for p in (est, load):
            if p is not None:
                p.terminate()
                p.wait(timeout=10)
    return {"with_refit": with_refit, "n": len(lat), "p50_us": percentile(lat, 0.5), "p99_us": percentile(lat, 0.99)}
