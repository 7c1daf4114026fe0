"""Faults: a service that hangs and dies, or the router killed, mid-run. The applied MSF never leaves its
bounds and is never NaN, falls to msf_min when intent stops, and the pipeline
recovers by itself within 2 s of the process (or router) being back."""

from __future__ import annotations

import itertools
import math
import os
import signal
import subprocess
import sys
import threading
import time

import pytest

from sims.runtime import Node
from tests.conftest import free_port
from tests.test_live import Watch, _children

pytestmark = pytest.mark.integration

STALE_S, RAMP_S = 0.25, 0.4  # stale timeout, and (0.4 - 0.2) / failsafe_rate 0.5 /s
SLACK_S = 0.6  # scheduling on a loaded 2-core test machine
HANG_S = 1.5  # > STALE_S + RAMP_S + SLACK_S


def in_bounds(watch: Watch) -> None:
    for s in watch.scales:
        for x in (s.msf, s.msf_left, s.msf_right):
            assert not math.isnan(x) and 0.2 <= x <= 0.4, s


def msf_up(watch: Watch) -> bool:
    return any(s.msf > 0.3 and not s.failsafe for s in watch.scales[-30:])


def new_instance(watch: Watch, service: str, before: set[str]) -> float | None:
    """When (wall clock, s) a new instance of ``service`` first reported, if it has."""
    fresh = [k for k in watch.stats if k.startswith(service + "/") and k not in before]
    return watch.first_seen[fresh[0]] if fresh else None


class Timed(Watch):
    """Times from the messages' own stamps (wall clock, seconds), not from when this
    watcher got round to them: on a loaded machine its queue may lag."""

    def __init__(self, node: Node) -> None:
        self.first_seen: dict[str, float] = {}
        self.scale_times: list[float] = []
        super().__init__(node)

    def _on_stats(self, s) -> None:
        self.first_seen.setdefault(s.service + "/" + s.instance, s.header.stamp_ns * 1e-9)
        super()._on_stats(s)

    def _on_scale(self, s) -> None:
        self.scale_times.append(s.header.stamp_ns * 1e-9)
        super()._on_scale(s)


@pytest.mark.parametrize("victim", ["intent-estimator", "feature-extractor", "msf-arbiter"])
def test_kill_a_service_fails_safe_and_recovers(bus, victim) -> None:
    with Node(bus.settings(), "test", "watch") as node:
        watch = Timed(node)
        up = bus.start("up", "--no-trainer", "--seed", "2")
        assert watch.wait_for(lambda: len(watch.stats) >= 6, 30), sorted(watch.stats)
        assert watch.wait_for(lambda: msf_up(watch), 40), "the sim reached a coarse phase"
        before = set(watch.stats)
        pids = [pid for pid, cmd in _children(up.pid).items() if f" {victim} " in cmd + " "]
        assert pids, _children(up.pid)
        killed_at = time.time()
        n0 = len(watch.scales)
        # the process hangs for a second, then dies: a restart cannot come back before
        # the stale timeout (a bare SIGKILL is sometimes restarted within 0.26 s here)
        for pid in pids:
            os.kill(pid, signal.SIGSTOP)
        watch.serve(HANG_S)
        for pid in pids:
            os.kill(pid, signal.SIGKILL)

        if victim == "msf-arbiter":
            # nobody publishes a scale: the bridge keeps its last, bounded one
            assert watch.wait_for(lambda: new_instance(watch, victim, before) is not None, 15)
        else:
            # intent stops: the arbiter ramps the MSF down to msf_min, marked failsafe
            assert watch.wait_for(lambda: new_instance(watch, victim, before) is not None, 15)
            back = new_instance(watch, victim, before)
            watch.serve(0.5)
            after = list(zip(watch.scale_times[n0:], watch.scales[n0:]))
            failsafe = [(t, s) for t, s in after if s.failsafe and t < back]
            assert failsafe, "the arbiter failed safe while intent was missing"
            assert failsafe[0][0] - killed_at < STALE_S + SLACK_S
            msfs = [s.msf for _, s in failsafe]
            assert msfs == sorted(msfs, reverse=True), "ramping down, never up"
            # the hang outlasts the stale timeout plus the whole ramp: the floor is reached in time
            assert any(s.msf == 0.2 for t, s in failsafe if t - killed_at < STALE_S + RAMP_S + SLACK_S)
        back = new_instance(watch, victim, before)
        # recovered: fresh (not fail-safe) scales again, within 2 s of the process being back
        assert watch.wait_for(lambda: any(not s.failsafe and t > back for t, s in zip(watch.scale_times, watch.scales)), 5)
        recovered = next(t for t, s in zip(watch.scale_times, watch.scales) if not s.failsafe and t > back)
        assert recovered - back < 2.0
        in_bounds(watch)
        up.send_signal(signal.SIGINT)
        up.wait(timeout=10)


