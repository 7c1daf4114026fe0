"""A bare relay: what arrives on IN is put on OUT from Zenoh's callback, untouched.
A chain of these is the floor the pipeline's latency is measured against: the same
number of Zenoh hops, no decoding, no work."""

from __future__ import annotations

import signal
import sys
import threading

import zenoh


def relay(session: zenoh.Session, key_in: str, key_out: str):  # noqa: ANN201
    pub = session.declare_publisher(key_out, express=True)
    return pub, session.declare_subscriber(key_in, zenoh.handlers.Callback(lambda s: pub.put(s.payload), indirect=False))


def main(argv: list[str]) -> None:
    """``relay ENDPOINT K0 K1 [K2 ...]``: relays K0 -> K1 -> K2 ... on one session."""
    from sims.config import load_settings
    from sims.runtime import zenoh_config

    endpoint, *chain = argv
    settings = load_settings(zenoh={"connect": [endpoint]})
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    with zenoh.open(zenoh_config(settings)) as session:
        _keep = [relay(session, a, b) for a, b in zip(chain, chain[1:])]
        _tokens = [session.liveliness().declare_token(f"{b}/alive") for b in chain[1:]]
        stop.wait()


if __name__ == "__main__":
    main(sys.argv[1:])
