"""Closed-form FCM memberships, late fusion, model validation, estimators and registry.

Expected values are hand-computed in the comments. u_j = 1 / sum_k (d_j/d_k)^(2/(m-1)),
equivalently u_j proportional to d_j^(-2/(m-1)).
"""

from __future__ import annotations

import json
import math
from importlib.metadata import entry_points
from types import SimpleNamespace

import numpy as np
import pytest

from sims import estimators
from sims.config import load_settings
from sims.errors import ConfigError, InputError, ModelRejected
from sims.estimators import IntentEstimator
from sims.messages import FcmModel, Features, Header, Intent
from sims.model import load_model, validate_model
from sims.services.intent_estimator.estimators import FcmEstimator, FixedEstimator, SpeedThresholdEstimator
from sims.services.intent_estimator.fcm import fuse, memberships, memberships_batch

C = (0.0, 0.5, 1.0)


def model_dict(**over):
    d = {
        "version": 3,
        "m": 2.0,
        "weights": [1.0, 1.0, 1.0],
        "centers": {"f1": [0.0, 0.5, 1.0], "f2": [0.1, 0.5, 0.9], "f3": [0.0, 0.3, 0.6]},
        "provenance": {"by": "test"},
    }
    d.update(over)
    return d


def good_model(**over) -> FcmModel:
    return FcmModel.model_validate(model_dict(**over))


# ---------------------------------------------------------------- memberships


def test_memberships_hand_computed_m2():
    # x = 0.25, d = (0.25, 0.25, 0.75), p = 2/(m-1) = 2
    # u0 = 1 / (1 + (0.25/0.25)^2 + (0.25/0.75)^2) = 1 / (2 + 1/9) = 9/19
    # u2 = 1 / ((0.75/0.25)^2 + (0.75/0.25)^2 + 1) = 1 / 19
    # (the brief's (0.45, 0.45, 0.1) is not what the formula gives for m = 2)
    u = memberships(0.25, C, 2.0)
    assert u == pytest.approx((9 / 19, 9 / 19, 1 / 19), abs=1e-12)


def test_memberships_hand_computed_m3():
    # m = 3 -> p = 1: u0 = 1 / (1 + 1 + 1/3) = 3/7, u2 = 1 / (3 + 3 + 1) = 1/7
    assert memberships(0.25, C, 3.0) == pytest.approx((3 / 7, 3 / 7, 1 / 7), abs=1e-12)


def test_memberships_asymmetric_point():
    # x = 0.1, d = (0.1, 0.4, 0.9), m = 2 -> u_j proportional to 1/d_j^2 = (100, 6.25, 100/81)
    w = (100.0, 6.25, 100.0 / 81.0)
    s = sum(w)
    assert memberships(0.1, C, 2.0) == pytest.approx(tuple(x / s for x in w), abs=1e-12)
    # u0 = 100 / 107.4845679 = 0.930366...
    assert memberships(0.1, C, 2.0)[0] == pytest.approx(0.9303661, abs=1e-6)


def test_memberships_midpoint_of_outer_centres():
    # x = 0.75 -> d = (0.75, 0.25, 0.25): mirror of x = 0.25 -> (1/19, 9/19, 9/19)
    assert memberships(0.75, C, 2.0) == pytest.approx((1 / 19, 9 / 19, 9 / 19), abs=1e-12)


@pytest.mark.parametrize("x,expected", [(0.0, (1.0, 0.0, 0.0)), (0.5, (0.0, 1.0, 0.0)), (1.0, (0.0, 0.0, 1.0))])
@pytest.mark.parametrize("m", [1.5, 2.0, 3.0])
def test_memberships_on_centre(x, expected, m):
    assert memberships(x, C, m) == expected


@pytest.mark.parametrize("m", [1.1, 1.5, 2.0, 2.5, 4.0])
def test_memberships_sum_to_one(m):
    rng = np.random.default_rng(1)
    for x in rng.uniform(-0.5, 1.5, 200):
        u = memberships(float(x), C, m)
        assert sum(u) == pytest.approx(1.0, abs=1e-12)
        assert all(0.0 <= v <= 1.0 for v in u)


