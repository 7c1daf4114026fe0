"""What a pipeline service is: a small class with the state it owns, typed handlers
and its counters; :func:`serve` puts it on a :class:`~sims.runtime.Node`.

A service:

- holds its pure core (a ``FeatureExtractor``, an ``IntentEstimator``, an
  ``MsfArbiter``, ...) and whatever it needs between two messages, as attributes;
- has one handler per input, typed by the message it takes:
  ``def on_features(self, f: Features, rx_ns: int) -> Intent | None``, where ``rx_ns``
  is when the sample arrived (wall clock, stamped on the bus's thread) and what it
  returns is published on the handler's output key;
- counts what it drops in ``self.dropped`` (reason -> count; the Node counts its own
  decode and queue drops in the same counter) and says what else it wants in its
  stats in :meth:`report`;
- declares its handlers, timers and queryables in :meth:`wire`, which gets the open
  Node (for the namespace, publishing outside a handler and queries).

A service touches no Zenoh API (only the Node and sims/bus.py's Query and Reply), so
it runs the same on the Zenoh bus and on the in-memory one of the unit tests.
"""

from __future__ import annotations

from collections import Counter
from typing import Any, ClassVar

from sims.bus import Bus
from sims.config import Settings
from sims.runtime import Composition, Node, instance_name


class Service:
    name: ClassVar[str] = ""  # as in the topology: liveliness, stats, `sims run NAME`
    inline: ClassVar[bool] = True  # every action is a handler, timer or call_soon (see sims/runtime.py)

    def __init__(self) -> None:
        self.dropped: Counter[str] = Counter()

    @property
    def instance(self) -> str:
        """The instance's suffix (its arm, arm and impl, ...): names it on the bus."""
        return ""

    def wire(self, node: Node) -> None:
        raise NotImplementedError

    def report(self) -> dict[str, Any]:
        """Extra stats, once a stats period (not per sample)."""
        return {}

    def close(self) -> None:
        """Release what the service started (threads, pools); after the node closed."""


def node_for(service: Service, settings: Settings, composition: Composition | None = None,
             bus: Bus | None = None) -> Node:
    """The (unopened) Node a service runs on; :func:`attach` it once open."""
    return Node(settings, service.name, instance_name(service.instance or None), composition,
                inline=service.inline, bus=bus)


def attach(service: Service, node: Node) -> None:
    """Wire an open node to ``service``: its counters become the node's, its handlers
    and timers are declared, its report goes into each stats message."""
    service.dropped.update(node.dropped)
    node.dropped = service.dropped
    service.wire(node)
    node.before_stats(lambda: node.extra.update(service.report()))
    node.extra.update(service.report())


def serve(service: Service, settings: Settings, duration_s: float | None = None,
          composition: Composition | None = None, bus: Bus | None = None) -> None:
    """Run ``service`` until SIGINT/SIGTERM (or ``duration_s``)."""
    try:
        with node_for(service, settings, composition, bus) as node:
            attach(service, node)
            node.spin(duration_s)
    finally:
        service.close()
