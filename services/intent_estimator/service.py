"""Intent estimator service: one arm's features in, its intent out (one implementation).

Models hot-swap: a model published on ``sims/{ns}/model/{arm}`` is validated again and
replaces the current one between two samples (the swap runs on the same worker thread
as estimation, so no sample sees half a model); a rejected one is counted and the last
good model stays. A model is taken only as the next version of the current one (the
trainer numbers each arm's models one by one): a model far ahead (version 1e9) is
refused (``model_version``), so one message can neither take over nor lock out the
trainer's later refits. At start the estimator asks the model key's queryable (the
trainer) for the model after its own, and after each one it gets, the next, so a late
or restarted estimator catches up at once, one version at a time, without a refit.

An estimate that breaks the estimator contract is dropped (``invalid_estimate``, logged
once), never sent.
"""

from __future__ import annotations

import json
import logging
import math

from services.intent_estimator.estimators import IntentEstimator, create
from services.intent_estimator.fcm import validate_model
from sims import keys
from sims.codec import decode
from sims.config import Settings
from sims.errors import DecodeError, ModelRejected
from sims.messages import LABELS, Features, Intent, ModelUpdate
from sims.runtime import Composition, Node, instance_name

log = logging.getLogger("sims.estimator")


class Estimating:
    """The current estimator of one arm, and the model swap rule."""

    def __init__(self, estimator: IntentEstimator, arm: str) -> None:
        self.estimator = estimator
        self.arm = arm
        self.swaps = 0
        self.rejected = 0
        self.reason: str | None = None  # why the last offer was refused, if it was counted
        self._warned_version = False

    def offer(self, update: ModelUpdate) -> bool:
        """Swap to the update's model if it is for this arm, the next version (current
        + 1) and valid. An older or the same version is ignored (the trainer's answer
        at start may be the model in use); one further ahead is refused and counted."""
        self.reason = None
        current = self.estimator.model_version
        version = update.model.version
        if update.arm != self.arm or version <= current or not self.estimator.uses_model:
            return False
        if version != current + 1:
            self.rejected += 1
            self.reason = "model_version"
            if not self._warned_version:  # one line, not one per spoofed message
                self._warned_version = True
                log.warning("estimator %s: model v%d refused: the next version is v%d", self.arm, version, current + 1)
            return False
        try:
            swapped = self.estimator.with_model(validate_model(update.model))
        except ModelRejected as exc:
            self.rejected += 1
            self.reason = "model_rejected"
            log.warning("estimator %s: model v%d rejected: %s", self.arm, version, exc)
            return False
        if swapped is None:
            return False
        self.estimator = swapped
        self.swaps += 1
        log.info("estimator %s: now on model v%d", self.arm, version)
        return True


def main(settings: Settings, arm: str, impl: str, duration_s: float | None = None,
         composition: Composition | None = None) -> None:
    state = Estimating(create(impl, settings, arm), arm)
    with Node(settings, "intent-estimator", instance_name(f"{arm}-{impl}"), composition, inline=True) as node:
        ns = node.ns

        def note() -> None:
            node.extra.update(arm=arm, impl=impl, model_version=state.estimator.model_version,
                              model_swaps=state.swaps, models_rejected=state.rejected)

        last: list[Intent] = []
        estimated = [0]

        warned = [False]

        def on_features(features: Features) -> Intent | None:
            if features.arm != arm:
                node.drop("wrong_arm")
                return None
            intent = state.estimator.step(features)
            if intent is None:
                node.drop("invalid_estimate")
                if not warned[0]:
                    warned[0] = True
                    log.error("estimator %s/%s: an estimate not sent: %s", arm, impl, state.estimator.problem)
                return None
            last[:] = [intent]
            estimated[0] += 1
            return intent

        def report() -> None:  # once a stats period, not per sample
            if last:
                node.extra.update(label=LABELS[last[0].label], confidence=round(last[0].confidence, 3))
            node.extra["features"] = estimated[0]

        def on_model(update: ModelUpdate, answered: bool = False) -> None:
            swapped = state.offer(update)
            if state.reason is not None:
                node.drop(state.reason)
            note()
            if swapped and answered:
                ask_next()  # the trainer may hold a newer one still: catch up

        node.subscribe(keys.model(ns, arm), ModelUpdate, on_model)

        def on_reply(reply) -> None:  # noqa: ANN001  (Zenoh's thread: hand over)
            if reply.ok is None:
                return
            try:
                update = decode(reply.ok.payload.to_bytes(), ModelUpdate)
            except DecodeError as exc:
                reason = exc.reason  # the name `exc` is gone once this block ends
                node.call_soon(lambda: node.drop(reason))
                return
            node.call_soon(lambda: on_model(update, answered=True))

        def ask_next() -> None:
            # the model after ours: the trainer answers with exactly that one, if it has it
            after = json.dumps({"after": state.estimator.model_version})
            node.session.get(keys.model(ns, arm), on_reply, payload=after, timeout=1.0)

        # the model after ours, now: whoever serves the model key (the trainer) answers.
        # Asked again shortly after, in case the trainer was not yet discovered.
        asks = iter((0, 1, 2))

        def ask() -> float | None:
            if next(asks, None) is None:
                return math.inf  # asked enough: this timer need not wake again
            ask_next()
            return None

        ask()
        node.every(0.3, ask)
        node.before_stats(report)
        note()
        node.subscribe(keys.features(ns, arm), Features, on_features, keys.intent(ns, arm, impl))
        node.spin(duration_s)
