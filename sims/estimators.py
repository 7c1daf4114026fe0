"""The intent estimator contract and its registry (the implementations live in
services/intent_estimator/estimators.py, or in a lab's own package).

The contract, checked for every registered estimator by tests/test_estimator_contract.py:

- Registered by name in the ``sims.estimators`` entry-point group; :func:`create`
  imports it only when chosen and builds it with ``from_settings(settings, arm)``.
- Its own settings: an estimator may set ``Options`` to a pydantic model; the section
  ``[estimators.NAME]`` of the settings (``--set estimators.NAME.FIELD=V``,
  ``SIMS_ESTIMATORS__NAME__FIELD``) is validated against it when the settings load, an
  error naming ``estimators.NAME.FIELD``; ``from_settings`` receives it as
  :func:`options`. A section for no registered estimator is an error too.
- ``estimate(f1, f2, f3) -> (scores, label, confidence)``: pure and deterministic (the
  same features, the same estimate), no I/O; scores ordered fine, neutral, coarse.
  The features lie in [0, 1] and are finite (the Features message admits nothing else).
- What may be sent: three scores in [0, 1], a label in {0, 1, 2}, a confidence in
  [0, 1], ``model_version`` an int >= 0 — exactly the Intent message's bounds.
  :meth:`IntentEstimator.checked` holds every estimate to them before it leaves, live
  and offline; one that breaks them is dropped and counted (``invalid_estimate``),
  never sent for the arbiter to refuse. So an estimator fed NaN (a bug upstream) may
  answer anything: what it answers is never a NaN Intent.
- Models: an estimator that uses a model overrides ``with_model(model)``, returning a
  new estimator on the (already validated) model and leaving itself unchanged: the
  service swaps the whole estimator between two samples (hot swap).
"""

from __future__ import annotations

from importlib.metadata import entry_points
from typing import TYPE_CHECKING, Any, ClassVar, Literal, cast

from pydantic import BaseModel, ValidationError

from sims.errors import ConfigError, validation_errors
from sims.messages import FcmModel, Features, Intent

if TYPE_CHECKING:  # the settings validate their estimator sections through this module
    from sims.config import Settings

ENTRY_POINT_GROUP = "sims.estimators"

Estimate = tuple[tuple[float, float, float], int, float]
_REAL = (float, int)


def estimate_problem(estimate: Any) -> str | None:  # noqa: ANN401 - anything a plugin returned, checked here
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
    """Base class. Subclasses set ``name``, implement ``estimate``, and may set
    ``Options`` and override ``from_settings`` and ``with_model`` (module docstring)."""

    name: ClassVar[str] = ""
    Options: ClassVar[type[BaseModel] | None] = None
    model_version: int = 0
    problem: str | None = None  # why the last estimate was not sent

    def estimate(self, f1: float, f2: float, f3: float) -> Estimate:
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
        # checked above against the Intent's own bounds (the contract test holds the
        # check to the schema): a second, pydantic validation would only cost time here
        return Intent.model_construct(
            header=features.header,
            arm=features.arm,
            impl=self.name,
            scores=scores,
            label=cast(Literal[0, 1, 2], label),  # in range: checked above
            confidence=confidence,
            model_version=self.model_version,
        )

    def with_model(self, model: FcmModel) -> IntentEstimator | None:
        """A new estimator on ``model`` (already validated); None if this kind has no model."""
        return None

    @property
    def uses_model(self) -> bool:
        """Whether models on the bus concern this estimator (it overrides ``with_model``)."""
        return type(self).with_model is not IntentEstimator.with_model

    @classmethod
    def from_settings(cls, settings: Settings, arm: str | None = None) -> IntentEstimator:
        return cls()


def available() -> list[str]:
    return sorted(ep.name for ep in entry_points(group=ENTRY_POINT_GROUP))


def load(name: str) -> type[IntentEstimator]:
    """The class registered under ``name`` (imported now)."""
    matches = entry_points(group=ENTRY_POINT_GROUP, name=name)
    if not matches:
        raise ConfigError(f"setting 'impl': unknown estimator {name!r} (available: {', '.join(available())})")
    cls = next(iter(matches)).load()
    if not (isinstance(cls, type) and issubclass(cls, IntentEstimator)):
        raise ConfigError(f"estimator {name!r} does not implement IntentEstimator")
    return cls


def validate_options(name: str, section: dict[str, Any]) -> BaseModel | None:
    """The settings section ``estimators.NAME`` as the estimator's ``Options``."""
    try:
        cls = load(name)
    except ConfigError:
        raise ConfigError(f"setting 'estimators.{name}': no estimator {name!r} is registered "
                          f"(available: {', '.join(available())})") from None
    if cls.Options is None:
        if section:
            raise ConfigError(f"setting 'estimators.{name}': the {name!r} estimator takes no settings")
        return None
    try:
        return cls.Options.model_validate(section)
    except ValidationError as exc:
        where, msg, _ = validation_errors(exc, indexes=False)[0]
        raise ConfigError(f"setting 'estimators.{name}{'.' + where if where else ''}': {msg}") from None


def options(settings: Settings, name: str) -> BaseModel | None:
    """The estimator ``name``'s own settings (its section, or its Options' defaults)."""
    return validate_options(name, dict(settings.estimators.get(name, {})))


def create(name: str, settings: Settings, arm: str | None = None) -> IntentEstimator:
    """Build the estimator registered under ``name``; imports it only when chosen."""
    return load(name).from_settings(settings, arm)
