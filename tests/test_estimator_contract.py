"""One battery over every registered estimator (the ``sims.estimators`` entry points):
the contract sims/estimators.py states. A lab's estimator, once installed, runs it too."""

from __future__ import annotations

import itertools
import math

import pytest
from pydantic import BaseModel

from sims.cli import build_parser, settings_from_args
from sims.config import load_settings
from sims.errors import ConfigError
from sims.estimators import IntentEstimator, available, create, load, options
from sims.messages import Features, Header, Intent
from sims.model import load_model

NAMES = available()
GRID = [0.0, 0.05, 0.2, 0.5, 0.8, 1.0]
POINTS = list(itertools.product(GRID, repeat=3))


def test_the_shipped_estimators_are_registered() -> None:
    assert {"fcm", "speed", "fixed"} <= set(NAMES)


@pytest.fixture(params=NAMES)
def estimator(request: pytest.FixtureRequest) -> IntentEstimator:
    return create(request.param, load_settings(), "left")


def test_estimates_have_the_intents_shape_and_bounds(estimator: IntentEstimator) -> None:
    for f in POINTS:
        out = estimator.checked(*f)
        assert out is not None, (f, estimator.problem)
        scores, label, confidence = out
        assert len(scores) == 3 and all(0.0 <= s <= 1.0 for s in scores)
        assert type(label) is int and label in (0, 1, 2) and 0.0 <= confidence <= 1.0


def test_every_step_output_validates_as_an_intent(estimator: IntentEstimator) -> None:
    """step builds its Intent unvalidated (the hot path); the check before it is never
    looser than the schema: what it lets through validates."""
    for seq, f in enumerate(POINTS):
        features = Features(header=Header(seq=seq, stamp_ns=seq), arm="left", f1=f[0], f2=f[1], f3=f[2])
        intent = estimator.step(features)
        assert intent is not None
        again = Intent.model_validate(intent.model_dump())
        assert again.impl == estimator.name and again.model_version == estimator.model_version


def test_estimates_are_deterministic(estimator: IntentEstimator) -> None:
    twin = create(estimator.name, load_settings(), "left")
    for f in POINTS:
        assert estimator.estimate(*f) == estimator.estimate(*f) == twin.estimate(*f)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_input_never_gives_a_non_finite_estimate(estimator: IntentEstimator, bad: float) -> None:
    for f in ((bad, 0.5, 0.5), (0.5, bad, 0.5), (0.5, 0.5, bad), (bad, bad, bad)):
        try:
            out = estimator.checked(*f)
        except (ValueError, ArithmeticError):
            continue  # refusing outright is within the contract too
        if out is not None:  # either refused (counted, not sent) or a valid estimate
            scores, _label, confidence = out
            assert all(math.isfinite(s) for s in scores) and math.isfinite(confidence)


def test_hot_swap_returns_a_new_estimator_and_leaves_the_old_one(estimator: IntentEstimator) -> None:
    model = load_model()
    nxt = model.model_copy(update={"version": model.version + 1,
                                   "centers": {"f1": (0.1, 0.4, 0.7), "f2": (0.2, 0.5, 0.8), "f3": (0.0, 0.3, 0.6)}})
    before = [estimator.estimate(*f) for f in POINTS]
    swapped = estimator.with_model(nxt)
    if not estimator.uses_model:
        assert swapped is None
        return
    assert isinstance(swapped, type(estimator)) and swapped is not estimator
    assert swapped.model_version == nxt.version and estimator.model_version == model.version
    assert [estimator.estimate(*f) for f in POINTS] == before


def test_own_settings_section_is_validated(estimator: IntentEstimator) -> None:
    cls = load(estimator.name)
    if cls.Options is None:
        with pytest.raises(ConfigError, match=f"estimators.{estimator.name}"):
            load_settings(estimators={estimator.name: {"anything": 1}})
        return
    assert isinstance(options(load_settings(), estimator.name), BaseModel)  # the defaults are valid
    with pytest.raises(ConfigError, match=f"estimators.{estimator.name}.no_such_field"):
        load_settings(estimators={estimator.name: {"no_such_field": 1}})


def test_speed_thresholds_come_from_its_own_section() -> None:
    s = load_settings(estimators={"speed": {"thresholds": [0.2, 0.6]}})
    speed = create("speed", s)
    assert speed.estimate(0.1, 0, 0)[1] == 0 and speed.estimate(0.3, 0, 0)[1] == 1 and speed.estimate(0.7, 0, 0)[1] == 2
    with pytest.raises(ConfigError, match=r"estimators\.speed.*0 <= a < b <= 1"):
        load_settings(estimators={"speed": {"thresholds": [0.6, 0.2]}})
    with pytest.raises(ConfigError, match=r"estimators\.nope"):
        load_settings(estimators={"nope": {}})


def test_a_section_is_set_from_the_command_line_and_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    args = build_parser().parse_args(["config", "show", "--set", "estimators.speed.thresholds=[0.3,0.7]"])
    assert tuple(settings_from_args(args).estimators["speed"]["thresholds"]) == (0.3, 0.7)
    monkeypatch.setenv("SIMS_ESTIMATORS", '{"speed": {"thresholds": [0.25, 0.75]}}')
    assert options(load_settings(), "speed").thresholds == (0.25, 0.75)
