"""Three hosts, in network namespaces joined by veth pairs: the router, the bridge
(simulated dVRK) and the other services, each with its own address. Only loopback
and these namespaces' addresses are used."""

from __future__ import annotations

import json
import os
import secrets
import shutil
import subprocess
import sys
import time

import pytest

from sims.runtime import stop_processes
from tests.conftest import pipeline

pytestmark = pytest.mark.integration

OBSERVE = """
import json, sys, time
from sims import keys
from sims.config import load_settings
from sims.messages import Scale, Stats
from sims.runtime import Node
s = load_settings(namespace=sys.argv[1], zenoh={"mode": "client", "connect": [sys.argv[2]]})
scales, services = [], set()
with Node(s, "observer", "multihost") as node:
    node.subscribe(keys.msf(node.ns), Scale, scales.append)
    node.subscribe(keys.stats_all(node.ns), Stats, lambda st: services.add(st.service))
    end = time.time() + float(sys.argv[3])
    while time.time() < end and not (len(scales) > 120 and len(services) >= 4):
        node.serve_until(time.time_ns() + 1e8)
print(json.dumps({"scales": len(scales), "services": sorted(services),
                  "msf": [x.msf for x in scales], "latency_ms": [(time.time_ns() - x.header.stamp_ns) / 1e6 for x in scales[-20:]]}))
"""


def sh(*argv: str) -> None:
    subprocess.run(argv, check=True, capture_output=True)


def can_netns() -> bool:
    if os.geteuid() != 0 or shutil.which("ip") is None:
        return False
    name = f"simsprobe{secrets.token_hex(3)}"
    try:
        sh("ip", "netns", "add", name)
    except (subprocess.CalledProcessError, OSError):
        return False
    sh("ip", "netns", "del", name)
    return True


@pytest.fixture
def hosts():
    if not can_netns():
        pytest.skip("needs root and `ip netns` (network namespaces) to build the test hosts")
    tag = secrets.token_hex(2)
    names = {h: f"sims-{h}-{tag}" for h in ("router", "bridge", "services")}
    links = {"bridge": ("10.211.1.1", "10.211.1.2"), "services": ("10.211.2.1", "10.211.2.2")}
    try:
        for ns in names.values():
            sh("ip", "netns", "add", ns)
            sh("ip", "-n", ns, "link", "set", "lo", "up")
        for host, (router_ip, host_ip) in links.items():
            a, b = f"sr{host[0]}{tag}", f"sh{host[0]}{tag}"
            sh("ip", "link", "add", a, "type", "veth", "peer", "name", b)
            sh("ip", "link", "set", a, "netns", names["router"])
            sh("ip", "link", "set", b, "netns", names[host])
            sh("ip", "-n", names["router"], "addr", "add", f"{router_ip}/24", "dev", a)
            sh("ip", "-n", names[host], "addr", "add", f"{host_ip}/24", "dev", b)
            sh("ip", "-n", names["router"], "link", "set", a, "up")
            sh("ip", "-n", names[host], "link", "set", b, "up")
        yield names, links
    finally:
        for ns in names.values():
            subprocess.run(["ip", "netns", "pids", ns], capture_output=True)
            pids = subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True).stdout.split()
            for pid in pids:
                subprocess.run(["kill", "-9", pid], capture_output=True)
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def test_pipeline_across_three_hosts(hosts) -> None:
    names, links = hosts
    ns = f"mh{secrets.token_hex(3)}"
    py = [sys.executable, "-m", "sims"]
    r_bridge, r_services = links["bridge"][0], links["services"][0]
    procs = []

    def on(host: str, *argv: str) -> subprocess.Popen:
        p = subprocess.Popen(["ip", "netns", "exec", names[host], *argv], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
        procs.append(p)
        return p

    try:
        on("router", *py, "router", "--listen", f"tcp/{r_bridge}:7457", "--listen", f"tcp/{r_services}:7457",
           "--namespace", ns)
        time.sleep(1.0)
        client_s = ["--mode", "client", "--connect", f"tcp/{r_services}:7457", "--namespace", ns]
        for argv in pipeline():  # every service but the bridge, from sims/topology.py
            on("services", *py, *argv, *client_s)
        on("bridge", *py, "run", "bridge", "--source", "sim", "--mode", "client",
           "--connect", f"tcp/{r_bridge}:7457", "--namespace", ns)
        obs = on("services", sys.executable, "-c", OBSERVE, ns, f"tcp/{r_services}:7457", "40")
        out, err = obs.communicate(timeout=90)
        assert obs.returncode == 0, err
        result = json.loads(out.strip().splitlines()[-1])
        assert result["scales"] > 120, result
        assert {"bridge", "feature-extractor", "intent-estimator", "msf-arbiter"} <= set(result["services"])
        assert all(0.2 <= m <= 0.4 for m in result["msf"])
        # the services host cannot reach the bridge host directly: everything went through the router
        if shutil.which("ping"):
            ping = subprocess.run(["ip", "netns", "exec", names["services"], "ping", "-c", "1", "-W", "1",
                                   links["bridge"][1]], capture_output=True)
            assert ping.returncode != 0
    finally:
        stop_processes(procs)
