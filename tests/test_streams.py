"""The seq and source rule (sims/streams.py) and its use by the feature extractor and the
offline pipeline; kinematics out of range. Pure: no Zenoh."""

from __future__ import annotations

import math

import pytest

from sims.config import load_settings
from sims.messages import ArmKinematics, Header, KinematicsFrame, Side
from sims.offline import Pipeline
from sims.services.feature_extractor.features import FeatureExtractor, FeatureParams

# the repro tests at the end use only what existed before the rule, so that they can be
# run against the code before it (they fail there); the rest imports the rule here
try:
    from sims.services.feature_extractor.features import KINEMATICS_LIMIT
    from sims.streams import (
        NEXT,
        OUT_OF_ORDER,
        RESTART,
        SECOND_SOURCE,
        SEQ_JUMP,
        SourceGate,
        StreamGate,
        new_source_id,
        seq_verdict,
        with_source,
    )
except ImportError:  # the code before the rule
    KINEMATICS_LIMIT = 1e3

MS = 1_000_000
IDENTITY = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)


def test_seq_verdict_each_case():
    # window 10, last 100
    assert seq_verdict(100, 101, 10) == NEXT
    assert seq_verdict(100, 110, 10) == NEXT  # exactly the window ahead
    assert seq_verdict(100, 111, 10) == SEQ_JUMP
    assert seq_verdict(100, 2**62, 10) == SEQ_JUMP
    assert seq_verdict(100, 100, 10) == OUT_OF_ORDER  # duplicate
    assert seq_verdict(100, 90, 10) == OUT_OF_ORDER  # exactly the window behind
    assert seq_verdict(100, 89, 10) == RESTART
    assert seq_verdict(100, 0, 10) == RESTART


def test_stream_gate_stale_restart_and_refusals_do_not_keep_it_fresh():
    g = StreamGate(stale_timeout_s=0.25, window=10)
    assert g.check("a", 500, 0) == RESTART  # the first message starts the stream
    assert g.check("a", 501, 10 * MS) == NEXT
    assert g.check("a", 10**9, 20 * MS) == SEQ_JUMP
    assert g.check("a", 501, 30 * MS) == OUT_OF_ORDER
    # refused messages do not refresh it: at 10 + 250 ms it is still fresh, then not
    assert g.check("a", 495, 260 * MS) == OUT_OF_ORDER
    assert g.check("a", 495, 261 * MS) == RESTART  # back from stale: afresh, any seq
    assert g.check("a", 496, 270 * MS) == NEXT


def test_source_gate_refuses_a_second_source_while_fresh_and_announces_once():
    g = SourceGate(stale_timeout_s=0.25)
    assert g.admit("a", 0) == RESTART
    g.accepted(0)
    assert g.admit("a", 10 * MS) is None
    assert g.admit("b", 20 * MS) == SECOND_SOURCE and g.announce
    assert g.admit("c", 30 * MS) == SECOND_SOURCE and not g.announce  # one line an episode
    assert g.refused == 2
    assert g.admit("b", 251 * MS) == RESTART and g.source == "b"  # "a" went stale
    g.accepted(251 * MS)
    assert g.admit("a", 260 * MS) == SECOND_SOURCE and g.announce  # a new episode


def test_source_ids_are_new_each_time_and_valid_in_a_header():
    a, b = new_source_id("sim"), new_source_id("sim")
    assert a != b and a.startswith("sim-")
    h = Header(seq=1, stamp_ns=2, source=a)  # the header's pattern accepts it
    assert h.source == a
    f = _frame(1, 0.0)
    assert with_source(f, a).header == Header(seq=1, stamp_ns=0, source=a)


def _side(v=(0.0, 0.0, 0.0), pos=(0.0, 0.0, 0.0)) -> Side:
    return Side(position=pos, rotation=IDENTITY, velocity=v)


def _frame(seq, t_s, lv=(0.1, 0.0, 0.0), rv=(0.0, 0.0, 0.0), source=None) -> KinematicsFrame:
    return KinematicsFrame(
        header=Header(seq=seq, stamp_ns=round(t_s * 1e9), **({} if source is None else {"source": source})),
        left=ArmKinematics(leader=_side(lv), follower=_side()),
        right=ArmKinematics(leader=_side(rv), follower=_side()),
    )


def _extract(ex: FeatureExtractor, frame: KinematicsFrame):
    refused = ex.admit(frame, frame.header.stamp_ns)
    return refused if refused is not None else ex.update(frame)


