"""Sequence and source identity, live: real services as processes over real Zenoh on
loopback. A restarted bridge and a second replay are back to fresh scales within 2 s;
hostile seqs and a payload naming the wrong arm are refused and counted; a second
source in the namespace is refused with one line."""

from __future__ import annotations

import os
import signal
import time

import pytest

from sims import keys
from sims.codec import encode
from sims.messages import Header, Intent, KinematicsFrame
from sims.runtime import Node
from tests.conftest import run_cli
from tests.test_faults import HANG_S, Timed, in_bounds, new_instance
from tests.test_live import PIPELINE, Watch, _children

pytestmark = pytest.mark.integration

RECOVERY_S = 2.0  # what the docs promise


def _fresh_after(watch: Timed, t0: float) -> float | None:
    """Stamp (wall clock, s) of the first fresh scale from a frame stamped after ``t0``."""
    return next((t for t, s in zip(watch.scale_times, watch.scales) if not s.failsafe and t > t0), None)


def _stat(watch: Watch, service: str):
    return next((s for s in watch.stats.values() if s.service == service), None)


def test_a_restarted_bridge_is_back_to_fresh_scales_within_2s(bus) -> None:
    # before: the arbiter kept each arm's last seq for good; the new bridge counts from 0
    # again, so its intents were refused for as long as the old bridge had been up
    with Node(bus.settings(), "test", "watch") as node:
        watch = Timed(node)
        up = bus.start("up", "--no-trainer", "--seed", "2")
        assert watch.wait_for(lambda: len(watch.stats) >= 6, 30), sorted(watch.stats)
        # up long enough (4 s) that the old rule would take longer than 2 s to recover
        assert watch.wait_for(lambda: (_stat(watch, "bridge").extra.get("seq", 0) if _stat(watch, "bridge") else 0) > 240, 30)
        assert watch.wait_for(lambda: _fresh_after(watch, time.time() - 0.5) is not None, 10)
        before = set(watch.stats)
        old_source = _stat(watch, "bridge").extra.get("source")
        pids = [pid for pid, cmd in _children(up.pid).items() if " bridge " in cmd]
        assert pids, _children(up.pid)
        for pid in pids:  # hangs, then dies: its last intents go stale before the restart
            os.kill(pid, signal.SIGSTOP)
        watch.serve(HANG_S)
        for pid in pids:
            os.kill(pid, signal.SIGKILL)
        assert watch.wait_for(lambda: new_instance(watch, "bridge", before) is not None, 15)
        back = new_instance(watch, "bridge", before)
        assert watch.wait_for(lambda: _fresh_after(watch, back) is not None, 5), "fresh scales from the new bridge"
        assert _fresh_after(watch, back) - back < RECOVERY_S
        new = next(s for k, s in watch.stats.items() if k.startswith("bridge/") and k not in before)
        assert new.extra.get("source") not in (None, old_source)  # a new identity
        in_bounds(watch)
        up.send_signal(signal.SIGINT)
        up.wait(timeout=10)


def test_the_same_recording_replayed_twice_gives_fresh_scales_both_times(bus, tmp_path) -> None:
    # before: the second replay's seqs (0, 1, ...) were not after the first's last one:
    # 0 fresh scales the second time
    recording = tmp_path / "run.mcap"
    r = run_cli("sim", "--duration", "2", "--seed", "5", "--out", str(recording))
    assert r.returncode == 0, r.stderr
    n = 2 * 60
    with Node(bus.settings(), "test", "watch") as node:
        watch = Timed(node)
        for argv in PIPELINE:
            bus.start(*argv)
        assert watch.wait_for(lambda: len(watch.stats) >= 5, 30), sorted(watch.stats)
        frames: list[float] = []
        node.subscribe(keys.kinematics(node.ns), KinematicsFrame, lambda f: frames.append(f.header.stamp_ns * 1e-9))
        for attempt in range(2):
            n0, k0 = len(watch.scales), len(frames)
            replay = bus.start("run", "bridge", "--source", "replay", "--input", str(recording))
            assert watch.wait_for(lambda replay=replay: replay.poll() is not None, 30)
            watch.serve(0.5)
            assert len(frames) - k0 == n, (attempt, len(frames) - k0)
            fresh = [(t, s) for t, s in zip(watch.scale_times[n0:], watch.scales[n0:]) if not s.failsafe]
            assert len({s.header.seq for _, s in fresh}) >= 0.9 * n, (attempt, len(fresh))
            # fresh from the replay's first frame on (its stamp: when it was published)
            assert fresh[0][0] - frames[k0] < RECOVERY_S
            watch.serve(0.5)  # the arms go stale between the two replays
        in_bounds(watch)


