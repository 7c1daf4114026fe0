"""The secure profile: every service a TLS client of the lab's router, under its own identity.

One switch: ``--secure CERTS`` on any command that opens a Zenoh session (``sims up``,
``sims run``, ``sims health``, ...), or the setting ``zenoh.secure`` (``SIMS_ZENOH__SECURE``,
``[zenoh] secure`` in a settings file). CERTS is the directory deploy/secure/make-certs.sh
makes: ``ca.pem`` (the lab CA) and ``NAME.pem`` / ``NAME-key.pem`` per identity. A
session shows its identity's certificate; the router (deploy/secure/router.json5) reads
the identity from the certificate's common name and its access control decides what
that identity may write. The trust table in docs/deploy.md says who may write what, and
tests/test_secure.py proves each of its lines over real TLS sessions.

Which identity a process shows: a pipeline service its own name (``msf-arbiter``, ...);
every other command (``sims top``, ``topics``, ``record``, ``health``, ``ctl``) is
``monitor``, which may read everything and write nothing but the arbiter's control
queries.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING

from sims.errors import ConfigError
from sims.topology import NAMES

if TYPE_CHECKING:
    import zenoh

# the pipeline's services: each is an identity of its own in the router's access control
SERVICES = tuple(sorted(NAMES))
MONITOR = "monitor"


def identity(service: str | None) -> str:
    """The identity a process running ``service`` shows the router."""
    return service if service in SERVICES else MONITOR


def certificate(certs: Path, ident: str) -> tuple[Path, Path]:
    """``ident``'s certificate and key in ``certs``; a one-line error when either is missing."""
    cert, key = certs / f"{ident}.pem", certs / f"{ident}-key.pem"
    missing = [p.name for p in (cert, key) if not p.is_file()]
    if missing:
        raise ConfigError(
            f"setting 'zenoh.secure': no certificate for identity '{ident}' in {certs} (missing "
            f"{', '.join(missing)}; make it with deploy/secure/make-certs.sh {certs} ROUTER_HOST {ident})"
        )
    return cert, key


def check(certs: Path, services: Iterable[str]) -> None:
    """Every identity that ``services`` will show has its certificate (``sims up``
    checks before it starts anything, rather than each child failing on its own)."""
    for ident in dict.fromkeys(identity(s) for s in services):
        certificate(certs, ident)


def refuse_composition(secure: Path | None) -> None:
    """Services composed in one process share one session, hence one identity."""
    if secure is not None:
        raise ConfigError("setting 'zenoh.secure': each service shows its own identity, and services composed in "
                          "one process share one session; run them as processes (sims up, not --in-process)")


def apply_tls(conf: zenoh.Config, certs: Path, service: str | None) -> None:
    """Mutual TLS with ``service``'s identity; the router's name is checked against its
    certificate (the host given to make-certs.sh)."""
    cert, key = certificate(certs, identity(service))
    tls = {
        "root_ca_certificate": str(certs / "ca.pem"),
        "connect_certificate": str(cert),
        "connect_private_key": str(key),
        "enable_mtls": True,
        "verify_name_on_connect": True,
    }
    for name, value in tls.items():
        conf.insert_json5(f"transport/link/tls/{name}", json.dumps(value))
