"""The benchmark's own parts: the floors' relays and joins, and one short live
measurement of each floor and of the pipeline, over real Zenoh sessions."""

from __future__ import annotations

import threading
import time

import pytest
import zenoh

from sims.bench import live, relay
from sims.config import load_settings
from sims.runtime import free_port, zenoh_config


def test_edges_parse_relays_and_joins() -> None:
    assert relay.parse("a/b>c") == (["a/b"], "c")
    assert relay.parse("l2+r2>out") == (["l2", "r2"], "out")
    assert relay.chain(["h0", "h1", "h2"]) == ["h0>h1", "h1>h2"]
    for bad in ("a", ">b", "a>", ""):
        with pytest.raises(ValueError, match="not an edge"):
            relay.parse(bad)


def test_shaped_floor_has_the_pipelines_shape() -> None:
    key_in, key_out, services = live._edges("pipeline", 1)
    assert (key_in, key_out) == ("bench1/frame", "bench1/out")
    assert len(services) == 5  # as the pipeline: two extractors, two estimators, the arbiter
    assert services[-1] == ["bench1/l2+bench1/r2>bench1/out"]
    _, _, chain = live._edges("chain", 1)
    assert len(chain) == live.HOPS - 1  # 4 hops: 3 relays between source and sink


def test_join_puts_once_both_inputs_have_delivered() -> None:
    port = free_port()
    settings = load_settings(zenoh={"connect": [f"tcp/127.0.0.1:{port}"]})
    with zenoh.open(zenoh_config(settings)) as s:
        got: list[bytes] = []
        done = threading.Event()

        def on(sample: zenoh.Sample) -> None:
            got.append(sample.payload.to_bytes())
            if len(got) == 2:
                done.set()

        sub = s.declare_subscriber("j/out", on)
        keep = relay.join(s, ["j/l", "j/r"], "j/out")
        # l leads by two; each r completes a pair, and its payload is what goes on
        for key, payload in (("j/l", b"l0"), ("j/l", b"l1"), ("j/r", b"r0"), ("j/r", b"r1"), ("j/l", b"l2")):
            s.put(key, payload)
        assert done.wait(5)
        time.sleep(0.2)  # l2 has no partner: nothing more may come
        assert got == [b"r0", b"r1"]
        del keep, sub


@pytest.mark.parametrize("topology", ["chain", "pipeline"])
def test_floor_delivers_every_frame(topology: str) -> None:
    r = live.floor("processes", 100.0, 1.0, free_port(), topology=topology)
    assert r.sent == 100 and r.received == r.sent
    assert len(r.latency_us) == r.sent and min(r.latency_us) > 0
    assert len(r.cpu) == (3 if topology == "chain" else 5)


def test_pipeline_measurement_counts_every_scale() -> None:
    r = live.pipeline("in_process", 100.0, 1.0, free_port())
    assert r.sent == 100 and r.received == r.sent
    assert 0 < min(r.latency_us) and max(r.latency_us) < 1e6


def test_subscriber_cost_measures_each_kind() -> None:
    r = live.subscriber_cost(60.0, 1.0, free_port())
    assert r.received == r.sent == 60  # the relay among them put every frame on
    assert {c["service"] for c in r.cpu} == set(live.SUBSCRIBERS)
    assert all(c["cpu_pct"] >= 0 and c["rss_mb"] > 0 for c in r.cpu)