def _intent(seq: int, label: int, stamp_ns: int, arm: str = "left", source: str = "bridge-x") -> bytes:
    src = {"source": source} if "source" in Header.model_fields else {}  # (none before the rule)
    return encode(Intent(header=Header(seq=seq, stamp_ns=stamp_ns, **src), arm=arm, impl="fcm",
                         scores=(0.0, 0.0, 1.0) if label == 2 else (1.0, 0.0, 0.0), label=label,
                         confidence=1.0, model_version=1))


def test_hostile_seqs_and_the_wrong_arm_are_refused_and_counted(bus) -> None:
    # before: an intent saying arm=right on the left key moved the right arm; one intent at
    # seq 2^62 disabled the arm for the rest of the run; a coarse stream at seq 1e9 beside
    # the surgeon's fine one held the MSF at its top
    with Node(bus.settings(msf_init=0.4), "test", "watch") as node:
        watch = Watch(node)
        arbiter = bus.start("run", "msf-arbiter", "--set", "msf_init=0.4")
        assert watch.wait_for(lambda: "msf-arbiter" in watch.services(), 20)
        pub = node.publisher(keys.intent(node.ns, "left", "fcm"))
        period = 1 / 60
        start = time.time_ns()
        for k in range(60):  # 1 s of the surgeon's confident fine motion, and the spoof
            stamp = start + round(k * period * 1e9)
            pub.put(_intent(k, 0, stamp))
            pub.put(_intent(10**9 + k, 2, stamp))  # the spoof, far ahead
            if k == 20:
                pub.put(_intent(2**62, 2, stamp))  # one valid message far ahead
                pub.put(_intent(k, 2, stamp, arm="right"))  # the wrong arm on the left key
            watch.serve(period)
        assert watch.wait_for(lambda: 59 in watch.msf, 3)
        # fine at full confidence (-0.5/s) for 1 s from 0.4: msf_min, and it never went up
        assert watch.msf[59] == pytest.approx(0.2)
        seqs = sorted(watch.msf)
        # the stream was never disabled: out from when the start-up join gave up waiting
        # for the right arm (which never comes: stale_timeout_s, 0.25 s, about 15 frames)
        assert seqs[-1] == 59 and len(seqs) >= 40
        # never up: neither the spoof nor the right arm's (wrong-key) coarse intent voted
        values = [watch.msf[s] for s in seqs]
        assert values == sorted(values, reverse=True)

        def counted() -> bool:
            st = _stat(watch, "msf-arbiter")
            return st is not None and st.dropped.get("seq_jump", 0) == 61 and st.dropped.get("wrong_arm", 0) == 1

        assert watch.wait_for(counted, 5), _stat(watch, "msf-arbiter").dropped
        assert "Traceback" not in bus.output(arbiter)


