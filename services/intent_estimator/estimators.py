"""The shipped intent estimators: ``fcm`` (the paper's), ``speed`` (a speed-threshold
baseline), ``fixed`` (always neutral: a fixed MSF). The contract they follow and the
registry are the core's (sims/estimators.py); each is registered in pyproject.toml's
``sims.estimators`` entry points, as a lab's own would be.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, cast

from pydantic import BaseModel, ConfigDict, model_validator

from sims import profiles
from sims.errors import ConfigError, ModelRejected
from sims.estimators import Estimate, IntentEstimator, available, create, options  # noqa: F401  (the registry, as before)
from sims.messages import FcmModel
from sims.model import load_model, validate_model
from sims.services.intent_estimator.fcm import fuse, memberships

if TYPE_CHECKING:
    from sims.config import Settings


class FcmEstimator(IntentEstimator):
    """The paper's: three 1-D FCM models, closed-form memberships, late fusion."""

    name = "fcm"

    def __init__(self, model: FcmModel, m: float | None = None,
                 weights: tuple[float, float, float] | None = None) -> None:
        self._m_override, self._w_override = m, weights
        if m is not None or weights is not None:
            # the model as used, overrides included, is held to the one definition
            model = validate_model({**dict(model), "m": model.m if m is None else m,
                                    "weights": model.weights if weights is None else tuple(weights)})
        self.model = model
        self.m = model.m
        w = model.weights
        self.weights = (w[0], w[1], w[2])
        self.model_version = model.version
        self._c = (model.centers["f1"], model.centers["f2"], model.centers["f3"])

    def estimate(self, f1: float, f2: float, f3: float) -> Estimate:
        c1, c2, c3 = self._c
        m = self.m
        u = (memberships(f1, c1, m), memberships(f2, c2, m), memberships(f3, c3, m))
        return fuse(u, self.weights)

    def with_model(self, model: FcmModel) -> FcmEstimator:
        # settings' overrides (if any) stay; otherwise the new model's m and weights apply
        return FcmEstimator(model, m=self._m_override, weights=self._w_override)

    @classmethod
    def from_settings(cls, settings: Settings, arm: str | None = None) -> FcmEstimator:
        model = None
        if settings.profile_dir is not None:
            model = profiles.latest(settings.profile_dir, arm or "both")
            if model is None:
                raise ConfigError(
                    f"setting 'user': no model in {settings.profile_dir} (run `sims calibrate --user {settings.user}`)"
                )
        try:
            return cls(model or load_model(settings.model_file), m=settings.m, weights=settings.weights)
        except ModelRejected as exc:
            raise ConfigError(f"settings 'm'/'weights' with the model: {exc}") from None


class SpeedOptions(BaseModel):
    """``[estimators.speed]``: the f1 thresholds, fine < a <= neutral < b <= coarse."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)
    thresholds: tuple[float, float] = (0.1, 0.5)

    @model_validator(mode="after")
    def _ordered(self) -> SpeedOptions:
        a, b = self.thresholds
        if not 0 <= a < b <= 1:
            raise ValueError("thresholds must satisfy 0 <= a < b <= 1")
        return self


class SpeedThresholdEstimator(IntentEstimator):
    """Baseline: speed alone, two thresholds on f1; crisp, confidence 1."""

    name = "speed"
    Options = SpeedOptions

    def __init__(self, thresholds: tuple[float, float] = (0.1, 0.5)) -> None:
        self.thresholds = thresholds

    def estimate(self, f1: float, f2: float, f3: float) -> Estimate:
        a, b = self.thresholds
        label = 0 if f1 < a else (1 if f1 < b else 2)
        scores = [0.0, 0.0, 0.0]
        scores[label] = 1.0
        return (scores[0], scores[1], scores[2]), label, 1.0

    @classmethod
    def from_settings(cls, settings: Settings, arm: str | None = None) -> SpeedThresholdEstimator:
        return cls(cast(SpeedOptions, options(settings, cls.name)).thresholds)


class FixedEstimator(IntentEstimator):
    """Always neutral: the MSF holds at its initial value, i.e. a fixed MSF."""

    name = "fixed"

    def estimate(self, f1: float, f2: float, f3: float) -> Estimate:
        return (0.0, 1.0, 0.0), 1, 1.0
