"""The paper's task metrics, pure functions of sampled trajectories (numpy, no Zenoh).

Time ``t`` is in seconds, positions in metres, one row a sample. Samples need not be
evenly spaced: each sample holds until the next one (the last for the median period).

- clutch count and duration: presses (rising edges; a trial that starts clutched counts
  one) and the time spent clutched.
- task completion time: last sample minus first.
- path length of the follower: sum of the distances between successive positions.
- motion smoothness, mean squared jerk: jerk by finite differences of position (third
  divided differences, times 3!, which is exact for a cubic and equals the third
  difference over dt^3 on an even grid), |jerk|^2 averaged over the samples.
- time in each label, and MSF statistics.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
from numpy.typing import ArrayLike

from sims.messages import LABELS


def _t(t: ArrayLike) -> np.ndarray:
    t = np.asarray(t, dtype=float)
    if t.ndim != 1:
        raise ValueError("t must be one-dimensional")
    if t.size > 1 and np.any(np.diff(t) < 0):
        raise ValueError("t must be non-decreasing")
    return t


def hold_durations(t: ArrayLike) -> np.ndarray:
    """How long each sample holds: up to the next sample; the last for the median period."""
    t = _t(t)
    if t.size == 0:
        return t
    if t.size == 1:
        return np.zeros(1)
    dt = np.diff(t)
    return np.append(dt, np.median(dt))


def completion_time(t: ArrayLike) -> float:
    t = _t(t)
    return float(t[-1] - t[0]) if t.size else 0.0


def path_length(positions: ArrayLike) -> float:
    p = np.asarray(positions, dtype=float)
    if p.ndim != 2 or len(p) < 2:
        return 0.0
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


def jerk(t: ArrayLike, positions: ArrayLike) -> np.ndarray:
    """Jerk at each run of four samples (N-3 rows), by third divided differences."""
    t = _t(t)
    p = np.asarray(positions, dtype=float)
    if p.ndim == 1:
        p = p[:, None]
    if len(p) != len(t):
        raise ValueError("t and positions must have the same length")
    if len(t) < 4:
        return np.zeros((0, p.shape[1]))
    d = p
    for order in (1, 2, 3):
        span = (t[order:] - t[:-order])[:, None]
        with np.errstate(divide="ignore", invalid="ignore"):
            d = np.diff(d, axis=0) / span
    return 6.0 * d  # 3! times the third divided difference = d^3 x / dt^3


def mean_squared_jerk(t: ArrayLike, positions: ArrayLike) -> float | None:
    """Mean of |jerk|^2 (m^2/s^6); None with fewer than four samples or repeated stamps."""
    j = jerk(t, positions)
    if len(j) == 0 or not np.all(np.isfinite(j)):
        return None
    return float(np.mean(np.sum(j * j, axis=1)))


def clutch_events(t: ArrayLike, clutch: ArrayLike) -> tuple[int, float]:
    """(number of presses, seconds clutched)."""
    c = np.asarray(clutch, dtype=bool)
    hold = hold_durations(t)
    if c.size == 0:
        return 0, 0.0
    presses = int(c[0]) + int(np.count_nonzero(c[1:] & ~c[:-1]))
    return presses, float(hold[c].sum())


def time_in_labels(t: ArrayLike, labels: ArrayLike) -> dict[str, float]:
    """Seconds spent in each label (fine, neutral, coarse); samples without one (-1) count
    in none."""
    lab = np.asarray(labels, dtype=int)
    hold = hold_durations(t)
    return {name: float(hold[lab == i].sum()) for i, name in enumerate(LABELS)}


def msf_stats(msf: ArrayLike, t: ArrayLike | None = None) -> dict[str, float | None]:
    """Mean (time-weighted when ``t`` is given), spread and range of an MSF trace; NaN
    samples (no MSF yet) are left out."""
    m = np.asarray(msf, dtype=float)
    keep = np.isfinite(m)
    if not keep.any():
        return {k: None for k in ("mean", "std", "min", "p5", "median", "p95", "max")}
    w = hold_durations(t)[keep] if t is not None else np.ones(int(keep.sum()))
    v = m[keep]
    if w.sum() <= 0:
        w = np.ones_like(v)
    mean = float(np.average(v, weights=w))
    std = float(math.sqrt(np.average((v - mean) ** 2, weights=w)))
    p5, median, p95 = (float(x) for x in np.percentile(v, [5, 50, 95]))
    return {"mean": mean, "std": std, "min": float(v.min()), "p5": p5, "median": median,
            "p95": p95, "max": float(v.max())}


def segments(t: ArrayLike, seq: ArrayLike, max_gap_s: float) -> list[slice]:
    """Split a recording into trials where time jumps by more than ``max_gap_s`` or goes
    back, or the frame seq goes back (a source restarted)."""
    t = _t_any(t)
    s = np.asarray(seq)
    if t.size == 0:
        return []
    dt = np.diff(t)
    cut = np.flatnonzero((dt > max_gap_s) | (dt < 0) | (np.diff(s) < 0)) + 1
    bounds = [0, *cut.tolist(), int(t.size)]
    return [slice(a, b) for a, b in itertools.pairwise(bounds) if b > a]


def _t_any(t: ArrayLike) -> np.ndarray:
    # segmentation is where a time jump backwards is allowed: it is one of the cuts
    return np.asarray(t, dtype=float)