def test_extractor_restart_starts_the_f3_window_afresh():
    ex = FeatureExtractor("left", FeatureParams(window=30))
    # left 0.1 m/s, right still: f3 = sum|mL - mR| / sum(mL + mR) = 1 (up to eps)
    for k in range(5):
        _extract(ex, _frame(k, k / 60, lv=(0.1, 0, 0), rv=(0, 0, 0), source="a"))
    # a new source after a 0.3 s silence, both arms at 0.1: with the old window f3 would
    # be 5 * 0.1 / (5 * 0.1 + 0.2) = 0.714; afresh it is 0 / (0.2 + eps) = 0
    _, _, f3 = _extract(ex, _frame(0, 5 / 60 + 0.3, lv=(0.1, 0, 0), rv=(0.1, 0, 0), source="b"))
    assert f3 == pytest.approx(0.0, abs=1e-9)
    assert ex.starts == 2


def test_extractor_refuses_jumps_duplicates_and_a_second_source():
    ex = FeatureExtractor("left")
    assert isinstance(_extract(ex, _frame(0, 0.0, source="a")), tuple)
    assert _extract(ex, _frame(2**62, 1 / 60, source="a")) == SEQ_JUMP
    assert _extract(ex, _frame(0, 2 / 60, source="a")) == OUT_OF_ORDER
    assert _extract(ex, _frame(1, 2 / 60, source="b")) == SECOND_SOURCE
    assert isinstance(_extract(ex, _frame(1, 3 / 60, source="a")), tuple)


@pytest.mark.parametrize("bad", [1e308, -1e308, KINEMATICS_LIMIT * 1.001])
def test_extractor_refuses_kinematics_out_of_range(bad):
    ex = FeatureExtractor("left")
    assert _extract(ex, _frame(0, 0.0, lv=(bad, 0.0, 0.0))) == "out_of_range"
    f = _frame(1, 1 / 60)
    # a position, where the velocity comes from a finite difference of positions
    far = Side(position=(0.0, bad, 0.0), rotation=IDENTITY, velocity=None)
    assert _extract(ex, f.model_copy(update={"right": ArmKinematics(leader=far, follower=_side())})) == "out_of_range"
    # this arm's tool axis (the third column of its rotation)
    axis = Side(position=(0.0, 0.0, 0.0), rotation=(1.0, 0.0, bad, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0), velocity=(0.1, 0, 0))
    assert _extract(ex, f.model_copy(update={"left": ArmKinematics(leader=axis, follower=_side())})) == "out_of_range"
    assert isinstance(_extract(ex, _frame(2, 2 / 60, lv=(KINEMATICS_LIMIT, 0, 0))), tuple)  # the limit itself is in


def test_offline_an_input_of_1e308_is_dropped_not_nan_labelled_fine():
    # before: f3 = inf / inf = NaN, memberships NaN, every score NaN, label 0 ("fine")
    frames = [_frame(k, k / 60) for k in range(5)]
    frames.insert(3, _frame(3, 3 / 60, lv=(1e308, 1e308, 1e308)))
    frames[4:] = [_frame(k, k / 60) for k in range(4, 8)]
    rows = list(Pipeline(load_settings()).run(frames))
    for r in rows:
        for x in (r.f1, r.f2, r.f3, r.u_fine, r.u_neutral, r.u_coarse, r.confidence, r.msf):
            assert math.isfinite(x), r
    assert sorted({r.seq for r in rows}) == [0, 1, 2, 4, 5, 6, 7]  # the bad frame gave no row
    assert len(rows) == 2 * 7


def test_offline_a_source_restart_gives_fresh_scales():
    # coarse for 40 frames (the left arm fast across its tool axis, the right still), then
    # the source restarts its count (seq from 0 again, the stamps going on) with fine
    # motion (both slow, along the tool axis): the MSF must come down again
    coarse = [_frame(k, k / 60, lv=(0.3, 0, 0), rv=(0, 0, 0)) for k in range(40)]
    fine = [_frame(k, 1.0 + k / 60, lv=(0, 0, 0.001), rv=(0, 0, 0.001)) for k in range(40)]
    rows = list(Pipeline(load_settings()).run(coarse + fine))
    top = max(r.msf for r in rows[: 2 * 40])
    assert top > 0.3
    # before: every intent of the second pass was refused (seq not after the last): the
    # MSF stayed at its top. Fine at full confidence is -0.5/s: 40 frames take it to 0.2
    assert rows[-1].msf < top - 0.1
    assert len(rows) == 2 * 80
