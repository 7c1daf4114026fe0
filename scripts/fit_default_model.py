"""Fit the FCM model shipped in the package, reproducibly.

The paper calibrates on two peg transfers at a fixed, nominal MSF. Here the simulated
dVRK plays that calibration: 120 s at 60 Hz, seed 1, the MSF held at the middle of
[0.2, 0.4]; features of both arms are pooled; each feature gets a 1-D FCM model
(scikit-fuzzy cmeans, c = 3, m = 2, seed 0). Run `make model` to rebuild
sims/data/default_model.json; the same inputs give the same file.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from sims.bridge_dvrk.sim import SimSurgeon
from sims.services.feature_extractor.features import FeatureExtractor
from sims.services.trainer.fit import fit_model

DURATION_S = 120.0
RATE_HZ = 60.0
SIM_SEED = 1
FIT_SEED = 0
NOMINAL_MSF = 0.3
OUT = Path(__file__).resolve().parent.parent / "sims" / "data" / "default_model.json"


def calibration_features() -> np.ndarray:
    sim = SimSurgeon(seed=SIM_SEED, rate_hz=RATE_HZ)
    extractors = [FeatureExtractor("left"), FeatureExtractor("right")]
    period_ns = round(1e9 / RATE_HZ)
    rows = []
    for seq in range(int(DURATION_S * RATE_HZ)):
        frame = sim.step(NOMINAL_MSF, seq, seq * period_ns)
        for ex in extractors:
            f = ex.update(frame)
            if not frame.clutch:  # repositioning the hands is not surgical motion
                rows.append(f)
    return np.array(rows)


def main() -> None:
    features = calibration_features()
    model = fit_model(
        features,
        m=2.0,
        version=1,
        seed=FIT_SEED,
        provenance={
            "user": "simulated",
            "source": f"sim seed {SIM_SEED}, {DURATION_S:g} s at {RATE_HZ:g} Hz, MSF {NOMINAL_MSF}",
            "script": "scripts/fit_default_model.py",
        },
    )
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(model.model_dump(mode="json"), indent=2) + "\n")
    print(f"{features.shape[0]} samples -> {OUT}")
    for name, c in model.centers.items():
        print(f"  {name}: " + ", ".join(f"{x:.4f}" for x in c))


if __name__ == "__main__":
    main()
