"""The deployment files: docker-compose.yml, the Dockerfile's entry point, the router
and service configs. No Docker engine runs here, so the compose file is validated by
docker-compose itself and every command in it is parsed by the real CLI."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest
import zenoh
from ruamel.yaml import YAML

from sims.cli import build_parser, settings_from_args
from sims.config import load_settings
from sims.topology import instances

REPO = Path(__file__).resolve().parent.parent


@pytest.mark.skipif(shutil.which("docker-compose") is None, reason="docker-compose not installed (.ci/run installs it)")
def test_compose_file_is_valid():
    r = subprocess.run(["docker-compose", "-f", str(REPO / "docker-compose.yml"), "config", "-q"],
                       capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 0, r.stderr


def compose() -> dict:
    return YAML(typ="safe").load((REPO / "docker-compose.yml").read_text())


def test_every_service_command_is_a_valid_sims_command():
    services = compose()["services"]
    assert services["router"]["image"].startswith("eclipse/zenoh:")
    sims = {name: svc for name, svc in services.items() if name != "router"}
    assert {"bridge", "msf-arbiter", "trainer"} <= set(sims)
    assert {n for n in sims if n.startswith("intent-estimator")} == {"intent-estimator-left", "intent-estimator-right"}
    for name, svc in sims.items():
        assert svc["restart"] == "unless-stopped", name
        argv = [a.replace("${SIMS_SOURCE:-sim}", "sim") for a in svc["command"]]
        args = build_parser().parse_args(argv)
        assert args.command == "run"
        health = svc["healthcheck"]["test"]
        assert health[:3] == ["CMD", "sims", "health"], name
        hargs = build_parser().parse_args(health[2:])
        assert hargs.service == args.service and hargs.mine
        assert any(v.endswith(":/etc/sims/sims.toml:ro") for v in svc["volumes"]), name


def test_compose_runs_exactly_the_declared_topology():
    """One container per instance of sims/topology.py, each running that instance's
    `sims run` command and checked by that service's health: a service added to the
    table and not to docker-compose.yml (or the other way round) fails here."""
    services = {n: svc for n, svc in compose()["services"].items() if n != "router"}
    settings = load_settings(REPO / "deploy" / "sims.toml")
    expected = sorted(["run", *i.argv(), "--config", "/etc/sims/sims.toml"]
                      for i in instances(settings, source="sim", trainer=True))
    commands = {name: [a.replace("${SIMS_SOURCE:-sim}", "sim") for a in svc["command"]]
                for name, svc in services.items()}
    assert sorted(commands.values()) == expected
    for name, argv in commands.items():
        service = argv[1]
        assert name.startswith(service), name
        assert services[name]["healthcheck"]["test"][2:5] == ["health", service, "--mine"], name


def test_mounted_settings_and_router_config_load():
    s = load_settings(REPO / "deploy" / "sims.toml")
    assert s.zenoh.mode == "client" and s.zenoh.connect == ["tcp/router:7457"]
    zenoh.Config.from_file(str(REPO / "deploy" / "router.json5"))
    args = build_parser().parse_args(["run", "msf-arbiter", "--config", str(REPO / "deploy" / "sims.toml")])
    assert settings_from_args(args).zenoh.mode == "client"


def test_dockerfile_installs_from_the_lock_file():
    text = (REPO / "Dockerfile").read_text()
    assert "--require-hashes -r requirements.lock" in text
    assert 'ENTRYPOINT ["sims"]' in text