@pytest.mark.parametrize("m", [1.3, 1.7, 2.0, 2.6, 3.5])
def test_memberships_equal_skfuzzy(m):
    from skfuzzy.cluster import cmeans_predict

    rng = np.random.default_rng(int(m * 10))
    centres = np.sort(rng.uniform(0.0, 1.0, 3))
    x = rng.uniform(0.0, 1.0, 300)
    # avoid points within 1e-6 of a centre
    x = x[np.min(np.abs(x[:, None] - centres[None, :]), axis=1) > 1e-6]
    u_ref, *_ = cmeans_predict(x[None, :], centres[:, None], m, error=1e-12, maxiter=10)
    assert u_ref.shape == (3, x.size)
    c = tuple(float(v) for v in centres)
    ours = np.array([memberships(float(v), c, m) for v in x]).T
    np.testing.assert_allclose(ours, u_ref, atol=1e-9, rtol=0)
    np.testing.assert_allclose(memberships_batch(x, c, m).T, u_ref, atol=1e-9, rtol=0)


@pytest.mark.parametrize("m", [1.2, 2.0, 3.0])
def test_memberships_batch_equals_scalar(m):
    rng = np.random.default_rng(7)
    x = np.concatenate([rng.uniform(-0.2, 1.2, 100), np.array(C)])  # includes on-centre points
    b = memberships_batch(x, C, m)
    assert b.shape == (x.size, 3)
    s = np.array([memberships(float(v), C, m) for v in x])
    np.testing.assert_allclose(b, s, atol=1e-12, rtol=0)
    # on-centre rows
    np.testing.assert_array_equal(b[-3:], np.eye(3))


def test_memberships_batch_hand_computed():
    b = memberships_batch(np.array([0.25, 0.5]), C, 2.0)
    np.testing.assert_allclose(b, [[9 / 19, 9 / 19, 1 / 19], [0.0, 1.0, 0.0]], atol=1e-12)


def test_memberships_m_close_to_one_does_not_overflow():
    # m = 1.001 -> p = 2000; (0.75/0.25)^2000 = 3^2000 overflows a float.
    # The limit m -> 1 is crisp: the nearest centres share the membership -> (0.5, 0.5, 0)
    u = memberships(0.25, C, 1.001)
    assert u == pytest.approx((0.5, 0.5, 0.0), abs=1e-9)


def test_memberships_batch_m_close_to_one():
    # numpy overflows to inf, 1/inf = 0: (0.5, 0.5, 0) as above
    np.testing.assert_allclose(memberships_batch(np.array([0.25]), C, 1.001), [[0.5, 0.5, 0.0]], atol=1e-9)


# ---------------------------------------------------------------- fuse


def test_fuse_uniform_weights():
    u = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 1.0, 0.0))
    scores, label, conf = fuse(u, (1.0, 1.0, 1.0))
    # scores = (1/3)(1, 2, 0) = (1/3, 2/3, 0); label 1; conf = (0 + 1 + 1) / 3 = 2/3
    assert scores == pytest.approx((1 / 3, 2 / 3, 0.0))
    assert label == 1
    assert conf == pytest.approx(2 / 3)


def test_fuse_non_uniform_weights_change_the_label():
    u = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 1.0, 0.0))
    scores, label, conf = fuse(u, (3.0, 1.0, 1.0))
    # scores = (3, 2, 0) / (3 + 1 + 1) = (0.6, 0.4, 0); label 0; conf = 3 / 5 = 0.6
    # (the paper's (1/3) sum would give (1, 2/3, 0): the same label, a score of 1 at the edge)
    assert scores == pytest.approx((0.6, 0.4, 0.0))
    assert label == 0
    assert conf == pytest.approx(0.6)


def test_fuse_fractional():
    u = ((0.2, 0.3, 0.5), (0.6, 0.3, 0.1), (0.1, 0.1, 0.8))
    w = (0.5, 0.2, 0.3)
    scores, label, conf = fuse(u, w)
    # sum of weights = 1: score0 = 0.5*0.2 + 0.2*0.6 + 0.3*0.1 = 0.10 + 0.12 + 0.03 = 0.25
    # score1 = 0.15 + 0.06 + 0.03 = 0.24
    # score2 = 0.25 + 0.02 + 0.24 = 0.51
    assert scores == pytest.approx((0.25, 0.24, 0.51), abs=1e-12)
    assert label == 2
    # conf = 0.51 / (0.5 + 0.2 + 0.3) = 0.51
    assert conf == pytest.approx(0.51, abs=1e-12)


