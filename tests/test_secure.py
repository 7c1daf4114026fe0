"""The secure profile over real TLS sessions on loopback, with the shipped configs
(deploy/secure/): the router's access control, rule by rule. For each key, every
identity writes and an observer records whose writes got through: the identity the
trust table (docs/deploy.md) names is let through, every other is refused by the router.
Then the switch itself: ``sims up --secure`` runs the pipeline under those rules, and
``sims health`` is not fooled by a token another identity declares. Certificates are
made in the test by deploy/secure/make-certs.sh."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh

from sims import keys
from sims.codec import decode
from sims.messages import Scale
from sims.topology import NAMES
from tests.conftest import REPO, free_port, run_cli

pytestmark = [
    pytest.mark.integration,
    pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl not installed (.ci/run installs it)"),
]

SECURE = REPO / "deploy" / "secure"
SERVICES = sorted(NAMES)  # the declared topology's: a new service needs its identity and rules here
# every identity of the lab CA: the services, the operator's tools, the robot side, and one
# the router does not know
IDS = [*SERVICES, "monitor", "dvrk-console", "intruder"]
NS = "secure"
SETTLE_S = 0.5  # a declaration reaches the router and the other sessions
# the robot's set_scale as rmw_zenoh (domain, type, hash) and zenoh-bridge-ros2dds (bare, or
# under the bridge's namespace) carry it: the console's and each teleop pair's
SET_SCALE_KEYS = [
    "0/console/teleop/set_scale/std_msgs::msg::dds_::Float64_/RIHS01_deadbeef",
    "console/teleop/set_scale",
    "0/MTML_PSM2/set_scale/std_msgs::msg::dds_::Float64_/RIHS01_deadbeef",
    "dvrk1/MTMR_PSM1/set_scale",
]
ROBOT_TOPIC_KEYS = [
    "0/MTML/measured_cp/geometry_msgs::msg::dds_::PoseStamped_/RIHS01_deadbeef",
    "console/clutch",
]


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("certs")
    subprocess.run(["bash", str(SECURE / "make-certs.sh"), str(out), "127.0.0.1", *IDS], check=True,
                   capture_output=True)
    return out


class Lab:
    """The shipped secure router on a free loopback port, and TLS sessions to it made
    from the shipped client template, one per identity."""

    def __init__(self, certs: Path, tmp: Path) -> None:
        self.certs, self.tmp = certs, tmp
        self.port = free_port()
        self.endpoint = f"tls/127.0.0.1:{self.port}"
        router = (SECURE / "router.json5").read_text()
        router = router.replace("/etc/sims/certs", str(certs)).replace("tls/0.0.0.0:7457", self.endpoint)
        (tmp / "router.json5").write_text(router)
        self.template = (SECURE / "client.json5").read_text().replace("/etc/sims/certs", str(certs))
        self.sessions: list[zenoh.Session] = []
        self.held: list[object] = []  # declared entities live as long as the lab (a dropped token is undeclared)
        self._cached: dict[str, zenoh.Session] = {}
        self.procs: list[subprocess.Popen] = []
        self.router = self.start("router", "--zenoh-config", str(tmp / "router.json5"))
        self.observer = self.open("monitor")  # a session apart from monitor's own writes

    @property
    def secure_args(self) -> list[str]:
        return ["--secure", str(self.certs), "--connect", self.endpoint, "--namespace", NS]

    def start(self, *argv: str) -> subprocess.Popen:
        log = open(self.tmp / f"{len(self.procs)}-{argv[0]}.log", "wb")  # noqa: SIM115 - the child's log
        p = subprocess.Popen([sys.executable, "-m", "sims", *argv], stdout=log, stderr=subprocess.STDOUT,
                             env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.procs.append(p)
        return p

    def open(self, ident: str, certs: Path | None = None, timeout_ms: int = 10_000) -> zenoh.Session:
        text = self.template.replace("IDENTITY", ident).replace("tls/ROUTER:7457", self.endpoint)
        if certs is not None:
            text = text.replace(str(self.certs), str(certs))
        path = self.tmp / f"{ident}-{len(self.sessions)}.json5"
        path.write_text(text)
        conf = zenoh.Config.from_file(str(path))
        conf.insert_json5("connect/timeout_ms", str(timeout_ms))  # the router may still be starting
        conf.insert_json5("connect/retry", '{"period_init_ms": 100, "period_max_ms": 200}')
        s = zenoh.open(conf)
        self.sessions.append(s)
        return s

    def hold(self, thing: object) -> object:
        self.held.append(thing)
        return thing

    def session(self, ident: str) -> zenoh.Session:
        if ident not in self._cached:
            self._cached[ident] = self.open(ident)
        return self._cached[ident]

    def close(self) -> None:
        self.held.clear()
        for s in self.sessions:
            s.close()
        for p in reversed(self.procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


@pytest.fixture
def lab(certs, tmp_path) -> Iterator[Lab]:
    lab = Lab(certs, tmp_path)
    try:
        yield lab
    finally:
        lab.close()


def wait_for(cond: Callable[[], bool], timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.05)
    return cond()


def put_by_everyone(lab: Lab, expected: dict[str, set[str]]) -> dict[str, set[str]]:
    """Every identity puts its name on each key of ``expected``; for each key, whose
    names reached the observer (``expected`` says whose the test waits for)."""
    got: dict[str, set[str]] = {key: set() for key in expected}
    subs = [lab.observer.declare_subscriber(key, lambda s, key=key: got[key].add(s.payload.to_bytes().decode()))
            for key in expected]
    for ident in IDS:
        lab.session(ident)
    time.sleep(SETTLE_S)
    for key in expected:
        for ident in IDS:
            lab.session(ident).put(key, ident.encode())
    wait_for(lambda: all(expected[k] <= got[k] for k in expected), 3.0)
    time.sleep(0.3)  # a refused put would have arrived by now
    for sub in subs:
        sub.undeclare()
    return got


def test_only_the_arbiter_writes_the_msf_and_an_unknown_identity_reads_nothing(lab) -> None:
    key = keys.msf(NS)
    heard_by_intruder: list[bytes] = []
    # a session apart from the intruder's own writes (a session hears its own puts)
    lab.hold(lab.open("intruder").declare_subscriber(key, lambda s: heard_by_intruder.append(s.payload.to_bytes())))
    assert put_by_everyone(lab, {key: {"msf-arbiter"}}) == {key: {"msf-arbiter"}}
    assert heard_by_intruder == [], "an identity the router does not know may not even subscribe"


@pytest.mark.parametrize(("key", "writer"), [
    (keys.kinematics(NS), "bridge"),
    (keys.features(NS, "left"), "feature-extractor"),
    (keys.intent(NS, "right", "fcm"), "intent-estimator"),
    (keys.model(NS, "left"), "trainer"),
], ids=["kinematics", "features", "intents", "models"])
def test_only_the_pipelines_own_service_writes_its_output(lab, key, writer) -> None:
    assert put_by_everyone(lab, {key: {writer}}) == {key: {writer}}


def test_only_the_bridge_writes_the_robots_set_scale_and_the_console_its_topics(lab) -> None:
    expected = {**{key: {"bridge"} for key in SET_SCALE_KEYS}, **{key: {"dvrk-console"} for key in ROBOT_TOPIC_KEYS}}
    assert put_by_everyone(lab, expected) == expected


def test_stats_under_a_service_name_only_from_that_service(lab) -> None:
    expected = {keys.stats(NS, service, "x"): {service} for service in SERVICES}
    assert put_by_everyone(lab, expected) == expected


def test_liveliness_tokens_under_a_service_name_only_from_that_service(lab) -> None:
    tokens = [lab.session(ident).liveliness().declare_token(keys.alive(NS, service, ident))
              for ident in IDS for service in SERVICES]
    expected = {(s, s) for s in SERVICES}

    def seen() -> set[tuple[str, str]]:
        replies = lab.observer.liveliness().get(keys.alive_all(NS), timeout=1.0)
        return {tuple(str(r.ok.key_expr).split("/")[-2:]) for r in replies if r.ok is not None}

    wait_for(lambda: expected <= seen(), 5.0)
    time.sleep(0.3)
    assert seen() == expected
    for t in tokens:
        t.undeclare()


def test_rmw_zenoh_graph_tokens_only_from_the_bridge_and_the_robot_side(lab) -> None:
    # the shape of rmw_zenoh's node tokens (docs/dvrk.md); the session-id chunk says who declared it
    graph = "@ros2_lv/0/{}/0/0/NN/%/%/sims_bridge"
    for ident in IDS:
        lab.hold(lab.session(ident).liveliness().declare_token(graph.format(ident)))

    def seen() -> set[str]:
        replies = lab.observer.liveliness().get("@ros2_lv/**", timeout=1.0)
        return {str(r.ok.key_expr).split("/")[2] for r in replies if r.ok is not None}

    wait_for(lambda: {"bridge", "dvrk-console"} <= seen(), 5.0)
    time.sleep(0.3)
    assert seen() == {"bridge", "dvrk-console"}


def answers(lab: Lab, key: str, asker: zenoh.Session) -> set[str]:
    replies = asker.get(key, timeout=1.5)
    return {r.ok.payload.to_bytes().decode() for r in replies if r.ok is not None}


@pytest.mark.parametrize(("key", "server"), [(keys.ctl(NS, "arbiter"), "msf-arbiter"), (keys.model(NS, "left"), "trainer")],
                         ids=["arbiter-control", "trainer-models"])
def test_only_the_arbiter_answers_its_control_key_and_the_trainer_its_models(lab, key, server) -> None:
    for ident in IDS:
        lab.hold(lab.session(ident).declare_queryable(key, lambda q, name=ident: q.reply(q.key_expr, name.encode())))
    time.sleep(SETTLE_S)
    assert answers(lab, key, lab.observer) == {server}


def test_only_monitor_sends_the_arbiters_control_queries(lab) -> None:
    key = keys.ctl(NS, "arbiter")
    asked: list[str] = []

    def on_query(q: zenoh.Query) -> None:
        asked.append(q.payload.to_bytes().decode() if q.payload is not None else "")
        q.reply(q.key_expr, b"ok")

    lab.hold(lab.open("msf-arbiter").declare_queryable(key, on_query))  # apart from the arbiter's asking session
    for ident in IDS:
        lab.session(ident)
    time.sleep(SETTLE_S)
    answered = {ident for ident in IDS
                if any(r.ok is not None for r in lab.session(ident).get(key, payload=ident.encode(), timeout=1.0))}
    assert set(asked) == {"monitor"} and answered == {"monitor"}, asked


def test_a_certificate_of_another_ca_does_not_connect(lab, tmp_path) -> None:
    foreign = tmp_path / "foreign"
    subprocess.run(["bash", str(SECURE / "make-certs.sh"), str(foreign), "127.0.0.1", "msf-arbiter"], check=True,
                   capture_output=True)
    lab.session("msf-arbiter")  # the router is up, and takes this name from the lab CA
    with pytest.raises(zenoh.ZError):
        lab.open("msf-arbiter", certs=foreign, timeout_ms=1500)


def test_health_is_not_fooled_by_a_token_of_another_identity(lab) -> None:
    health = ["health", "msf-arbiter", "--timeout", "1.5", *lab.secure_args]
    for ident in ("feature-extractor", "dvrk-console", "monitor", "intruder"):
        lab.hold(lab.session(ident).liveliness().declare_token(keys.alive(NS, "msf-arbiter", f"fake-{ident}")))
    time.sleep(SETTLE_S)
    r = run_cli(*health, timeout=60)
    assert r.returncode == 1, r.stdout + r.stderr
    lab.hold(lab.session("msf-arbiter").liveliness().declare_token(keys.alive(NS, "msf-arbiter", "real")))
    time.sleep(SETTLE_S)
    r = run_cli(*health, timeout=60)
    assert r.returncode == 0 and "real" in r.stdout and "fake" not in r.stdout, r.stdout + r.stderr


def test_sims_up_secure_runs_the_pipeline_each_service_under_its_identity(lab) -> None:
    scales: list[Scale] = []
    lab.hold(lab.observer.declare_subscriber(keys.msf(NS), lambda s: scales.append(decode(s.payload.to_bytes(), Scale))))
    up = lab.start("up", "--no-trainer", "--source", "sim", *lab.secure_args)
    assert wait_for(lambda: len(scales) >= 30, 60), (lab.tmp / "1-up.log").read_text(errors="replace")
    assert up.poll() is None
    for service in ("msf-arbiter", "bridge"):
        r = run_cli("health", service, *lab.secure_args, timeout=60)
        assert r.returncode == 0, r.stdout + r.stderr
    # the MSF came from the arbiter, through the router that refuses every other writer
    assert all(0.2 <= s.msf <= 0.4 for s in scales)


def test_secure_profile_misconfigured_is_a_one_line_error(certs, tmp_path) -> None:
    partial = tmp_path / "partial"
    partial.mkdir()
    for name in ("ca.pem", "msf-arbiter.pem", "msf-arbiter-key.pem"):
        shutil.copy(certs / name, partial / name)
    cases = [
        (["up", "--secure", str(partial)], "no certificate for identity 'bridge'"),
        (["up", "--secure", str(certs), "--in-process"], "--in-process"),
        (["run", "msf-arbiter", "--secure", str(certs), "--connect", "tcp/127.0.0.1:7457"], "TLS only"),
        (["run", "msf-arbiter", "--secure", str(tmp_path / "none")], "no ca.pem"),
        (["run", "msf-arbiter", "--secure", str(certs), "--mode", "peer"], "client of the router"),
        (["router", "--secure", str(certs)], "deploy/secure/router.json5"),
    ]
    for argv, needle in cases:
        r = run_cli(*argv, timeout=60)
        assert r.returncode == 2 and "Traceback" not in r.stderr, (argv, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and needle in lines[0], (argv, r.stderr)


def test_the_default_profile_trusts_anyone_on_the_bus(bus) -> None:
    """For contrast, what docs/deploy.md says of the default profile: any session that
    reaches the bus writes the MSF and fools ``sims health``."""
    from sims.runtime import zenoh_config

    got: list[bytes] = []
    with zenoh.open(zenoh_config(bus.settings())) as stranger, zenoh.open(zenoh_config(bus.settings())) as listener:
        held = [listener.declare_subscriber(keys.msf(bus.namespace), lambda s: got.append(s.payload.to_bytes())),
                stranger.liveliness().declare_token(keys.alive(bus.namespace, "msf-arbiter", "stranger"))]
        time.sleep(SETTLE_S)
        stranger.put(keys.msf(bus.namespace), b"any scale")
        r = run_cli("health", "msf-arbiter", *bus.args, timeout=60)
        assert wait_for(lambda: got == [b"any scale"], 3.0)
        del held
    assert r.returncode == 0 and "stranger" in r.stdout, r.stdout + r.stderr


def test_health_without_a_router_says_so_within_its_timeout(certs) -> None:
    """A client waits for its router for good; the probe only as long as --timeout."""
    start = time.monotonic()
    r = run_cli("health", "msf-arbiter", "--timeout", "1", "--secure", str(certs),
                "--connect", f"tls/127.0.0.1:{free_port()}", timeout=60)
    assert r.returncode == 1 and time.monotonic() - start < 20, r.stderr
    assert r.stderr.strip().count("\n") == 0 and "not reachable" in r.stderr, r.stderr
