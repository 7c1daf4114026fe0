"""One definition of a valid model and setting, used offline, live and at hot swap; an
estimate checked before it is sent; model versions taken only one at a time.

The property test runs, for any accepted model and any input, the offline pipeline and
the live services' path without the transport (each message encoded and decoded with
the one codec, as between two services, and handled as the services handle it) and
asserts the same MSF trace."""

from __future__ import annotations

import json
import math

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from sims.codec import decode, encode
from sims.config import load_settings
from sims.errors import ConfigError, DecodeError, InputError, ModelRejected
from sims.estimators import IntentEstimator, estimate_problem
from sims.messages import ARMS, ArmKinematics, Features, Header, Intent, KinematicsFrame, ModelUpdate, Scale, Side
from sims.model import load_model, validate_model
from sims.offline import Pipeline
from sims.services.feature_extractor.features import FeatureExtractor
from sims.services.intent_estimator.estimators import FcmEstimator
from sims.services.intent_estimator.fcm import fuse
from sims.services.intent_estimator.swap import Estimating
from sims.services.msf_arbiter.ramp import MsfArbiter, RampParams, to_scale
from tests.conftest import run_cli

CENTERS = {"f1": [0.0, 0.5, 1.0], "f2": [0.1, 0.5, 0.9], "f3": [0.0, 0.3, 0.6]}


def model_dict(**over) -> dict:
    d = {"version": 1, "m": 2.0, "weights": [1.0, 1.0, 1.0], "centers": CENTERS}
    d.update(over)
    return d


# ---------------------------------------------------------------- weights, scores


def test_weights_5_5_5_give_unit_scores_and_the_label_and_confidence_of_1_1_1():
    # before: score_j = (1/3) sum w_i u_ij = (5/3)(...): up to 5, and the live estimator's
    # Intent failed its own schema at the arbiter (dropped as 'schema', MSF fail-safe)
    u = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 1.0, 0.0))
    scores, label, conf = fuse(u, (5.0, 5.0, 5.0))
    # (5, 10, 0) / 15 = (1/3, 2/3, 0); label 1; confidence 10 / 15 = 2/3
    assert scores == pytest.approx((1 / 3, 2 / 3, 0.0), abs=1e-15)
    assert (label, conf) == (1, pytest.approx(2 / 3, abs=1e-15))
    assert fuse(u, (1.0, 1.0, 1.0)) == (scores, label, conf)
    est = FcmEstimator(validate_model(model_dict(weights=[5, 5, 5])))
    intent = est.step(Features(header=Header(seq=0, stamp_ns=0), arm="left", f1=1.0, f2=0.9, f3=0.6))
    # f1 = 1 on its coarse centre, f2 = 0.9 on its coarse centre, f3 = 0.6 on its coarse
    # centre: scores (0, 0, 15/15) = (0, 0, 1)
    assert intent.scores == (0.0, 0.0, 1.0) and intent.label == 2 and intent.confidence == 1.0
    decode(encode(intent), Intent)  # what the arbiter's decoding now accepts


@pytest.mark.parametrize("weights", [[5, 5, 5], [1000, 0, 0], [0.001, 0, 0], [3, 1, 1]])
def test_any_valid_weights_keep_every_score_a_unit_value(weights):
    est = FcmEstimator(validate_model(model_dict(weights=weights)))
    for x in (0.0, 0.05, 0.3, 0.5, 0.77, 1.0):
        scores, label, conf = est.estimate(x, 1.0 - x, x / 2)
        assert all(0.0 <= s <= 1.0 for s in scores)
        assert sum(scores) == pytest.approx(1.0, abs=1e-12)
        assert conf == scores[label]


