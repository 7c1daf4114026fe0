"""``sims health SERVICE``: exit 0 when a live instance of the service is on the bus.

Liveliness, not a port probe: a container is healthy when its service's token is
declared, i.e. its session is open and reaches the router. ``--mine`` narrows to
instances on this host (the instance names start with the host name).

Whose token it is: on the default profile, anyone's (any process on the bus can declare
``sims/{ns}/alive/msf-arbiter/x``). On the secure profile the router accepts a service's
token only from that service's identity (deploy/secure/router.json5), so a token another
identity declares never reaches this probe. The probe declares no token of its own: it
is not a service, and on the secure profile it shows the ``monitor`` identity.
"""

from __future__ import annotations

import math
import os
import sys

import zenoh

from sims import keys
from sims.config import Settings
from sims.errors import ConfigError
from sims.runtime import zenoh_config


def main(settings: Settings, service: str, mine: bool = False, timeout_s: float = 2.0) -> int:
    if not (math.isfinite(timeout_s) and timeout_s > 0):
        raise ConfigError(f"--timeout must be a positive number of seconds (got {timeout_s})")
    host = os.uname().nodename
    zenoh.try_init_log_from_env()
    conf = zenoh_config(settings)
    # a client waits for its router for good; a probe waits as long as it was told
    conf.insert_json5("connect/timeout_ms", str(max(1, round(timeout_s * 1000))))
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        print(f"{service}: not alive: the bus is not reachable ({str(exc).split(' at ')[0]})", file=sys.stderr)
        return 1
    found = []
    with session:
        for reply in session.liveliness().get(keys.alive(settings.namespace, service, "*"), timeout=timeout_s):
            if reply.ok is None:
                continue
            instance = str(reply.ok.key_expr).rsplit("/", 1)[-1]
            if not mine or host in instance:
                found.append(instance)
    if found:
        print(f"{service}: alive ({', '.join(sorted(found))})")
        return 0
    print(f"{service}: not alive in namespace {settings.namespace!r}", file=sys.stderr)
    return 1
