"""The declared topology (sims/topology.py) is what every launcher runs."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from sims import secure, topology
from sims.bridge_dvrk.service import SOURCES as BRIDGE_SOURCES
from sims.cli import build_parser
from sims.config import load_settings
from sims.supervisor import in_process_services, service_commands


def test_every_declared_service_is_a_sims_run_command_with_its_flags() -> None:
    parser = build_parser()
    for spec in topology.SERVICES:
        for inst in topology.instances(load_settings(), impls=["speed"], trainer=True):
            if inst.spec is spec:
                args = parser.parse_args(["run", *inst.argv()])
                assert args.service == spec.name
                assert {a.dest: getattr(args, a.dest) for a in spec.args if a.dest in inst.kwargs} == inst.kwargs


def test_sims_up_runs_each_instance_once_processes_and_in_process_alike() -> None:
    s = load_settings()
    cmds = service_commands(s, ["speed", "fcm"], source="replay", input_path=Path("run.mcap"), trainer=True)
    assert list(cmds) == ["bridge", "feature-extractor-left", "feature-extractor-right",
                          "intent-estimator-left-fcm", "intent-estimator-left-speed",
                          "intent-estimator-right-fcm", "intent-estimator-right-speed", "msf-arbiter", "trainer"]
    assert cmds["bridge"] == ["bridge", "--source", "replay", "--input", "run.mcap"]
    composed = in_process_services(s, ["speed"], source="none", trainer=False)
    assert [name for name, _, _ in composed][::-1] == list(service_commands(s, ["speed"], source="none"))
    assert all(callable(main) for _, main, _ in composed)


def test_adding_a_service_is_one_entry(monkeypatch: pytest.MonkeyPatch) -> None:
    arm = topology.Arg("--arm", "arm", {"required": True, "choices": topology.ARM_CHOICES})
    extra = topology.ServiceSpec("watcher", "sims.recorder:main", "a test entry", (arm,), per="arm")
    monkeypatch.setattr(topology, "SERVICES", (*topology.SERVICES, extra))
    cmds = service_commands(load_settings(), source="none")
    assert cmds["watcher-left"] == ["watcher", "--arm", "left"] and cmds["watcher-right"] == ["watcher", "--arm", "right"]
    args = build_parser().parse_args(["run", "watcher", "--arm", "right"])  # and `sims run` knows it
    assert args.service == "watcher" and args.arm == "right"


def test_the_bridges_sources_and_the_secure_identities_are_the_tables() -> None:
    assert tuple(BRIDGE_SOURCES) == topology.SOURCES
    assert set(secure.SERVICES) == set(topology.NAMES)


def test_no_service_imports_another_and_nothing_imports_a_services_adapter() -> None:
    """Services depend on the core (sims/), never on each other; the tools on top use the
    services' pure cores, never their adapters (service.py)."""
    repo = Path(__file__).resolve().parent.parent

    def imports(path: Path) -> set[str]:
        tree = ast.parse(path.read_text())
        out = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
        return out | {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}

    for folder in (repo / "services").iterdir():
        if not folder.is_dir() or folder.name.startswith("_"):
            continue
        for path in folder.glob("*.py"):
            others = {m for m in imports(path) if m.startswith("services.") and not m.startswith(f"services.{folder.name}")}
            assert not others, f"{path.relative_to(repo)} imports {sorted(others)}"
    for path in [*(repo / "sims").rglob("*.py"), *(repo / "bridge_dvrk").rglob("*.py")]:
        adapters = {m for m in imports(path) if m.startswith("services.") and m.endswith(".service")}
        assert not adapters, f"{path.relative_to(repo)} imports {sorted(adapters)}"