def test_fuse_zero_weight_ignores_feature():
    u = ((0.0, 0.0, 1.0), (0.8, 0.2, 0.0), (0.6, 0.4, 0.0))
    scores, label, conf = fuse(u, (0.0, 1.0, 1.0))
    # scores = (1.4, 0.6, 0) / 2 = (0.7, 0.3, 0); label 0; conf = 1.4 / 2 = 0.7
    assert scores == pytest.approx((0.7, 0.3, 0.0))
    assert label == 0
    assert conf == pytest.approx(0.7)


def test_fuse_tie_goes_to_first():
    u = ((0.5, 0.5, 0.0),) * 3
    _, label, conf = fuse(u, (1.0, 1.0, 1.0))
    assert label == 0
    assert conf == pytest.approx(0.5)


# ---------------------------------------------------------------- validate_model / load_model


def test_validate_model_accepts_good_dict_and_model():
    m = validate_model(model_dict())
    assert isinstance(m, FcmModel)
    assert m.centers["f2"] == (0.1, 0.5, 0.9)
    assert validate_model(m) == m


@pytest.mark.parametrize(
    "over",
    [
        pytest.param({"centers": {"f1": [0.0, float("nan"), 1.0], "f2": [0, 0.5, 1], "f3": [0, 0.5, 1]}}, id="nan"),
        pytest.param({"centers": {"f1": [0.0, 0.5, float("inf")], "f2": [0, 0.5, 1], "f3": [0, 0.5, 1]}}, id="inf"),
        pytest.param({"centers": {"f1": [float("-inf"), 0.5, 1], "f2": [0, 0.5, 1], "f3": [0, 0.5, 1]}}, id="-inf"),
        pytest.param({"centers": {"f1": [0.5, 0.0, 1.0], "f2": [0, 0.5, 1], "f3": [0, 0.5, 1]}}, id="unordered"),
        pytest.param({"centers": {"f1": [1.0, 0.5, 0.0], "f2": [0, 0.5, 1], "f3": [0, 0.5, 1]}}, id="descending"),
        pytest.param({"centers": {"f1": [0, 0.5, 1], "f2": [0.0, 0.0, 1.0], "f3": [0, 0.5, 1]}}, id="duplicate"),
        pytest.param({"centers": {"f1": [0, 0.5, 1], "f2": [0, 0.5, 1]}}, id="missing-f3"),
        pytest.param({"centers": {"f1": [0, 0.5, 1], "f2": [0, 0.5, 1], "f3": [0, 1]}}, id="two-centres"),
        pytest.param({"centers": {"f1": [0, 0.5, 1], "f2": [0, 0.5, 1], "f4": [0, 0.5, 1]}}, id="unknown-feature"),
        pytest.param({"weights": [1.0, -0.1, 1.0]}, id="negative-weight"),
        pytest.param({"weights": [0.0, 0.0, 0.0]}, id="zero-weights"),
        pytest.param({"weights": [1.0, float("nan"), 1.0]}, id="nan-weight"),
        pytest.param({"weights": [1.0, 1.0]}, id="two-weights"),
        pytest.param({"m": 1.0}, id="m=1"),
        pytest.param({"m": 0.5}, id="m<1"),
        pytest.param({"m": float("nan")}, id="m-nan"),
        pytest.param({"extra": 1}, id="extra-field"),
    ],
)
def test_validate_model_rejects(over):
    with pytest.raises(ModelRejected):
        validate_model(model_dict(**over))


def test_validate_model_rejects_missing_version():
    d = model_dict()
    del d["version"]
    with pytest.raises(ModelRejected, match="version"):
        validate_model(d)


def test_validate_model_reason_names_the_field():
    with pytest.raises(ModelRejected, match="m"):
        validate_model(model_dict(m=1.0))
    with pytest.raises(ModelRejected, match="weights"):
        validate_model(model_dict(weights=[0, 0, 0]))


def test_load_model_file(tmp_path):
    p = tmp_path / "model.json"
    p.write_text(json.dumps(model_dict()))
    assert load_model(p) == good_model()


