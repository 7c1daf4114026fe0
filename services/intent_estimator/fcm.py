"""Fuzzy C-means intent estimation, as the SIMS paper states it. Pure, no I/O.

Per feature i, a 1-D FCM model with three centres sorted fine < neutral < coarse.
Membership of x in cluster j (closed form):

    u_j = 1 / sum_k (|x - c_j| / |x - c_k|) ** (2 / (m - 1))

x exactly on a centre has membership 1 there. Late fusion over the three features:

    score_j    = sum_i w_i u_ij / sum_i w_i      (the paper: (1/3) sum_i w_i u_ij)
    label      = argmax_j score_j                (0 fine, 1 neutral, 2 coarse)
    confidence = sum_i w_i u_i,label / sum_i w_i = score_label

The paper's 1/3 is 1 / sum_i w_i for its weights 1, 1, 1; normalising by the weights'
sum keeps every score a unit value (the scores sum to 1) for any valid weights, and
changes neither the label nor the confidence.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

# the model store is the core's (sims/model.py); named here too for this module's readers
from sims.model import FEATURES, load_model, validate_model  # noqa: F401 - named here, see above


def memberships(x: float, centers: tuple[float, float, float], m: float) -> tuple[float, float, float]:
    """Closed-form FCM memberships of a scalar in three 1-D clusters."""
    d0, d1, d2 = abs(x - centers[0]), abs(x - centers[1]), abs(x - centers[2])
    if d0 == 0.0:
        return (1.0, 0.0, 0.0)
    if d1 == 0.0:
        return (0.0, 1.0, 0.0)
    if d2 == 0.0:
        return (0.0, 0.0, 1.0)
    p = 2.0 / (m - 1.0)
    # the paper's ratio form: a ratio that overflows gives u = 0, never inf/inf
    try:
        return (
            1.0 / (1.0 + (d0 / d1) ** p + (d0 / d2) ** p),
            1.0 / ((d1 / d0) ** p + 1.0 + (d1 / d2) ** p),
            1.0 / ((d2 / d0) ** p + (d2 / d1) ** p + 1.0),
        )
    except OverflowError:  # m close to 1: float ** raises instead of giving inf
        r = _ratio_pow
        return (
            1.0 / (1.0 + r(d0, d1, p) + r(d0, d2, p)),
            1.0 / (r(d1, d0, p) + 1.0 + r(d1, d2, p)),
            1.0 / (r(d2, d0, p) + r(d2, d1, p) + 1.0),
        )


def _ratio_pow(a: float, b: float, p: float) -> float:
    try:
        return (a / b) ** p
    except OverflowError:
        return math.inf


def memberships_batch(x: np.ndarray, centers: ArrayLike, m: float) -> np.ndarray:
    """Vectorised :func:`memberships`: x of shape (n,) -> (n, 3)."""
    c = np.asarray(centers, dtype=float)
    d = np.abs(np.asarray(x, dtype=float)[:, None] - c[None, :])
    p = 2.0 / (m - 1.0)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        u = 1.0 / ((d[:, :, None] / d[:, None, :]) ** p).sum(axis=2)
    hit = d == 0.0
    rows = hit.any(axis=1)
    if rows.any():
        u[rows] = hit[rows] / hit[rows].sum(axis=1, keepdims=True)
    return u


def fuse(
    u: tuple[tuple[float, float, float], ...], weights: tuple[float, float, float]
) -> tuple[tuple[float, float, float], int, float]:
    """Late fusion: (scores, label, confidence). Each score lies in [0, 1] for valid
    weights (each in [0, WEIGHT_MAX], sum > 0): its numerator is at most the sum."""
    w1, w2, w3 = weights
    u1, u2, u3 = u
    total = w1 + w2 + w3
    scores = (
        (w1 * u1[0] + w2 * u2[0] + w3 * u3[0]) / total,
        (w1 * u1[1] + w2 * u2[1] + w3 * u3[1]) / total,
        (w1 * u1[2] + w2 * u2[2] + w3 * u3[2]) / total,
    )
    label = 0
    if scores[1] > scores[label]:
        label = 1
    if scores[2] > scores[label]:
        label = 2
    return scores, label, scores[label]