@pytest.mark.parametrize("over,where", [
    ({"weights": [1001, 1, 1]}, "weights"),
    ({"weights": [float("inf"), 1, 1]}, "weights"),
    ({"weights": [0, 0, 1e-9]}, "weights"),
    ({"centers": {**CENTERS, "f1": [-0.1, 0.5, 1.0]}}, "centers"),
    ({"centers": {**CENTERS, "f3": [0.0, 0.5, 1.5]}}, "centers"),
])
def test_models_outside_the_definition_are_rejected(over, where):
    # before: centres outside [0, 1] (the features' range) and weights of any size passed
    with pytest.raises(ModelRejected, match=where):
        validate_model(model_dict(**over))


def test_a_model_file_outside_the_definition_is_a_one_line_error(tmp_path):
    path = tmp_path / "m.json"
    path.write_text(json.dumps(model_dict(centers={**CENTERS, "f2": [0.1, 0.5, 2.0]})))
    with pytest.raises(InputError, match=r"centers\.f2 must lie in \[0, 1\]"):
        load_model(path)
    r = run_cli("offline", str(path), "--out", str(tmp_path / "t.csv"), "--model", str(path))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "centers.f2" in r.stderr, r.stderr


def test_settings_overrides_are_held_to_the_same_definition():
    with pytest.raises(ModelRejected, match="weights"):
        FcmEstimator(validate_model(model_dict()), weights=(2000.0, 1.0, 1.0))
    est = FcmEstimator(validate_model(model_dict()), m=3.0, weights=(5.0, 5.0, 5.0))
    assert est.m == 3.0 and est.weights == (5.0, 5.0, 5.0)


# ---------------------------------------------------------------- settings


@pytest.mark.parametrize("assign,setting", [
    ("msf_max=inf", "msf_max"),
    ("msf_max=1e9", "msf_max"),
    ("msf_max=1.5", "msf_max"),
    ("msf_min=nan", "msf_min"),
    ("stale_timeout_s=inf", "stale_timeout_s"),
    ("w_max=1e400", "w_max"),
    ("weights=[1e9, 1, 1]", "weights"),
    ("trainer.qcd_threshold=nan", "trainer.qcd_threshold"),
])
def test_bad_numbers_are_one_line_errors_naming_the_setting(assign, setting):
    # before: msf_max accepted inf and 1e9 (offline MSF reached 4.24)
    r = run_cli("config", "show", "--set", assign)
    assert r.returncode == 2, r.stdout
    assert r.stderr.count("\n") == 1 and f"setting '{setting}'" in r.stderr and "Traceback" not in r.stderr


def test_msf_bounds_up_to_the_ceiling_are_accepted():
    s = load_settings(msf_min=0.5, msf_max=1.0)
    assert (s.msf_min, s.msf_max) == (0.5, 1.0)
    with pytest.raises(ConfigError, match="msf_max"):
        load_settings(msf_max=1.0000001)


# ---------------------------------------------------------------- an estimate checked before it is sent


@pytest.mark.parametrize("estimate,ok", [
    (((0.2, 0.3, 0.5), 2, 0.5), True),
    (((0.0, 1.0, 0.0), 1, 1.0), True),
    (((0.2, 0.3, 1.5), 2, 0.5), False),
    (((0.2, math.nan, 0.5), 2, 0.5), False),
    (((0.2, 0.3), 1, 0.5), False),
    (((0.2, 0.3, 0.5), 3, 0.5), False),
    (((0.2, 0.3, 0.5), True, 0.5), False),
    (((0.2, 0.3, 0.5), 2.0, 0.5), False),
    (((0.2, 0.3, 0.5), 2, math.nan), False),
    (((0.2, 0.3, 0.5), 2, -0.1), False),
    (((0.2, "x", 0.5), 2, 0.5), False),
    ((None, 2, 0.5), False),
])
def test_estimate_problem(estimate, ok):
    assert (estimate_problem(estimate) is None) == ok


class _Broken(IntentEstimator):
    """Breaks the contract for f1 > 0.5: a confidence above 1."""

    name = "broken"

    def estimate(self, f1, f2, f3):
        return ((0.0, 0.0, 1.0), 2, 1.5) if f1 > 0.5 else ((0.0, 1.0, 0.0), 1, 1.0)


