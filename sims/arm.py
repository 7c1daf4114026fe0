"""One arm in one process: its feature extractor and its estimator(s) composed on one
Zenoh session (``sims run arm --arm left``; ``sims up --fuse-arms`` runs one per arm).

One hop fewer per arm, nothing else changed. Each service is still itself on the bus:
its own node, liveliness token (``sims/{ns}/alive/feature-extractor/left-...``,
``.../intent-estimator/left-fcm-...``), stats, counters, timers and model hot swap;
the extractor still publishes ``sims/{ns}/features/{arm}`` and each estimator
``sims/{ns}/intent/{arm}/{impl}``, so monitors, the trainer and the recorder see what
they see of separate processes. An estimator still takes its features from the bus
and decodes and validates them as it does in a process of its own; only the hop is
local: Zenoh delivers a put to a subscriber of the same session within the put, on
the publishing thread (no socket, no other process to wake). Estimators stay plugins
of the ``sims.estimators`` registry (``--impl``, repeatable).

What differs: a features payload from another process on the arm's key reaches the
estimators too, as it would separate processes (the arbiter's seq and source rule
refuses a second source at the intents). The secure profile refuses the composition
(one session shows one identity), as it refuses ``sims up --in-process``.
"""

from __future__ import annotations

from sims.config import Settings
from sims.runtime import Composition
from sims.secure import refuse_composition
from sims.topology import BY_NAME, Instance, instances


def parts(settings: Settings, arm: str, impls: list[str] | None = None) -> list[Instance]:
    """The arm's services as the topology declares them (the extractor, then each
    estimator): exactly the instances ``sims up`` starts for this arm without the fusion."""
    composes = set(BY_NAME["arm"].composes)
    return [i for i in instances(settings, impls, source="none")
            if i.spec.name in composes and i.kwargs.get("arm") == arm]


def services(settings: Settings, arm: str, impls: list[str] | None = None) -> list:
    """(name, main, kwargs) for a Composition, the estimators first (so that the
    extractor's first features find them)."""
    return [(i.name, i.spec.load(), i.kwargs) for i in reversed(parts(settings, arm, impls))]


def main(settings: Settings, arm: str, impls: list[str] | None = None, duration_s: float | None = None,
         composition: Composition | None = None) -> None:
    if composition is not None:  # already in one process (sims up --in-process): on its session, its stop
        composition.run(services(settings, arm, impls), duration_s)
        return
    refuse_composition(settings.zenoh.secure)
    with Composition(settings) as comp:
        comp.run(services(settings, arm, impls), duration_s)