def test_a_second_source_in_the_namespace_is_refused_with_one_line(bus) -> None:
    with Node(bus.settings(), "test", "watch") as node:
        watch = Timed(node)
        procs = [bus.start(*argv) for argv in PIPELINE]
        assert watch.wait_for(lambda: len(watch.stats) >= 5, 30), sorted(watch.stats)
        bus.start("run", "bridge", "--source", "sim", "--seed", "1")
        assert watch.wait_for(lambda: _stat(watch, "bridge") is not None and len(watch.msf) > 30, 20)
        first = _stat(watch, "bridge").extra["source"]
        bus.start("run", "bridge", "--source", "sim", "--seed", "2")  # a second pipeline's bridge
        assert watch.wait_for(lambda: len({s.extra.get("source") for s in watch.stats.values()
                                           if s.service == "bridge"}) == 2, 20)
        n0 = len(watch.scales)
        watch.serve(2.0)

        def refused() -> bool:
            return all(s.dropped.get("second_source", 0) > 60 for s in watch.stats.values()
                       if s.service == "feature-extractor")

        assert watch.wait_for(refused, 5), [s.dropped for s in watch.stats.values()]
        later = watch.scales[n0:]
        assert later and all(s.header.source == first for s in later)  # the first is followed
        assert sum(not s.failsafe for s in later) > 60  # and keeps the MSF fresh
        for p in procs[:2]:  # the extractors: one line each, not one per frame
            lines = [ln for ln in bus.output(p).splitlines() if "second source" in ln]
            assert len(lines) == 1, lines
            assert first in lines[0]


def _features(seq: int, source: str, arm: str = "left") -> bytes:
    from sims.messages import Features

    return encode(Features(header=Header(seq=seq, stamp_ns=seq, source=source), arm=arm, f1=0.1, f2=0.2, f3=0.3))


def test_the_trainer_takes_features_from_one_source_and_answers_the_model_after_a_version(bus) -> None:
    import json

    from sims.codec import decode
    from sims.messages import ModelUpdate

    with Node(bus.settings(), "test", "watch") as node:
        watch = Watch(node)
        bus.start("run", "trainer")
        assert watch.wait_for(lambda: "trainer" in watch.services(), 20)
        pub = node.publisher(keys.features(node.ns, "left"))
        for k in range(100):  # the pipeline's source, and an injected stream beside it
            pub.put(_features(k, "bridge-a"))
            pub.put(_features(k, "injector"))
            if k == 50:
                pub.put(_features(k + 1, "bridge-a", arm="right"))  # the right arm's, on the left key
            watch.serve(0.002)

        def counted() -> bool:
            st = _stat(watch, "trainer")
            return st is not None and st.received == 201 and st.dropped == {"second_source": 100, "wrong_arm": 1}

        assert watch.wait_for(counted, 5), _stat(watch, "trainer")
        # the model after a version: the shipped model is v1; after 0 is v1, after 1 none yet
        key = keys.model(node.ns, "left")

        def ask(payload: str | None):
            for _ in range(10):
                replies = list(node.session.get(key, payload=payload, timeout=1.0))
                if replies:
                    return replies[0]
                time.sleep(0.2)
            raise AssertionError("no answer")

        first = ask(json.dumps({"after": 0}))
        assert first.ok is not None and decode(first.ok.payload.to_bytes(), ModelUpdate).model.version == 1
        assert ask(json.dumps({"after": 1})).ok is None  # answered with an error: none after v1
        assert ask(json.dumps({"after": "x"})).ok is None
        current = ask(None)
        assert decode(current.ok.payload.to_bytes(), ModelUpdate).model.version == 1


def test_a_late_estimator_catches_up_one_version_at_a_time(bus) -> None:
    import json

    from sims.messages import ModelUpdate
    from sims.model import load_model

    shipped = load_model()
    with Node(bus.settings(), "test", "watch") as node:
        watch = Watch(node)
        key = keys.model(node.ns, "left")
        asked: list[int] = []

        def serve(query) -> None:
            after = json.loads(query.payload.to_bytes())["after"] if query.payload is not None else 3
            asked.append(after)
            if after >= 4:
                query.reply_err("none after v4")
                return
            model = shipped.model_copy(update={"version": after + 1})
            query.reply(key, encode(ModelUpdate(header=Header(seq=after + 1, stamp_ns=1), arm="left", model=model)))

        node.session.declare_queryable(key, serve)
        bus.start("run", "intent-estimator", "--arm", "left", "--impl", "fcm")

        def caught_up() -> bool:
            st = _stat(watch, "intent-estimator")
            return st is not None and st.extra.get("model_version") == 4

        assert watch.wait_for(caught_up, 20), _stat(watch, "intent-estimator")
        assert sorted(set(asked)) == [1, 2, 3, 4]  # v1 (shipped) asks after 1, then after each swap
        assert _stat(watch, "intent-estimator").extra["model_swaps"] == 3


