"""Fitting the three per-feature FCM models with scikit-fuzzy. Pure, seeded.

Centres are sorted so that index 0 = fine, 1 = neutral, 2 = coarse, then the model is
validated (finite, ordered, distinct) before anyone may use it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import skfuzzy

from sims.errors import ModelRejected
from sims.model import FEATURES, FIT_M, FIT_WEIGHTS, FcmModel, fit_defaults, validate_model
from sims.services.trainer.selection import select_sequences

if TYPE_CHECKING:
    from sims.config import Settings


def fit_feature(x: np.ndarray, m: float = 2.0, seed: int = 0, error: float = 1e-6,
                maxiter: int = 1000) -> tuple[tuple[float, float, float], float]:
    """Three sorted 1-D centres of ``x`` and the fuzzy partition coefficient."""
    data = np.asarray(x, dtype=float).reshape(1, -1)
    cntr, _u, _u0, _d, _jm, _p, fpc = skfuzzy.cluster.cmeans(data, c=3, m=m, error=error, maxiter=maxiter, seed=seed)
    c = np.sort(cntr[:, 0])
    return (float(c[0]), float(c[1]), float(c[2])), float(fpc)


def fit_model(
    features: np.ndarray,
    m: float = FIT_M,
    weights: tuple[float, float, float] = FIT_WEIGHTS,
    version: int = 1,
    seed: int = 0,
    provenance: dict[str, Any] | None = None,
) -> FcmModel:
    """features: (n, 3) columns f1, f2, f3 -> a validated FcmModel."""
    features = np.asarray(features, dtype=float)
    centers, fpcs = {}, {}
    for i, name in enumerate(FEATURES):
        centers[name], fpcs[name] = fit_feature(features[:, i], m=m, seed=seed)
    prov = {"samples": int(features.shape[0]), "fpc": fpcs, "seed": seed, **(provenance or {})}
    return validate_model(
        {"version": version, "m": m, "weights": list(weights), "centers": centers, "provenance": prov}
    )


def accept(model: FcmModel, min_fpc: float = 0.5, min_separation: float = 1e-3) -> FcmModel:
    """The trainer's acceptance test on top of validate_model: every feature's fuzzy
    partition coefficient at least ``min_fpc`` (a clear partition, not mush) and its
    centres at least ``min_separation`` apart. Raises ModelRejected."""
    model = validate_model(model)
    fpc = model.provenance.get("fpc", {})
    for name in FEATURES:
        c = model.centers[name]
        if min(c[1] - c[0], c[2] - c[1]) < min_separation:
            raise ModelRejected(f"centers.{name}: closer than {min_separation}")
        if name in fpc and fpc[name] < min_fpc:
            raise ModelRejected(f"{name}: fuzzy partition coefficient {fpc[name]:.3f} < {min_fpc}")
    return model


def refit(sequences: list[np.ndarray], settings: Settings, version: int,
          provenance: dict[str, Any] | None = None) -> FcmModel:
    """Fit on the sequences chosen by the newest-M-plus-retained-fraction rule; accept."""
    t = settings.trainer
    m, weights = fit_defaults(settings)
    chosen = select_sequences(len(sequences), t.newest, t.retain_fraction)
    data = np.concatenate([sequences[i] for i in chosen])
    model = fit_model(
        data,
        m=m,
        weights=weights,
        version=version,
        seed=t.seed,
        provenance={"sequences": [int(i) for i in chosen], "of": len(sequences), **(provenance or {})},
    )
    return accept(model, t.min_fpc, t.min_separation)