def test_load_model_errors(tmp_path):
    with pytest.raises(InputError):
        load_model(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(InputError, match="not JSON"):
        load_model(bad)
    rej = tmp_path / "rej.json"
    rej.write_text(json.dumps(model_dict(m=1.0)))
    with pytest.raises(InputError):
        load_model(rej)


# ---------------------------------------------------------------- estimators


def test_fcm_estimator_hand_computed():
    est = FcmEstimator(good_model())
    # f1 = 0.25 on (0, .5, 1): (9/19, 9/19, 1/19)
    # f2 = 0.5 on (.1, .5, .9): on the neutral centre -> (0, 1, 0)
    # f3 = 0.0 on (0, .3, .6): on the fine centre -> (1, 0, 0)
    # scores = (1/3)(9/19 + 0 + 1, 9/19 + 1 + 0, 1/19) = (1/3)(28/19, 28/19, 1/19)
    # tie -> label 0 (fine); conf = (28/19) / 3 = 28/57
    scores, label, conf = est.estimate(0.25, 0.5, 0.0)
    assert scores == pytest.approx((28 / 57, 28 / 57, 1 / 57), abs=1e-12)
    assert label == 0
    assert conf == pytest.approx(28 / 57, abs=1e-12)
    assert est.model_version == 3


def test_fcm_estimator_overrides_and_step():
    est = FcmEstimator(good_model(), m=3.0, weights=(0.0, 0.0, 1.0))
    # only f3 counts: f3 = 0.6 on its coarse centre -> label 2, conf 1; score2 = 1 / 1 = 1
    feat = Features(header=Header(seq=4, stamp_ns=10), arm="right", f1=0.0, f2=0.0, f3=0.6)
    intent = est.step(feat)
    assert isinstance(intent, Intent)
    assert (intent.label, intent.confidence, intent.impl, intent.arm) == (2, 1.0, "fcm", "right")
    assert intent.scores == pytest.approx((0.0, 0.0, 1.0))
    assert intent.header == feat.header and intent.model_version == 3
    Intent.model_validate(intent.model_dump())


@pytest.mark.parametrize("f1,label", [(0.0, 0), (0.099, 0), (0.1, 1), (0.49, 1), (0.5, 2), (1.0, 2)])
def test_speed_estimator(f1, label):
    scores, got, conf = SpeedThresholdEstimator((0.1, 0.5)).estimate(f1, 0.3, 0.3)
    assert got == label and conf == 1.0
    assert scores == tuple(1.0 if j == label else 0.0 for j in range(3))


def test_fixed_estimator():
    assert FixedEstimator().estimate(1.0, 1.0, 1.0) == ((0.0, 1.0, 0.0), 1, 1.0)


# ---------------------------------------------------------------- registry (entry points)


def _need_entry_points():
    if not list(entry_points(group=estimators.ENTRY_POINT_GROUP)):
        pytest.skip("package not installed: no 'sims.estimators' entry points registered")


def test_registry_lists_shipped():
    _need_entry_points()
    assert {"fcm", "speed", "fixed"} <= set(estimators.available())


def test_registry_create_each(tmp_path):
    _need_entry_points()
    p = tmp_path / "model.json"
    p.write_text(json.dumps(model_dict()))
    settings = load_settings(model_file=p, estimators={"speed": {"thresholds": (0.2, 0.6)}})
    fcm = estimators.create("fcm", settings)
    assert isinstance(fcm, FcmEstimator) and fcm.m == 2.0 and fcm.weights == (1.0, 1.0, 1.0)
    speed = estimators.create("speed", settings)
    assert isinstance(speed, SpeedThresholdEstimator) and speed.thresholds == (0.2, 0.6)
    assert isinstance(estimators.create("fixed", settings), FixedEstimator)
    for e in (fcm, speed):
        assert isinstance(e, IntentEstimator)


def test_registry_unknown_name():
    _need_entry_points()
    with pytest.raises(ConfigError, match="impl"):
        estimators.create("no-such-estimator", SimpleNamespace())


def test_registry_unknown_name_without_install():
    # works whether or not the package is installed: unknown names are a ConfigError
    with pytest.raises(ConfigError, match="no-such-estimator"):
        estimators.create("no-such-estimator", SimpleNamespace())


def test_math_sanity():
    # guard the hand arithmetic above
    assert math.isclose(9 / 19 + 9 / 19 + 1 / 19, 1.0)