def test_a_model_with_weights_5_5_5_works_live_and_gives_the_offline_trace(bus, tmp_path) -> None:
    # before: every Intent had scores above 1, the arbiter dropped each as 'schema' and
    # the MSF sat fail-safe, while `sims offline` wrote scores up to 4.44
    from sims.model import load_model
    from tests.test_live import SAME, read_trace

    model = tmp_path / "five.json"
    model.write_text(load_model().model_copy(update={"weights": (5.0, 5.0, 5.0)}).model_dump_json())
    recording = tmp_path / "run.mcap"
    assert run_cli("sim", "--duration", "3", "--seed", "5", "--out", str(recording)).returncode == 0  # a coarse phase
    offline = tmp_path / "offline.csv"
    r = run_cli("offline", str(recording), "--out", str(offline), "--model", str(model), *SAME)
    assert r.returncode == 0, r.stderr
    expected = read_trace(offline)
    with Node(bus.settings(), "test", "watch") as node:
        watch = Watch(node)
        for argv in PIPELINE:
            bus.start(*argv, "--model", str(model), *SAME)
        assert watch.wait_for(lambda: len(watch.stats) >= 5, 30), sorted(watch.stats)
        replay = bus.start("run", "bridge", "--source", "replay", "--input", str(recording), *SAME)
        assert watch.wait_for(lambda: replay.poll() is not None and len(watch.msf) >= len(expected), 30)
        watch.serve(0.5)
        dropped = {k: v for s in watch.stats.values() for k, v in s.dropped.items()}
    assert not dropped, dropped
    assert max(expected.values()) > 0.25  # the MSF moved: not a fail-safe trace
    assert {s: watch.msf.get(s) for s in expected} == expected


def test_an_mcap_replayed_twice_by_sims_replay_gives_fresh_scales_both_times(bus, tmp_path) -> None:
    # `sims replay` republishes the recorded frames unchanged (their seqs, stamps and source
    # identity): the second time the arms have gone stale, so they start afresh
    from sims.bridge_dvrk.replay import read_frames
    from sims.messages import Scale
    from sims.recording import RecordingWriter

    kin = tmp_path / "run-sim.mcap"
    assert run_cli("sim", "--duration", "2", "--seed", "5", "--out", str(kin)).returncode == 0
    frames = read_frames(kin)
    mcap = tmp_path / "run.mcap"
    with RecordingWriter(mcap, "recorded") as writer:
        for f in frames:
            writer.write(keys.kinematics("recorded"), f, f.header.stamp_ns)
    with Node(bus.settings(), "test", "watch") as node:
        watch = Watch(node)
        arrived: list[tuple[str, float, bool]] = []
        sources: list[set[str]] = [set()]

        def on_frame(f: KinematicsFrame) -> None:
            arrived.append(("frame", time.monotonic(), False))
            sources[-1].add(f.header.source)

        node.subscribe(keys.kinematics(node.ns), KinematicsFrame, on_frame)
        node.subscribe(keys.msf(node.ns), Scale, lambda s: arrived.append(("scale", time.monotonic(), s.failsafe)))
        for argv in PIPELINE:
            bus.start(*argv)
        assert watch.wait_for(lambda: len(watch.stats) >= 5, 30), sorted(watch.stats)
        for attempt in range(2):
            k0 = len(arrived)
            p = bus.start("replay", str(mcap))
            assert watch.wait_for(lambda p=p: p.poll() is not None, 30)
            watch.serve(0.5)
            assert p.returncode == 0, bus.output(p)
            got = arrived[k0:]
            first_frame = next(t for kind, t, _ in got if kind == "frame")
            fresh = [t for kind, t, failsafe in got if kind == "scale" and not failsafe]
            assert len(fresh) >= 0.9 * len(frames), (attempt, len(fresh))  # before: 0 the second time
            assert fresh[0] - first_frame < RECOVERY_S
            sources.append(set())
        # republished unchanged: the recording's own identity (none, here) both times
        assert sources[:2] == [{""}, {""}]


