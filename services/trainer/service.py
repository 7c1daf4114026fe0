"""The online trainer: features in, refitted models out on ``sims/{ns}/model/{arm}``.

Fitting runs on a background thread, never on the estimators' path (they keep
estimating with the model they have and swap when a new one arrives). Each arm's
current model is also served by a queryable on its model key, so an estimator that
starts late gets it at once. Accepted models are saved in the user's profile.

Versions: each arm's models are numbered one by one (the next is the current + 1), as
the estimators take only the next version. A query with ``{"after": V}`` is answered
with this arm's model V + 1, if the trainer has it (an estimator that is behind catches
up one version at a time); without a payload, with the current model.

Features are bound to their source (the seq and source rule of ``sims/streams.py``): a
second source's features, a seq far ahead or out of order are dropped, counted, and
never reach a buffer; a restart of the stream (a new source, a seq far below, or the
stream back from stale) starts a new buffer, so one sequence never mixes two sources.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from services.intent_estimator.fcm import load_model
from services.trainer import profile
from services.trainer.fit import refit
from services.trainer.selection import SequenceBuffer
from sims import keys
from sims.codec import encode
from sims.config import Settings
from sims.errors import ModelRejected
from sims.messages import Features, FcmModel, Header, ModelUpdate
from sims.runtime import Composition, Node, instance_name
from sims.streams import NEXT, RESTART, StreamGate, announce_second_source

log = logging.getLogger("sims.trainer")


REFIT_NICE = 10


def background_priority() -> None:
    """Lower this thread's CPU priority (Linux: niceness is per thread): a refit must
    never take the CPU from the estimators on the same machine."""
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), REFIT_NICE)
    except (OSError, AttributeError):  # not permitted or not Linux: run at normal priority
        pass


def starting_model(settings: Settings, arm: str) -> FcmModel:
    """The profile's newest model for the arm, else the model file (or the shipped one)."""
    if settings.profile_dir is not None:
        found = profile.latest(settings.profile_dir, arm)
        if found is not None:
            return found
    return load_model(settings.model_file)


class ArmTrainer:
    """One arm's buffer, sequences and current model (touched only on the worker thread)."""

    def __init__(self, settings: Settings, arm: str) -> None:
        t = settings.trainer
        self.arm = arm
        self.buffer = SequenceBuffer(t.min_points, t.max_points, t.qcd_threshold)
        self.sequences: list[np.ndarray] = []
        self.current = starting_model(settings, arm)
        self.models = {self.current.version: self.current}  # every version it had, for catch-up
        self.gate = StreamGate(settings.stale_timeout_s, settings.seq_window)
        self.fitting = False
        self.last_fit = 0.0
        self.accepted = 0
        self.rejected = 0


def main(settings: Settings, duration_s: float | None = None, composition: Composition | None = None) -> None:
    arms = {arm: ArmTrainer(settings, arm) for arm in settings.arms}
    fitter = ThreadPoolExecutor(max_workers=1, thread_name_prefix="refit", initializer=background_priority)
    with Node(settings, "trainer", instance_name(), composition) as node:
        ns = node.ns

        def update_stats() -> None:
            for a in arms.values():
                node.extra[f"{a.arm}_version"] = a.current.version
                node.extra[f"{a.arm}_sequences"] = len(a.sequences)
                node.extra[f"{a.arm}_accepted"] = a.accepted
                node.extra[f"{a.arm}_rejected"] = a.rejected

        def publish(a: ArmTrainer) -> None:
            msg = ModelUpdate(header=Header(seq=a.current.version, stamp_ns=time.time_ns()), arm=a.arm, model=a.current)
            node.publish(keys.model(ns, a.arm), msg)

        def serve_current(arm: str):  # noqa: ANN202
            def on_query(query) -> None:  # noqa: ANN001
                a = arms[arm]
                model = a.current
                if query.payload is not None:
                    try:
                        after = json.loads(query.payload.to_bytes())["after"]
                        model = a.models[after + 1] if type(after) is int else None
                    except (ValueError, KeyError, TypeError):
                        model = None
                    if model is None:
                        query.reply_err('expected {"after": VERSION} of a version this trainer has a successor for')
                        return
                msg = ModelUpdate(header=Header(seq=model.version, stamp_ns=time.time_ns()), arm=arm, model=model)
                query.reply(keys.model(ns, arm), encode(msg))

            return on_query

        def finished(a: ArmTrainer, result: FcmModel | Exception) -> None:
            a.fitting = False
            if isinstance(result, Exception):
                a.rejected += 1
                log.warning("trainer: %s model rejected: %s", a.arm, result)
            else:
                a.current = result
                a.models[result.version] = result
                a.accepted += 1
                if settings.profile_dir is not None:
                    profile.save(settings.profile_dir, a.arm, result)
                publish(a)
                log.info("trainer: %s model v%d published", a.arm, result.version)
            update_stats()

        def fit_job(a: ArmTrainer, sequences: list[np.ndarray], version: int) -> None:
            try:
                result: FcmModel | Exception = refit(sequences, settings, version, {"arm": a.arm, "user": settings.user})
            except (ModelRejected, ValueError, FloatingPointError) as exc:
                result = exc
            node.call_soon(lambda: finished(a, result))

        def next_version(a: ArmTrainer) -> int:
            # one above this arm's current (the estimators take only the next), which is
            # above every profile file of this arm or of both (the current is the newest)
            return a.current.version + 1

        def on_features(arm: str, f: Features) -> None:
            a = arms[arm]
            if f.arm != arm:
                node.drop("wrong_arm")  # the payload must say what its key says
                return None
            verdict = a.gate.check(f.header.source, f.header.seq, node.rx_ns)
            if verdict not in (NEXT, RESTART):
                node.drop(verdict)
                announce_second_source(log, "trainer", ns, a.gate.sources, f.header.source)
                return None
            if verdict == RESTART:
                a.buffer.reset()  # a sequence never spans two streams
            seq = a.buffer.add(f.f1, f.f2, f.f3)
            if seq is None:
                return None
            a.sequences.append(seq)
            now = time.monotonic()
            if not a.fitting and now - a.last_fit >= settings.trainer.refit_interval_s:
                a.fitting, a.last_fit = True, now
                fitter.submit(fit_job, a, list(a.sequences), next_version(a))
            update_stats()
            return None

        for arm in arms:
            node.subscribe(keys.features(ns, arm), Features, lambda f, arm=arm: on_features(arm, f))
            node.queryable(keys.model(ns, arm), serve_current(arm))
        update_stats()
        try:
            node.spin(duration_s)
        finally:
            fitter.shutdown(wait=False, cancel_futures=True)