def test_a_broken_estimate_is_not_sent_and_offline_drops_it_too():
    est = _Broken()
    good = Features(header=Header(seq=0, stamp_ns=0), arm="left", f1=0.1, f2=0.0, f3=0.0)
    assert est.step(good) is not None
    assert est.step(good.model_copy(update={"f1": 0.9})) is None and "confidence" in est.problem
    frames = [_frame(k, (0.5 if k % 2 else 0.01, 0.0, 0.0)) for k in range(10)]
    rows = list(Pipeline(load_settings(), {a: _Broken() for a in ARMS}).run(frames))
    # f1 = 0.5 / 0.2 -> 1 on odd seqs: those estimates are dropped for the left arm (the
    # right arm is still); before, the arbiter clamped the confidence and used them
    assert {r.seq for r in rows if r.arm == "left"} == {0, 2, 4, 6, 8}
    assert {r.seq for r in rows if r.arm == "right"} == set(range(10))


# ---------------------------------------------------------------- model versions: the next one only


def _update(version: int, arm: str = "left", f1=(0.0, 0.5, 1.0)) -> ModelUpdate:
    model = validate_model(model_dict(version=version, centers={**CENTERS, "f1": list(f1)}))
    return ModelUpdate(header=Header(seq=version, stamp_ns=1), arm=arm, model=model)


def test_a_model_far_ahead_can_neither_take_over_nor_lock_out_the_next_refit():
    # before: a spoofed model at version 1e9 was taken (pinning the MSF) and every later
    # refit (version 2, 3, ...) was refused as not newer
    state = Estimating(FcmEstimator(validate_model(model_dict(version=1))), "left")
    assert not state.offer(_update(10**9, f1=(0.0, 0.001, 0.002)))
    assert state.reason == "model_version" and state.rejected == 1
    assert state.estimator.model_version == 1
    assert state.offer(_update(2, f1=(0.05, 0.3, 0.7)))  # the trainer's next
    assert state.estimator.model_version == 2 and state.estimator.model.centers["f1"] == (0.05, 0.3, 0.7)
    assert not state.offer(_update(2)) and state.reason is None  # the same again: ignored, not counted
    assert not state.offer(_update(4)) and state.reason == "model_version"  # skipping one: refused
    assert state.offer(_update(3)) and state.swaps == 2


# ---------------------------------------------------------------- live and offline: the same trace


def _side(v, pos=(0.0, 0.0, 0.0)) -> Side:
    return Side(position=pos, rotation=(1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0), velocity=v)


def _frame(seq: int, lv, rv=(0.01, 0.0, 0.0), t_s: float | None = None, source: str | None = None) -> KinematicsFrame:
    t = seq / 60 if t_s is None else t_s
    src = {} if source is None else {"source": source}  # (Header has no source before the rule)
    return KinematicsFrame(header=Header(seq=seq, stamp_ns=round(t * 1e9), **src),
                           left=ArmKinematics(leader=_side(lv), follower=_side(lv)),
                           right=ArmKinematics(leader=_side(rv), follower=_side(rv)))


def live_trace(settings, model, frames) -> dict[int, float]:
    """Each service's handling, in process: the extractor's (stale, admit, step), the
    estimator's (step, None is dropped), the arbiter's (arm from the key, update); every
    message through the codec as on the bus (a payload its consumer cannot decode is
    dropped there). Arrival = the frame's stamp, as in a replay at speed 1 on an idle bus."""
    extractors = {a: FeatureExtractor.from_settings(a, settings) for a in ARMS}
    estimators = {a: FcmEstimator(model, m=settings.m, weights=settings.weights) for a in ARMS}
    arbiter = MsfArbiter(RampParams.from_settings(settings))
    trace: dict[int, float] = {}
    for frame in frames:
        frame = decode(encode(frame), KinematicsFrame)
        now = frame.header.stamp_ns
        for arm in ARMS:
            ex = extractors[arm]
            admit = getattr(ex, "admit", None)  # (so that this runs against the code before the rule too)
            if frame.stale or (admit is not None and admit(frame, now) is not None):
                continue
            try:
                features = decode(encode(ex.step(frame)), Features)
                intent = estimators[arm].step(features)
                if intent is None:
                    continue
                intent = decode(encode(intent), Intent)
            except DecodeError:
                continue
            h = intent.header
            source = (h.source,) if hasattr(h, "source") else ()
            out = arbiter.update(arm, h.seq, h.stamp_ns, intent.label, intent.confidence, now, *source)
            if out is not None:
                scale = decode(encode(to_scale(out)), Scale)
                trace[scale.header.seq] = scale.msf
    return trace