def test_router_restart(tmp_path) -> None:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    ns = f"router{port}"
    client = ["--mode", "client", "--connect", endpoint, "--namespace", ns]

    def router() -> subprocess.Popen:
        return subprocess.Popen([sys.executable, "-m", "sims", "router", "--listen", endpoint, "--namespace", ns],
                                stderr=subprocess.DEVNULL)

    r = router()
    up = subprocess.Popen([sys.executable, "-m", "sims", "up", "--no-trainer", *client])
    try:
        from sims.config import load_settings

        settings = load_settings(namespace=ns, zenoh={"mode": "client", "connect": [endpoint]})
        with Node(settings, "test", "watch") as node:
            watch = Timed(node)
            assert watch.wait_for(lambda: len(watch.stats) >= 6 and len(watch.scales) > 60, 30), sorted(watch.stats)
            r.send_signal(signal.SIGKILL)
            r.wait()
            watch.serve(1.5)
            n0 = len(watch.scales)
            r = router()
            back = time.time()
            assert watch.wait_for(lambda: any(not s.failsafe for s in watch.scales[n0:]), 10), "scales again"
            recovered = next(t for t, s in zip(watch.scale_times[n0:], watch.scales[n0:]) if not s.failsafe)
            # the router process needs a moment to start listening: count from its start
            assert recovered - back < 2.0 + 1.0, recovered - back
            in_bounds(watch)
    finally:
        up.send_signal(signal.SIGINT)
        up.wait(timeout=10)
        r.send_signal(signal.SIGTERM)
        r.wait(timeout=5)


def _features(seq: int) -> bytes:
    from sims.codec import encode
    from sims.messages import Features, Header

    return encode(Features(header=Header(seq=seq, stamp_ns=seq), arm="left", f1=0.1, f2=0.1, f3=0.1))


@pytest.mark.parametrize("inline", [False, True], ids=["queued", "inline"])
def test_a_slow_consumer_drops_and_counts_but_never_stalls_the_publisher(bus, inline: bool) -> None:
    """A bounded queue: the slow handler sees what fits, the rest is counted as dropped,
    and the publisher (here blocking on congestion, the strictest case) is never held.
    A node that handles samples on Zenoh's thread (inline) moves a slow handler's
    samples to the queue after its first slow step, so the same holds."""
    import zenoh

    from sims import keys
    from sims.messages import Features

    slow_settings = bus.settings(queue_size=50)
    handled = []
    with Node(slow_settings, "test", "slow", inline=inline) as slow, Node(bus.settings(), "test", "fast") as fast:
        slow.subscribe(keys.features(slow.ns, "left"), Features, lambda f: (time.sleep(0.005), handled.append(f)))
        pub = fast.session.declare_publisher(keys.features(fast.ns, "left"), congestion_control=zenoh.CongestionControl.BLOCK)
        time.sleep(1.0)  # discovery
        n = 2000
        t0 = time.perf_counter()
        for seq in range(n):
            pub.put(_features(seq))
        put_s = time.perf_counter() - t0
        end = time.monotonic() + 10
        while time.monotonic() < end and slow.received + slow.dropped["queue_full"] < n:
            slow.serve_until(time.time_ns() + 1e8)
        slow.serve_until(time.time_ns() + 0.5e9)  # drain what is queued
    assert slow.received + slow.dropped["queue_full"] == n
    assert slow.dropped["queue_full"] > 0 and len(handled) == slow.received
    assert put_s < 2.0, f"the publisher was held for {put_s:.2f} s"
    if inline:
        assert slow.queued >= slow.received - 1  # only the first, before it was known slow


def test_an_inline_node_handles_in_order_on_zenohs_thread_and_queues_only_while_slow(bus) -> None:
    """Quick steps run on Zenoh's thread (no hand-off); a run of slow steps sends the
    samples through the queue; back to quick, back inline. Order is kept throughout
    and every sample is either handled or counted."""
    import threading

    from sims import keys
    from sims.messages import Features

    handled: list[tuple[int, bool]] = []
    main = threading.current_thread()

    def handler(f: Features) -> None:
        if 100 <= f.header.seq < 103:
            time.sleep(0.06)  # slower than the budget
        handled.append((f.header.seq, threading.current_thread() is main))

    # a budget well above what a loaded test machine's stalls make of a quick step
    with Node(bus.settings(inline_budget_us=20_000), "test", "inline", inline=True) as node, \
            Node(bus.settings(), "test", "pub") as src:
        node.subscribe(keys.features(node.ns, "left"), Features, handler)
        pub = src.publisher(keys.features(src.ns, "left"))
        time.sleep(1.0)  # discovery
        n = 600
        for seq in range(n):
            pub.put(_features(seq))
            node.serve_until(time.time_ns() + 1_000_000)  # the worker, for what is queued
        end = time.monotonic() + 10
        while time.monotonic() < end and node.received + sum(node.dropped.values()) < n:
            node.serve_until(time.time_ns() + 1e8)
    seqs = [s for s, _ in handled]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    assert node.received + sum(node.dropped.values()) == n
    def share_on_worker(lo: int, hi: int) -> float:
        part = [w for s, w in handled if lo <= s < hi]
        return sum(part) / max(len(part), 1)

    assert share_on_worker(0, 100) <= 0.05, "quick steps ran on Zenoh's thread"
    assert share_on_worker(101, 200) >= 0.9, "after a slow step, samples went through the queue"
    assert share_on_worker(400, n) <= 0.05, "back to quick steps, back inline"


