"""TLS between hosts and access control at the router, with the shipped configs
(deploy/secure/): only msf-arbiter's identity may publish the scale, only bridge's may
write the robot's set_scale; an unauthorised publisher's scale never reaches the
bridge. Certificates are made in the test by deploy/secure/make-certs.sh."""

from __future__ import annotations

import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from sims import keys
from sims.codec import decode, encode
from sims.messages import Header, Scale, Stats
from tests.conftest import REPO, free_port

pytestmark = [
    pytest.mark.integration,
    pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl not installed (.ci/run installs it)"),
]

SECURE = REPO / "deploy" / "secure"
IDS = ["bridge", "msf-arbiter", "feature-extractor", "monitor", "dvrk-console", "intruder"]
SET_SCALE = "0/console/teleop/set_scale/std_msgs::msg::dds_::Float64_/RIHS01_deadbeef"


@pytest.fixture
def lab(tmp_path):
    certs = tmp_path / "certs"
    subprocess.run(["bash", str(SECURE / "make-certs.sh"), str(certs), "127.0.0.1", *IDS], check=True,
                   capture_output=True)
    port = free_port()
    router = (SECURE / "router.json5").read_text()
    router = router.replace("/etc/sims/certs", str(certs)).replace("tls/0.0.0.0:7457", f"tls/127.0.0.1:{port}")
    (tmp_path / "router.json5").write_text(router)
    client = (SECURE / "client.json5").read_text().replace("/etc/sims/certs", str(certs))
    for ident in IDS:
        text = client.replace("IDENTITY", ident).replace("tls/ROUTER:7457", f"tls/127.0.0.1:{port}")
        (tmp_path / f"{ident}.json5").write_text(text)
    return tmp_path


def session(lab: Path, ident: str) -> zenoh.Session:
    return zenoh.open(zenoh.Config.from_file(str(lab / f"{ident}.json5")))


def test_only_the_arbiter_reaches_the_bridge_and_only_the_bridge_reaches_the_robot(lab) -> None:
    ns = "secure"
    procs = [subprocess.Popen([sys.executable, "-m", "sims", "router", "--zenoh-config", str(lab / "router.json5")],
                              stderr=subprocess.PIPE)]
    sessions: list[zenoh.Session] = []
    try:
        time.sleep(1.0)
        procs.append(subprocess.Popen([sys.executable, "-m", "sims", "run", "bridge", "--source", "sim",
                                       "--zenoh-config", str(lab / "bridge.json5"), "--namespace", ns]))
        monitor = session(lab, "monitor")
        sessions.append(monitor)
        bridge_stats: list[Stats] = []
        seen_scales: list[bytes] = []
        monitor.declare_subscriber(keys.stats(ns, "bridge", "**"), lambda s: bridge_stats.append(decode(s.payload.to_bytes(), Stats)))
        monitor.declare_subscriber(keys.msf(ns), lambda s: seen_scales.append(s.payload.to_bytes()))
        console = session(lab, "dvrk-console")
        sessions.append(console)
        robot_got: list[bytes] = []
        console.declare_subscriber("0/console/teleop/set_scale/**", lambda s: robot_got.append(s.payload.to_bytes()))

        end = time.monotonic() + 20
        while not bridge_stats and time.monotonic() < end:
            time.sleep(0.1)
        assert bridge_stats, "the bridge reached the router over TLS"

        def publish_scale(ident: str, msf: float, seconds: float = 1.5) -> None:
            s = session(lab, ident)
            sessions.append(s)
            pub = s.declare_publisher(keys.msf(ns))
            time.sleep(0.3)
            for seq in range(int(seconds * 60)):
                pub.put(encode(Scale(header=Header(seq=seq, stamp_ns=time.time_ns()), msf=msf, msf_left=msf, msf_right=msf)))
                time.sleep(1 / 60)
            time.sleep(1.2)  # the bridge's next stats

        # a known identity that is not the arbiter, and an unknown one: denied
        publish_scale("feature-extractor", 0.4)
        publish_scale("intruder", 0.4)
        assert not seen_scales, "nobody but the arbiter may publish the scale"
        last = bridge_stats[-1].extra
        assert last["msf"] == pytest.approx(0.2) and last["msf_stale"] == 1, last

        # the arbiter's identity: allowed, and the bridge applies it
        publish_scale("msf-arbiter", 0.35)
        assert seen_scales
        assert bridge_stats[-1].extra["msf"] == pytest.approx(0.35), bridge_stats[-1].extra

        # the robot's set_scale: only the bridge identity may write it
        for ident, value in (("feature-extractor", b"bad"), ("intruder", b"bad"), ("bridge", b"ok")):
            s = session(lab, ident)
            sessions.append(s)
            time.sleep(0.3)
            s.put(SET_SCALE, value)
        time.sleep(0.5)
        assert robot_got == [b"ok"]
    finally:
        for s in sessions:
            s.close()
        for p in reversed(procs):
            p.terminate()
            p.wait(timeout=10)