def offline_trace(settings, model, frames) -> dict[int, float]:
    pipeline = Pipeline(settings, {a: FcmEstimator(model, m=settings.m, weights=settings.weights) for a in ARMS})
    return {row.seq: row.msf for row in pipeline.run(frames)}


unit = st.floats(0.0, 1.0)
centres = st.lists(unit, min_size=3, max_size=3, unique=True).map(sorted)
weights = st.lists(st.one_of(st.just(0.0), st.floats(0.0, 1000.0), st.sampled_from([5.0, 1000.0, 1e-6])),
                   min_size=3, max_size=3)
models = st.builds(lambda m, w, c1, c2, c3: model_dict(m=m, weights=w, centers={"f1": c1, "f2": c2, "f3": c3}),
                   st.floats(1.01, 6.0), weights, centres, centres, centres)
speed = st.floats(-0.6, 0.6)
step = st.tuples(
    st.tuples(speed, speed, speed), st.tuples(speed, speed, speed),
    st.sampled_from(["next"] * 12 + ["skip", "dup", "far_ahead", "restart", "other_source", "gap", "stale",
                                     "huge"]),
)


def _frames(steps) -> list[KinematicsFrame]:
    sourced = "source" in Header.model_fields  # (not before the rule)
    frames, seq, t, source = [], 0, 0.0, "bridge-a"
    for lv, rv, how in steps:
        t += 1 / 60
        if how == "skip":
            seq += 2
        elif how == "dup":
            pass
        elif how == "far_ahead":
            seq += 2**40
        elif how == "restart":
            seq = 0
        elif how == "gap":
            t += 0.4  # longer than the stale timeout
        else:
            seq += 1
        src = ("bridge-b" if how == "other_source" else source) if sourced else None
        if how == "huge":
            lv = (1e308, lv[1], -1e308)  # out of range: dropped, never NaN
        frame = _frame(seq, lv, rv, t, src)
        frames.append(frame.model_copy(update={"stale": True}) if how == "stale" else frame)
    return frames


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(models, st.lists(step, min_size=10, max_size=80), st.sampled_from([None, (5.0, 5.0, 5.0)]))
@example(model_dict(weights=[5.0, 5.0, 5.0]), [((0.5, 0.0, 0.0), (0.01, 0.0, 0.0), "next")] * 20, None)
def test_property_any_accepted_model_live_and_offline_give_the_same_trace(data, steps, override):
    try:
        model = validate_model(data)
    except ModelRejected:
        return  # not an accepted model: nothing to compare (the rejection is tested above)
    s = load_settings(weights=override)
    frames = _frames(steps)
    offline = offline_trace(s, model, frames)
    live = live_trace(s, model, frames)
    assert live == offline
    for msf in live.values():
        assert math.isfinite(msf) and s.msf_min <= msf <= s.msf_max


def test_an_estimator_with_a_bad_model_version_sends_nothing():
    class Versioned(IntentEstimator):
        name = "versioned"
        model_version = -1

        def estimate(self, f1, f2, f3):
            return (0.0, 1.0, 0.0), 1, 1.0

    est = Versioned()
    assert est.checked(0.1, 0.1, 0.1) is None and "model_version" in est.problem
    est.model_version = 3
    assert est.checked(0.1, 0.1, 0.1) == ((0.0, 1.0, 0.0), 1, 1.0) and est.problem is None
