"""MSF arbiter service: the chosen estimator's intents in (both arms), the scale out.

Staleness runs on this machine's clock (when an intent arrived); the ramps run on
the source stamps, so the live trace equals the offline one for the same input.

Several estimators may run per arm; the arbiter follows the one named by
``arbiter_estimator`` and counts the others as shadow. ``sims ctl arbiter --estimator
NAME`` switches it at run time through the queryable on ``sims/{ns}/ctl/arbiter``
(a JSON request ``{"estimator": NAME}``; an unknown name is answered with an error).

Each arm's intents come on their own key: an intent whose payload names the other arm
is dropped (``wrong_arm``). What the seq and source rule refuses is dropped under its
reason (``second_source``, ``seq_jump``, ``out_of_order``); a second source is also
logged, once, in one line.
"""

from __future__ import annotations

import json
import logging
import time

from services.msf_arbiter.ramp import MsfArbiter, Output, RampParams
from sims import keys
from sims.config import Settings
from sims.messages import Header, Intent, Scale
from sims.runtime import Composition, Node, Percentiles, instance_name
from sims.streams import SECOND_SOURCE, announce_second_source

log = logging.getLogger("sims.arbiter")

FAILSAFE_TICK_S = 0.02


class EstimatorChoice:
    """Which estimator drives the MSF; switched from Zenoh's thread, read by the worker
    (one attribute assignment: atomic)."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.switches = 0

    def request(self, payload: bytes) -> tuple[bool, str]:
        from services.intent_estimator.estimators import available

        try:
            request = json.loads(payload or b"{}")
        except json.JSONDecodeError:
            return False, "request is not JSON"
        if not isinstance(request, dict) or set(request) - {"estimator"}:
            return False, 'expected {"estimator": NAME}'
        name = request.get("estimator")
        if name is None:
            return True, self.name
        names = available()
        if name not in names:
            return False, f"unknown estimator {name!r} (available: {', '.join(names)})"
        if name != self.name:
            log.warning("arbiter: estimator %s -> %s", self.name, name)
            self.name = name
            self.switches += 1
        return True, self.name


def to_scale(out: Output) -> Scale:
    # the arbiter's own bounded, finite output: no need to validate it again
    return Scale.model_construct(
        header=Header.model_construct(seq=out.seq, stamp_ns=out.stamp_ns, schema_version=1, source=out.source),
        msf=out.msf,
        msf_left=out.msf_left,
        msf_right=out.msf_right,
        failsafe=out.failsafe,
    )


def main(settings: Settings, duration_s: float | None = None, composition: Composition | None = None) -> None:
    arbiter = MsfArbiter(RampParams.from_settings(settings))
    choice = EstimatorChoice(settings.arbiter_estimator)
    latency = Percentiles()
    with Node(settings, "msf-arbiter", instance_name(), composition, inline=True) as node:
        msf_key = keys.msf(node.ns)
        node.extra.update(estimator=choice.name, msf=arbiter.msf, estimator_switches=0, shadow=0)

        last: list[Output] = []

        def publish(out: Output | None) -> None:
            if out is None:
                return
            node.publish(msf_key, to_scale(out))
            if not out.failsafe:
                latency.add((time.time_ns() - out.stamp_ns) / 1000.0)
            last[:] = [out]

        def report() -> None:  # once a stats period, not per sample: sorting costs
            if last:
                out = last[0]
                node.extra.update(msf=round(out.msf, 4), msf_left=round(out.msf_left, 4),
                                  msf_right=round(out.msf_right, 4), failsafe=int(out.failsafe))
            node.extra.update(latency_us_p50=latency.p(0.5), latency_us_p99=latency.p(0.99), source=arbiter.source)

        def on_intent(arm: str, intent: Intent) -> None:
            if intent.arm != arm:
                node.drop("wrong_arm")  # the payload must say what its key says
                return None
            if intent.impl != choice.name:
                node.extra["shadow"] += 1  # another estimator, running beside: not a drop
                return None
            before = arbiter.rejected
            h = intent.header
            out = arbiter.update(
                # staleness by arrival, not by when this thread got to it: a stalled
                # worker must not make fresh intents look stale
                arm, h.seq, h.stamp_ns, intent.label, intent.confidence, node.rx_ns, h.source
            )
            if arbiter.rejected != before:
                node.drop(arbiter.reason or "rejected")
                if arbiter.reason == SECOND_SOURCE:
                    announce_second_source(log, "msf-arbiter", node.ns, arbiter.sources, h.source)
            publish(out)
            return None

        def on_ctl(query) -> None:  # noqa: ANN001
            payload = query.payload.to_bytes() if query.payload is not None else b""
            ok, text = choice.request(payload)
            node.extra.update(estimator=choice.name, estimator_switches=choice.switches)
            if ok:
                query.reply(keys.ctl(node.ns, "arbiter"), json.dumps({"estimator": text}))
            else:
                query.reply_err(text)

        for arm in ("left", "right"):
            node.subscribe(keys.intent_any_impl(node.ns, arm), Intent, lambda i, arm=arm: on_intent(arm, i))
        node.queryable(keys.ctl(node.ns, "arbiter"), on_ctl)
        node.before_stats(report)
        # the fail-safe needs no faster clock than 50 Hz; the output rate follows the input.
        # While intents are fresh nothing can fail safe before the freshest goes stale:
        # the timer sleeps until then (about 4 wakes a second at 60 Hz input, not 50)
        tick_s = max(1.0 / settings.rate_hz, FAILSAFE_TICK_S)

        def failsafe() -> float:
            now = time.time_ns()
            publish(arbiter.tick(now))
            return arbiter.next_tick_s(now, tick_s)

        node.every(tick_s, failsafe)
        node.spin(duration_s)