def test_an_intent_naming_the_other_arm_than_its_key_is_refused(bus) -> None:
    # before: the arbiter took the payload's arm: coarse intents saying arm=right, sent on
    # the left arm's key, drove the right arm and the applied MSF up
    with Node(bus.settings(), "test", "watch") as node:
        watch = Watch(node)
        bus.start("run", "msf-arbiter")
        assert watch.wait_for(lambda: "msf-arbiter" in watch.services(), 20)
        pub = node.publisher(keys.intent(node.ns, "left", "fcm"))
        start = time.time_ns()
        for k in range(30):
            pub.put(_intent(k, 2, start + round(k / 60 * 1e9), arm="right"))
            watch.serve(1 / 60)
        watch.serve(0.5)

        def counted() -> bool:
            st = _stat(watch, "msf-arbiter")
            return st is not None and st.dropped.get("wrong_arm", 0) == 30

        assert watch.wait_for(counted, 5), _stat(watch, "msf-arbiter")
        assert not watch.msf, "no intent moved the MSF"
        assert all(s.msf == 0.2 and s.failsafe for s in watch.scales)


def test_a_model_at_version_1e9_is_refused_and_the_next_version_still_taken(bus) -> None:
    # before: a model published with version 1e9 was taken (its centres pinned the label)
    # and every later refit (version 2, 3, ...) was refused as not newer
    from sims.messages import Features, ModelUpdate
    from sims.model import load_model

    shipped = load_model()  # version 1
    pinning = {"f1": (0.0, 0.001, 0.002), "f2": (0.0, 0.001, 0.002), "f3": (0.0, 0.001, 0.002)}  # a spoofed fit
    with Node(bus.settings(), "test", "watch") as node:
        watch = Watch(node)
        intents: list[Intent] = []
        node.subscribe(keys.intent(node.ns, "left", "fcm"), Intent, intents.append)
        bus.start("run", "intent-estimator", "--arm", "left", "--impl", "fcm")
        assert watch.wait_for(lambda: "intent-estimator" in watch.services(), 20)
        models = node.publisher(keys.model(node.ns, "left"))
        features = node.publisher(keys.features(node.ns, "left"))

        def model(version: int, centers) -> bytes:
            m = shipped.model_copy(update={"version": version, "centers": centers})
            return encode(ModelUpdate(header=Header(seq=version, stamp_ns=1), arm="left", model=m))

        def estimate(seq: int) -> Intent:
            n = len(intents)
            features.put(encode(Features(header=Header(seq=seq, stamp_ns=seq), arm="left", f1=0.05, f2=0.0, f3=0.0)))
            assert watch.wait_for(lambda: len(intents) > n, 5)
            return intents[-1]

        models.put(model(10**9, pinning))
        watch.serve(0.3)
        first = estimate(1)
        assert first.model_version == 1 and first.label == 0  # slow, aligned: fine, on the shipped model
        models.put(model(2, shipped.centers))  # the trainer's next
        assert watch.wait_for(lambda: estimate(2).model_version == 2, 5)

        def counted() -> bool:
            st = _stat(watch, "intent-estimator")
            return st is not None and st.dropped.get("model_version", 0) == 1

        assert watch.wait_for(counted, 5), _stat(watch, "intent-estimator")
