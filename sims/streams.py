"""Sequence and source identity: the one rule every consumer of a stream applies.

Pure: time comes in as an argument (the local arrival clock live, the source stamps
offline), so the live services and the offline pipeline judge a stream alike.

Every message derived from a kinematics frame carries the frame's seq and the identity
of its source (``Header.source``: a bridge instance, minted when it starts, so a
restarted bridge or a second replay is a new source). A consumer follows one source at
a time. A stream (one arm's intents, the kinematics, one arm's features) is *fresh*
while its last accepted message arrived no more than ``stale_timeout_s`` ago. For a
message of source ``src`` and seq ``s``, with ``last`` the stream's last accepted seq:

- the stream is not fresh (never heard, or silent for longer than the stale timeout):
  accepted, and the stream starts afresh (``restart``); if ``src`` is not the source
  followed so far and no stream of that source is fresh either, ``src`` is followed
  from now on;
- ``src`` is not the followed source while that one is fresh: refused
  (``second_source``): two sources in one namespace;
- ``last < s <= last + window``: the next one, accepted (``next``);
- ``s > last + window``: refused (``seq_jump``): a seq cannot run ahead that far while
  the stream is fresh (a frame a tick, and the stream is fresh for at most the stale
  timeout: about 15 frames at 60 Hz, 250 at 1 kHz), so one message with a huge seq
  (2^62, 1e9) can neither disable the stream nor take it over;
- ``last - window <= s <= last``: a duplicate or out of order, refused
  (``out_of_order``);
- ``s < last - window``: the source restarted its count (``restart``): accepted, the
  stream starts afresh.

A refused message does not keep the stream fresh: whatever is refused, the stream
starts afresh at most ``stale_timeout_s`` after its last accepted message.
"""

from __future__ import annotations

import logging
import os
import secrets
import socket
from typing import TYPE_CHECKING, TypeVar

if TYPE_CHECKING:
    from sims.messages import Features, Intent, KinematicsFrame, ModelUpdate, Scale, Stats

    M = TypeVar("M", KinematicsFrame, Features, Intent, Scale, ModelUpdate, Stats)  # a message with a header

NEXT, RESTART = "next", "restart"
SECOND_SOURCE, SEQ_JUMP, OUT_OF_ORDER = "second_source", "seq_jump", "out_of_order"
REFUSED = (SECOND_SOURCE, SEQ_JUMP, OUT_OF_ORDER)


def new_source_id(kind: str) -> str:
    """A source identity, new each time a source starts: ``{kind}-{host}-{pid}-{random}``."""
    host = "".join(c if c.isalnum() or c in "_.-" else "_" for c in socket.gethostname())[:40]
    return f"{kind}-{host}-{os.getpid()}-{secrets.token_hex(3)}"


def seq_verdict(last: int, seq: int, window: int) -> str:
    """NEXT, RESTART, SEQ_JUMP or OUT_OF_ORDER for a fresh stream of the followed source."""
    if seq > last:
        return NEXT if seq - last <= window else SEQ_JUMP
    return RESTART if last - seq > window else OUT_OF_ORDER


class SourceGate:
    """Which source a consumer follows, and a second source refused while it is fresh.

    ``fresh_ns`` is when the followed source's last message was accepted (any stream).
    ``announce`` is True for exactly the first refusal of each episode (an episode ends
    when a source is adopted), so a service logs one line, not one per message."""

    __slots__ = ("_announced", "announce", "refused", "seen_ns", "source", "stale_ns")

    def __init__(self, stale_timeout_s: float) -> None:
        self.stale_ns = stale_timeout_s * 1e9
        self.source: str | None = None
        self.seen_ns: int | None = None
        self.refused = 0
        self.announce = False
        self._announced = False

    def fresh(self, now_ns: int) -> bool:
        return self.seen_ns is not None and now_ns - self.seen_ns <= self.stale_ns

    def admit(self, source: str, now_ns: int) -> str | None:
        """None: ``source`` is the followed one; RESTART: it is adopted now (every stream
        starts afresh); SECOND_SOURCE: refused, another source is fresh."""
        self.announce = False
        if source == self.source:
            return None
        if self.fresh(now_ns):
            self.refused += 1
            self.announce = not self._announced
            self._announced = True
            return SECOND_SOURCE
        self.source = source
        self._announced = False
        return RESTART

    def accepted(self, now_ns: int) -> None:
        self.seen_ns = now_ns


class StreamGate:
    """The whole rule for a consumer of one stream (the feature extractor's kinematics,
    the trainer's features of an arm): :meth:`check` returns NEXT, RESTART or the reason
    it refuses the message (one of REFUSED)."""

    __slots__ = ("seen_ns", "seq", "sources", "window")

    def __init__(self, stale_timeout_s: float, window: int) -> None:
        self.sources = SourceGate(stale_timeout_s)
        self.window = window
        self.seq = -1
        self.seen_ns: int | None = None

    def check(self, source: str, seq: int, now_ns: int) -> str:
        gate = self.sources
        adopted = gate.admit(source, now_ns)
        if adopted == SECOND_SOURCE:
            return SECOND_SOURCE
        fresh = self.seen_ns is not None and now_ns - self.seen_ns <= gate.stale_ns
        verdict = RESTART if adopted == RESTART or not fresh else seq_verdict(self.seq, seq, self.window)
        if verdict in REFUSED:
            return verdict
        self.seq, self.seen_ns = seq, now_ns
        gate.accepted(now_ns)
        return verdict


def announce_second_source(log: logging.Logger, service: str, ns: str, gate: SourceGate, refused: str) -> None:
    """One line when ``gate`` first refuses a second source in an episode."""
    if gate.announce:
        log.error("%s: a second source %r in namespace %r while following %r: its messages are refused "
                  "(two bridges or replays in one namespace?)", service, refused or "(unnamed)", ns,
                  gate.source or "(unnamed)")


def with_source(frame: M, source: str) -> M:
    """``frame`` (any message with a header) stamped with its source's identity."""
    return frame.model_copy(update={"header": frame.header.model_copy(update={"source": source})})
