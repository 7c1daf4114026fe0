"""``sims router``: a Zenoh router from Python, for machines without zenohd.

It takes the same zenoh config file as zenohd (``--zenoh-config``: listen endpoints,
TLS, access control), flags on top. Without ``--listen`` it listens on
``tcp/127.0.0.1:7457`` only: a router never opens a port to the network by accident;
give ``--listen tcp/0.0.0.0:7457`` (or the host's address) to serve other machines.
"""

from __future__ import annotations

import sys

from sims.config import Settings
from sims.runtime import Node, instance_name


def main(settings: Settings, duration_s: float | None = None) -> int:
    z = settings.zenoh.model_dump(exclude_unset=True)
    settings = settings.model_copy(update={"zenoh": type(settings.zenoh)(**{**z, "mode": "router"})})
    with Node(settings, "router", instance_name()) as node:
        assert node.session is not None  # a Node's session is open inside its with
        print(f"sims router {node.session.info.zid()} up", file=sys.stderr, flush=True)
        node.spin(duration_s)
    return 0
