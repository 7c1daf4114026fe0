"""Bare relays: what arrives is put on again from Zenoh's callback, untouched. The
floors the pipeline's latency is measured against are built from these: Zenoh hops
with no decoding and no work.

An edge ``IN>OUT`` relays every sample. A join ``IN1+IN2>OUT`` waits, as the arbiter
does for the two arms, until both inputs have delivered their n-th sample and then puts
the one that completed the pair; it counts, it does not look inside.

Two ends that put nothing, to see what a subscriber costs before any work: ``IN>.ring``
takes samples into Zenoh's ring channel and no Python runs; ``IN>.noop`` runs an empty
Python callback on Zenoh's thread.
"""

from __future__ import annotations

import itertools
import signal
import sys
import threading
from collections.abc import Callable
from typing import Any

import zenoh

from sims.config import load_settings
from sims.runtime import zenoh_config


def relay(session: zenoh.Session, key_in: str, key_out: str) -> tuple[zenoh.Publisher, zenoh.Subscriber[None]]:
    pub = session.declare_publisher(key_out, express=True)

    def forward(s: zenoh.Sample) -> None:
        pub.put(s.payload)

    return pub, session.declare_subscriber(key_in, zenoh.handlers.Callback(forward, indirect=False))


def join(session: zenoh.Session, keys_in: list[str], key_out: str,
         ) -> tuple[zenoh.Publisher, list[zenoh.Subscriber[None]]]:
    pub = session.declare_publisher(key_out, express=True)
    counts = [0] * len(keys_in)
    lock = threading.Lock()  # the inputs may arrive on different Zenoh threads

    def on(i: int, s: zenoh.Sample) -> None:
        with lock:
            before = min(counts)
            counts[i] += 1
            if min(counts) > before:
                pub.put(s.payload)

    def input_(i: int) -> Callable[[zenoh.Sample], None]:
        return lambda s: on(i, s)

    subs = [session.declare_subscriber(k, zenoh.handlers.Callback(input_(i), indirect=False))
            for i, k in enumerate(keys_in)]
    return pub, subs


def end(session: zenoh.Session, key_in: str, kind: str) -> zenoh.Subscriber[Any]:
    if kind == ".ring":
        return session.declare_subscriber(key_in, zenoh.handlers.RingChannel(1))
    if kind == ".noop":
        def nothing(_s: zenoh.Sample) -> None:
            pass

        return session.declare_subscriber(key_in, zenoh.handlers.Callback(nothing, indirect=False))
    raise ValueError(f"not an end: {kind!r} (.ring or .noop)")


def parse(edge: str) -> tuple[list[str], str]:
    """``"a>b"`` -> (["a"], "b"); ``"a+b>c"`` -> (["a", "b"], "c")."""
    ins, sep, out = edge.partition(">")
    if not sep or not out or not ins:
        raise ValueError(f"not an edge IN>OUT or IN1+IN2>OUT: {edge!r}")
    return ins.split("+"), out


def chain(keys: list[str]) -> list[str]:
    """The edges of a chain K0 -> K1 -> K2 ..."""
    return [f"{a}>{b}" for a, b in itertools.pairwise(keys)]


def main(argv: list[str]) -> None:
    """``relay ENDPOINT EDGE [EDGE ...]``: every edge on one session; a liveliness token
    ``OUT/alive`` for each, once it is declared."""
    endpoint, *edges = argv
    settings = load_settings(zenoh={"connect": [endpoint]})
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    with zenoh.open(zenoh_config(settings)) as session:
        keep: list[object] = []  # held, so nothing is undeclared until the end
        tokens = []
        for ins, out in map(parse, edges):
            if out.startswith("."):
                keep.append(end(session, ins[0], out))
                tokens.append(session.liveliness().declare_token(f"{ins[0]}/{out[1:]}/alive"))
            else:
                keep.append(relay(session, ins[0], out) if len(ins) == 1 else join(session, ins, out))
                tokens.append(session.liveliness().declare_token(f"{out}/alive"))
        stop.wait()


if __name__ == "__main__":
    main(sys.argv[1:])
