"""A study trial's MSF from the live services over Zenoh (``sims study --live``).

For each trial the real services (both arms' feature extractors and intent estimators
and the MSF arbiter, as ``sims up --in-process --no-trainer --source none`` runs them)
are composed in this process on a namespace of their own and stepped in lockstep: the
trial puts a frame on the kinematics key and waits for the scale of that frame's seq,
whose MSF drives the next sample. The frames go through everything a robot's frames go
through (encoding, Zenoh, decoding and validation, each service's handler).

Before the first frame the arbiter has had no intent: it holds the fail-safe, and the
trial starts once the MSF has come down to ``msf_min`` (the default ``msf_init`` is
``msf_min``, so by default this costs nothing). From there, in lockstep, timing cannot
change what the services compute, and a live trial is sample for sample the pure one
started at ``msf_min`` (tested).
"""

from __future__ import annotations

import tempfile
import threading
import time
import uuid
from pathlib import Path

import zenoh

from sims import keys
from sims.codec import decode, encode
from sims.config import Settings, load_settings
from sims.errors import DecodeError, ServicesError
from sims.messages import ARMS, FcmModel, KinematicsFrame, Scale
from sims.runtime import Composition
from sims.supervisor import in_process_services


class LiveServices:
    """The services for one trial; ``step(frame)`` returns the MSF that frame led to."""

    def __init__(self, settings: Settings, model: FcmModel | None = None, timeout_s: float = 10.0) -> None:
        self._tmp = tempfile.TemporaryDirectory(prefix="sims-study-")
        overrides: dict = {"namespace": f"{settings.namespace}-study-{uuid.uuid4().hex[:8]}"}
        if model is not None:  # the participant's calibrated model, as a model file
            path = Path(self._tmp.name) / "model.json"
            path.write_text(model.model_dump_json())
            overrides["model_file"] = path
        self.settings = load_settings(**{**settings.model_dump(), **overrides})
        self.timeout_s = timeout_s
        self.msf = self.settings.msf_min
        self._scales: dict[int, float] = {}
        self._settled = False  # a fail-safe scale at msf_min has arrived
        self._cv = threading.Condition()
        self._comp: Composition | None = None
        self._thread: threading.Thread | None = None
        self._errors: list[BaseException] = []

    def __enter__(self) -> LiveServices:
        s, ns = self.settings, self.settings.namespace
        try:
            # not frozen: the study goes on after the trial, its garbage must stay collectable
            self._comp = comp = Composition(s, freeze=False).__enter__()
            session = comp.session
            assert session is not None
            self._sub = session.declare_subscriber(keys.msf(ns),
                                                   zenoh.handlers.Callback(self._on_scale, indirect=False))
            self._pub = session.declare_publisher(keys.kinematics(ns), express=True)
            services = in_process_services(s, source="none", trainer=False)

            def run() -> None:
                try:
                    comp.run(services)
                except BaseException as exc:  # noqa: BLE001 - reported by step or the wait below
                    self._errors.append(exc)
                with self._cv:
                    self._cv.notify_all()

            self._thread = threading.Thread(target=run, name="study-live", daemon=True)
            self._thread.start()
            self._wait_ready(session, ns)
        except BaseException:
            self.__exit__()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        if self._comp is not None:
            self._comp.stop.set()
            if self._thread is not None:
                self._thread.join(timeout=10)
            self._comp.__exit__()
            self._comp = None
        self._tmp.cleanup()

    def _on_scale(self, sample: zenoh.Sample) -> None:  # on Zenoh's thread
        try:
            scale = decode(sample.payload.to_bytes(), Scale)
        except DecodeError:
            return
        with self._cv:
            if scale.failsafe:
                self._settled = self._settled or scale.msf <= self.settings.msf_min
            else:
                self._scales[scale.header.seq] = scale.msf
            self._cv.notify_all()

    def _wait_ready(self, session: zenoh.Session, ns: str) -> None:
        """Every subscription on the way declared, and the arbiter settled at msf_min."""
        impl = self.settings.arbiter_estimator
        probed = [keys.kinematics(ns), *(keys.features(ns, a) for a in ARMS), *(keys.intent(ns, a, impl) for a in ARMS)]
        probes = [session.declare_publisher(k) for k in probed]
        deadline = time.monotonic() + self.timeout_s
        try:
            # zenoh's stub types matching_status as bool; it is a MatchingStatus
            while not all(p.matching_status.matching for p in probes):  # type: ignore[attr-defined]
                self._check(deadline, "the services did not subscribe")
                time.sleep(0.01)
        finally:
            for p in probes:
                p.undeclare()
        with self._cv:
            while not self._settled:
                self._check(deadline, "the arbiter published no fail-safe scale")
                self._cv.wait(0.05)

    def _check(self, deadline: float, what: str) -> None:
        if self._errors:
            raise ServicesError(f"live services stopped: {self._errors[0]}")
        if time.monotonic() > deadline:
            raise ServicesError(f"live services: {what} within {self.timeout_s:g} s")

    def step(self, frame: KinematicsFrame) -> float:
        seq = frame.header.seq
        deadline = time.monotonic() + self.timeout_s
        self._pub.put(encode(frame))
        with self._cv:
            while seq not in self._scales:
                self._check(deadline, f"no scale for frame {seq}")
                self._cv.wait(0.05)
            self.msf = self._scales.pop(seq)
            for old in [k for k in self._scales if k < seq]:
                del self._scales[old]
        return self.msf
