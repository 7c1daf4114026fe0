"""Swappable intent estimators: the contract, the registry, the shipped implementations.

Contract (like scikit-learn's estimators): ``__init__`` only stores settings;
``estimate(f1, f2, f3) -> (scores, label, confidence)`` with scores ordered
fine, neutral, coarse and label in {0, 1, 2}; ``model_version`` names the model that
produced the estimate. Pure: no Zenoh, no I/O on the hot path.

An estimate is checked before it leaves (:meth:`IntentEstimator.checked`, the same
bounds as the Intent message: three scores in [0, 1], a label in {0, 1, 2}, a
confidence in [0, 1], NaN nowhere), live and offline alike: an estimator that breaks
the contract has its estimate dropped and counted, not sent for the arbiter to refuse.

Implementations are found by name through the ``sims.estimators`` entry-point group,
so a lab adds its own in its own package without forking this one.
"""

from __future__ import annotations

from importlib.metadata import entry_points
from typing import ClassVar

from services.intent_estimator.fcm import fuse, load_model, memberships, validate_model
from sims.errors import ConfigError, ModelRejected
from sims.messages import Features, FcmModel, Intent

ENTRY_POINT_GROUP = "sims.estimators"

Estimate = tuple[tuple[float, float, float], int, float]
_REAL = (float, int)


def estimate_problem(estimate) -> str | None:  # noqa: ANN001
    """Why an estimate may not be sent as an Intent (None: it may)."""
    try:
        scores, label, confidence = estimate
        if len(scores) != 3 or not all(isinstance(x, _REAL) and 0.0 <= x <= 1.0 for x in scores):  # NaN fails too
            return "scores must be three numbers in [0, 1]"
        if type(label) is not int or label not in (0, 1, 2):  # not a bool, not a float
            return f"label {label!r} is not 0, 1 or 2"
        if not isinstance(confidence, _REAL) or not 0.0 <= confidence <= 1.0:
            return f"confidence {confidence!r} is not in [0, 1]"
    except (TypeError, ValueError):
        return "not (scores, label, confidence)"
    return None


class IntentEstimator:
    """Base class. Subclasses set ``name`` and implement ``estimate``."""

    name: ClassVar[str] = ""
    model_version: int = 0
    problem: str | None = None  # why the last estimate was not sent

    def estimate(self, f1: float, f2: float, f3: float) -> tuple[tuple[float, float, float], int, float]:
        raise NotImplementedError

    def checked(self, f1: float, f2: float, f3: float) -> Estimate | None:
        """``estimate``, or None when it breaks the contract (``problem`` says how)."""
        out = self.estimate(f1, f2, f3)
        self.problem = estimate_problem(out)
        if self.problem is None and not (type(self.model_version) is int and self.model_version >= 0):
            self.problem = f"model_version {self.model_version!r} is not an int >= 0"
        return None if self.problem else out

    def step(self, features: Features) -> Intent | None:
        """The Intent for ``features``; None when the estimate breaks the contract."""
        out = self.checked(features.f1, features.f2, features.f3)
        if out is None:
            return None
        scores, label, confidence = out
        # checked above against the Intent's own bounds: no second validation needed
        return Intent.model_construct(
            header=features.header,
            arm=features.arm,
            impl=self.name,
            scores=scores,
            label=label,
            confidence=confidence,
            model_version=self.model_version,
        )

    def with_model(self, model: FcmModel) -> IntentEstimator | None:
        """A copy that uses ``model`` (already validated); None if this kind has no model."""
        return None

    @property
    def uses_model(self) -> bool:
        """Whether models on the bus concern this estimator (it overrides ``with_model``)."""
        return type(self).with_model is not IntentEstimator.with_model

    @classmethod
    def from_settings(cls, settings, arm: str | None = None) -> IntentEstimator:  # noqa: ANN001
        return cls()


class FcmEstimator(IntentEstimator):
    """The paper's: three 1-D FCM models, closed-form memberships, late fusion."""

    name = "fcm"

    def __init__(self, model: FcmModel, m: float | None = None, weights=None) -> None:  # noqa: ANN001
        self._m_override, self._w_override = m, weights
        if m is not None or weights is not None:
            # the model as used, overrides included, is held to the one definition
            model = validate_model({**dict(model), "m": model.m if m is None else m,
                                    "weights": model.weights if weights is None else tuple(weights)})
        self.model = model
        self.m = model.m
        self.weights = tuple(model.weights)
        self.model_version = model.version
        self._c = (model.centers["f1"], model.centers["f2"], model.centers["f3"])

    def estimate(self, f1: float, f2: float, f3: float):  # noqa: ANN201
        c1, c2, c3 = self._c
        m = self.m
        u = (memberships(f1, c1, m), memberships(f2, c2, m), memberships(f3, c3, m))
        return fuse(u, self.weights)

    def with_model(self, model: FcmModel) -> FcmEstimator:
        # settings' overrides (if any) stay; otherwise the new model's m and weights apply
        return FcmEstimator(model, m=self._m_override, weights=self._w_override)

    @classmethod
    def from_settings(cls, settings, arm: str | None = None) -> FcmEstimator:  # noqa: ANN001
        model = None
        if settings.profile_dir is not None:
            from services.trainer import profile

            model = profile.latest(settings.profile_dir, arm or "both")
            if model is None:
                raise ConfigError(
                    f"setting 'user': no model in {settings.profile_dir} (run `sims calibrate --user {settings.user}`)"
                )
        try:
            return cls(model or load_model(settings.model_file), m=settings.m, weights=settings.weights)
        except ModelRejected as exc:
            raise ConfigError(f"settings 'm'/'weights' with the model: {exc}") from None


class SpeedThresholdEstimator(IntentEstimator):
    """Baseline: speed alone, two thresholds on f1; crisp, confidence 1."""

    name = "speed"

    def __init__(self, thresholds: tuple[float, float] = (0.1, 0.5)) -> None:
        self.thresholds = thresholds

    def estimate(self, f1: float, f2: float, f3: float):  # noqa: ANN201
        a, b = self.thresholds
        label = 0 if f1 < a else (1 if f1 < b else 2)
        scores = [0.0, 0.0, 0.0]
        scores[label] = 1.0
        return (scores[0], scores[1], scores[2]), label, 1.0

    @classmethod
    def from_settings(cls, settings, arm: str | None = None) -> SpeedThresholdEstimator:  # noqa: ANN001
        return cls(tuple(settings.speed_thresholds))


class FixedEstimator(IntentEstimator):
    """Always neutral: the MSF holds at its initial value, i.e. a fixed MSF."""

    name = "fixed"

    def estimate(self, f1: float, f2: float, f3: float):  # noqa: ANN201
        return (0.0, 1.0, 0.0), 1, 1.0


def available() -> list[str]:
    return sorted(ep.name for ep in entry_points(group=ENTRY_POINT_GROUP))


def create(name: str, settings, arm: str | None = None) -> IntentEstimator:  # noqa: ANN001
    """Build the estimator registered under ``name``; imports it only when chosen."""
    matches = entry_points(group=ENTRY_POINT_GROUP, name=name)
    if not matches:
        raise ConfigError(f"setting 'impl': unknown estimator {name!r} (available: {', '.join(available())})")
    cls = next(iter(matches)).load()
    if not (isinstance(cls, type) and issubclass(cls, IntentEstimator)):
        raise ConfigError(f"estimator {name!r} does not implement IntentEstimator")
    return cls.from_settings(settings, arm)
