"""Which data the trainer learns from. Pure, numpy only.

A buffer of one arm's features becomes a training *sequence* once it holds at least
``min_points`` samples and the quartile coefficient of dispersion
``QCD = (Q3 - Q1) / (Q3 + Q1)`` of any feature exceeds ``qcd_threshold``: the surgeon
has shown a spread of motion worth learning from. A buffer that reaches ``max_points``
without that (the surgeon resting, or one steady motion) is discarded, so the models
are never refitted on a monotone stretch.

A refit uses the newest ``M`` sequences, so the model follows the surgeon as they
adapt, plus a retained fraction of the older ones, spread evenly over the history and
always including the oldest (the calibration's era), so it does not forget the range
of motion it was calibrated on.

:class:`ArmTrainer` holds one arm's buffer, sequences and every model version the
trainer has had (the online trainer's state, on its worker thread).
"""

from __future__ import annotations

import json
import math

import numpy as np

from sims import profiles
from sims.config import Settings
from sims.messages import FcmModel
from sims.streams import StreamGate


def qcd(x: np.ndarray) -> float:
    """Quartile coefficient of dispersion of a 1-D sample; 0 when Q1 + Q3 = 0."""
    q1, q3 = np.percentile(np.asarray(x, dtype=float), [25.0, 75.0])
    total = q1 + q3
    return 0.0 if total <= 0 else float((q3 - q1) / total)


class SequenceBuffer:
    """Collects (f1, f2, f3) samples and cuts them into training sequences."""

    CHECK_EVERY = 10  # samples between QCD checks once min_points is reached

    def __init__(self, min_points: int = 300, max_points: int = 1800, qcd_threshold: float = 0.35) -> None:
        self.min_points = min_points
        self.max_points = max_points
        self.qcd_threshold = qcd_threshold
        self._rows: list[tuple[float, float, float]] = []
        self.discarded = 0

    def __len__(self) -> int:
        return len(self._rows)

    def reset(self) -> None:
        """Drop the samples of an unfinished sequence (its stream ended)."""
        self._rows = []

    def add(self, f1: float, f2: float, f3: float) -> np.ndarray | None:
        """Add a sample; return a finished sequence (n, 3) when this one completes it."""
        if not (math.isfinite(f1) and math.isfinite(f2) and math.isfinite(f3)):
            return None
        self._rows.append((f1, f2, f3))
        n = len(self._rows)
        if n < self.min_points or (n - self.min_points) % self.CHECK_EVERY:
            return None
        data = np.asarray(self._rows)
        if any(qcd(data[:, i]) > self.qcd_threshold for i in range(3)):
            self._rows = []
            return data
        if n >= self.max_points:
            self._rows = []
            self.discarded += 1
        return None


def select_sequences(n: int, newest: int, retain_fraction: float) -> list[int]:
    """Indices (oldest first) of the sequences a refit uses, out of ``n``.

    The newest ``newest`` always; of the older ones, ``ceil(retain_fraction * n_old)``
    spread evenly from the oldest to the newest of them.
    """
    if n <= 0:
        return []
    n_old = max(0, n - newest)
    keep = math.ceil(retain_fraction * n_old - 1e-12) if n_old else 0
    if keep >= n_old:
        old = list(range(n_old))
    elif keep == 0:
        old = []
    elif keep == 1:
        old = [0]
    else:
        old = sorted({round(i * (n_old - 1) / (keep - 1)) for i in range(keep)})
    return old + list(range(n_old, n))


class ArmTrainer:
    """One arm's buffer, sequences and models."""

    def __init__(self, settings: Settings, arm: str) -> None:
        t = settings.trainer
        self.arm = arm
        self.buffer = SequenceBuffer(t.min_points, t.max_points, t.qcd_threshold)
        self.sequences: list[np.ndarray] = []
        self.current = profiles.starting_model(settings, arm)
        self.models = {self.current.version: self.current}  # every version it had, for catch-up
        self.gate = StreamGate(settings.stale_timeout_s, settings.seq_window)
        self.fitting = False
        self.last_fit = 0.0
        self.accepted = 0
        self.rejected = 0

    def answer(self, payload: bytes | None) -> FcmModel | None:
        """The model a query asks for: without a payload the current one; with
        ``{"after": V}`` this arm's model V + 1; None when there is no such model."""
        if payload is None:
            return self.current
        try:
            after = json.loads(payload)["after"]
        except (ValueError, KeyError, TypeError):
            return None
        return self.models.get(after + 1) if type(after) is int else None