def test_a_handler_that_raises_on_zenohs_thread_stops_the_node(bus) -> None:
    """A bug in a handler stops the service as it would on the worker (the supervisor
    restarts it), not a traceback swallowed on Zenoh's thread."""
    from sims import keys
    from sims.messages import Features

    def handler(f: Features) -> None:
        raise RuntimeError("a bug")

    with Node(bus.settings(), "test", "inline", inline=True) as node, Node(bus.settings(), "test", "pub") as src:
        node.subscribe(keys.features(node.ns, "left"), Features, handler)
        pub = src.publisher(keys.features(src.ns, "left"))
        time.sleep(1.0)
        pub.put(_features(0))
        with pytest.raises(RuntimeError, match="a bug"):
            node.serve_until(time.time_ns() + 3e9)


PESTERED_NODE = """
import os, signal, sys, threading, time
from sims.config import load_settings
from sims.runtime import Node

signal.signal(signal.SIGUSR1, lambda *_: None)  # a harmless signal, many times a second

def pester():
    while True:
        time.sleep(0.001)
        os.kill(os.getpid(), signal.SIGUSR1)

settings = load_settings(namespace="pester", zenoh={"connect": [sys.argv[1]]})
with Node(settings, "test", "pestered", inline=True) as node:
    node.every(0.01, lambda: None)  # short waits: many chances for a signal at a wait's end
    threading.Thread(target=pester, daemon=True).start()
    t0 = time.monotonic()
    node.serve_until(time.time_ns() + 4e9)
    print(f"returned after {time.monotonic() - t0:.2f} s", flush=True)
os._exit(0)
"""


def test_the_worker_loop_survives_signals_and_stops_on_time() -> None:
    """The worker's wait for a sample must wake on time however often a signal lands in
    it (CPython 3.11's SimpleQueue.get(timeout) can block for good then, and SIGTERM
    would never stop an idle service)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    p = subprocess.run([sys.executable, "-c", PESTERED_NODE, endpoint], capture_output=True, text=True, timeout=30)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "returned after" in p.stdout
    assert float(p.stdout.split()[2]) < 5.5


def test_a_timer_that_returns_a_delay_sleeps_that_long(bus) -> None:
    calls: list[float] = []

    def slow() -> float:
        calls.append(time.monotonic())
        return 0.3  # nothing to do for 0.3 s, whatever the period

    with Node(bus.settings(), "test", "timer") as node:
        node.every(0.02, slow)
        node.serve_until(time.time_ns() + 1.0e9)
    assert 3 <= len(calls) <= 5  # at 0, 0.3, 0.6, 0.9 s; at 0.02 s it would be about 50
    gaps = [b - a for a, b in itertools.pairwise(calls)]
    assert all(g >= 0.29 for g in gaps)


SPINNING_NODE = """
import sys
from sims.config import load_settings
from sims.runtime import Node
settings = load_settings(namespace="burst", zenoh={"connect": [sys.argv[1]]})
with Node(settings, "test", "burst") as node:
    print("up", flush=True)
    node.spin()
print("stopped", flush=True)
"""


def test_a_burst_of_sigterms_stops_a_service_rather_than_hanging_it() -> None:
    """A child of sims up gets the parent-death SIGTERM and maybe a kill of its own at
    once: handlers nested in the main thread must not wait for each other's lock (before
    the fix, 9 of 10 such processes hung for good)."""
    for _ in range(2):
        p = subprocess.Popen([sys.executable, "-c", SPINNING_NODE, f"tcp/127.0.0.1:{free_port()}"],
                             stdout=subprocess.PIPE, text=True)
        try:
            assert p.stdout.readline().strip() == "up"
            time.sleep(0.2)  # in its loop, handlers installed

            def send(pid: int = p.pid) -> None:
                for _ in range(2000):
                    try:
                        os.kill(pid, signal.SIGTERM)
                    except ProcessLookupError:
                        return

            senders = [threading.Thread(target=send) for _ in range(3)]
            for t in senders:
                t.start()
            for t in senders:
                t.join()
            assert p.wait(timeout=10) == 0
        finally:
            if p.poll() is None:
                p.kill()
                p.wait()
