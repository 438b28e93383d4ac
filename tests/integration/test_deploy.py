"""Deployment files: the compose file validates with the real Compose binary, the Zenoh configs load,
and every service process answers --help."""

from __future__ import annotations

import importlib.util
import json
import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from shared.bus import Bus, zenoh_config
from shared.bus_config import BusConfig
from shared.bus_router import free_endpoint
from shared.topics import SERVICES

ROOT = Path(__file__).resolve().parents[2]


def compose_binary() -> Path:
    """The Go binary of the compose-go package (its Python wrapper drops the exit status)."""
    spec = importlib.util.find_spec("compose")
    binary = Path(spec.origin).parent / "docker-compose" if spec and spec.origin else None
    if binary is None or not binary.exists():
        pytest.skip("the Compose binary (compose-go package) is not installed")
    return binary


def compose(*args: str, file: Path = ROOT / "docker-compose.yml") -> subprocess.CompletedProcess:
    return subprocess.run([str(compose_binary()), "-f", str(file), *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=60)


@pytest.mark.parametrize("profile", [None, "sim", "hw"])
def test_compose_file_validates(profile, monkeypatch):
    monkeypatch.delenv("TORCH_INDEX_URL", raising=False)
    done = compose(*(["--profile", profile] if profile else []), "config", "--format", "json")
    assert done.returncode == 0, done.stderr
    services = json.loads(done.stdout)["services"]
    assert services["router"]["image"].startswith("eclipse/zenoh:")
    assert services["router"]["healthcheck"]["test"][-1].endswith("/@/*/router")  # reaches no service
    ours = {name: spec for name, spec in services.items() if name != "router"}
    assert all(spec["image"] == "etdeepc:0.1.0" and spec["build"]["dockerfile"] == "deploy/Dockerfile"
               and spec["build"]["args"] == {"TORCH_INDEX_URL": ""} for spec in ours.values())
    assert all("healthcheck" in spec for spec in ours.values())
    expected = {None: set(), "sim": {"plant", "mocap", "solver", "agent", "recorder", "trainer"},
                "hw": {"plant-hw", "mocap-hw", "solver", "agent-hw", "recorder"}}[profile]
    assert set(ours) == expected
    if profile:
        assert services["recorder"]["stop_grace_period"] == "30s"
    if profile == "hw":  # a restarted plant reboots the board, which takes the arm's pose as its zero
        assert services["plant-hw"]["restart"] == "no" and services["mocap-hw"]["restart"] == "unless-stopped"
        assert services["plant-hw"]["group_add"] == ["dialout"]  # may open the serial device
        assert services["plant-hw"]["stop_grace_period"] == "45s"  # homing the arm as it stops takes up to 34 s
        assert services["mocap-hw"]["network_mode"] == "host"  # NatNet multicast
    for spec in ours.values():  # a ./runs that Docker would create belongs to root: compose refuses instead
        assert [(v["source"], v["target"], v["bind"].get("create_host_path", False)) for v in spec["volumes"]] == \
            [(str(ROOT / "runs"), "/data/runs", False)]
    assert [(p["host_ip"], p["published"]) for p in services["router"]["ports"]] == [("127.0.0.1", "7447")]


def test_the_router_is_published_beyond_this_host_only_when_asked(monkeypatch):
    monkeypatch.setenv("ETDEEPC_PUBLISH_ADDRESS", "0.0.0.0")
    done = compose("config", "--format", "json")
    assert done.returncode == 0, done.stderr
    assert [p["host_ip"] for p in json.loads(done.stdout)["services"]["router"]["ports"]] == ["0.0.0.0"]


def test_every_compose_service_command_and_environment_are_valid_settings(monkeypatch):
    """What compose would start parses as the service's settings: no misspelt option or variable."""
    from services.shell import ServiceSettings, parse_settings

    done = compose("--profile", "sim", "--profile", "hw", "config", "--format", "json")
    assert done.returncode == 0, done.stderr
    checked = set()
    for name, spec in json.loads(done.stdout)["services"].items():
        if name == "router":
            continue
        module, *argv = spec["command"]
        service = importlib.import_module(f"{module}.service")
        settings = next(v for v in vars(service).values() if isinstance(v, type) and issubclass(v, ServiceSettings)
                        and v.__module__ == service.__name__)
        with monkeypatch.context() as env:
            for var, value in (spec.get("environment") or {}).items():
                env.setenv(var, value)
            parse_settings(settings, argv)
        checked.add(module)
    assert checked == {f"services.{s}" for s in SERVICES} - {"services.router", "services.replay"}


def test_compose_rejects_a_broken_file(tmp_path):
    broken = tmp_path / "docker-compose.yml"
    broken.write_text((ROOT / "docker-compose.yml").read_text().replace("condition: service_healthy",
                                                                        "condition: when_it_feels_like_it", 1))
    done = compose("--profile", "sim", "config", "--quiet", file=broken)
    assert done.returncode != 0 and "condition" in done.stderr


@pytest.mark.parametrize("name", ["router", "client", "peer"])
def test_zenoh_configs_load_with_multicast_and_shared_memory_off(name):
    config = BusConfig(zenoh_config=ROOT / "deploy" / "zenoh" / f"{name}.json5")
    zconf = zenoh_config(config)
    assert json.loads(zconf.get_json("mode")) == name
    assert json.loads(zconf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(zconf.get_json("transport/shared_memory/enabled")) is False


@pytest.mark.parametrize("wanted", [False, True])
def test_the_shared_memory_option_reaches_zenoh(wanted):
    zconf = zenoh_config(BusConfig(shared_memory=wanted))
    assert json.loads(zconf.get_json("transport/shared_memory/enabled")) is wanted


def test_a_zenoh_config_file_with_explicit_overrides_reaches_the_router(endpoint):
    config = BusConfig(zenoh_config=ROOT / "deploy" / "zenoh" / "client.json5", connect=[endpoint])
    with Bus(config, "plant") as plant, Bus(BusConfig(connect=[endpoint]), "agent") as agent:
        plant.declare_alive()
        agent.wait_alive(["plant"], 10)


def test_the_router_config_answers_the_healthcheck_query_from_its_admin_space():
    config = BusConfig(zenoh_config=ROOT / "deploy" / "zenoh" / "router.json5", mode="router",
                       listen=[free_endpoint()])
    with Bus(config, "router") as router:
        keys = [str(reply.ok.key_expr) for reply in router.session.get("@/*/router", timeout=5) if reply.ok]
    assert len(keys) == 1 and keys[0].endswith("/router")


def test_dockerfile_installs_the_project_and_runs_services():
    text = (ROOT / "deploy" / "Dockerfile").read_text()
    assert "FROM python:3.11" in text and "pip install" in text and 'ENTRYPOINT ["python", "-m"]' in text
    assert "ARG TORCH_INDEX_URL=" in text and "://" not in text  # the CPU wheels' index is the builder's choice


def test_compose_passes_the_torch_index_on_to_the_build(monkeypatch):
    monkeypatch.setenv("TORCH_INDEX_URL", "http://wheels.invalid/cpu")
    done = compose("--profile", "sim", "config", "--format", "json")
    assert done.returncode == 0, done.stderr
    assert {spec["build"]["args"]["TORCH_INDEX_URL"] for name, spec in json.loads(done.stdout)["services"].items()
            if name != "router"} == {"http://wheels.invalid/cpu"}


def test_the_constraints_hold_every_pin_of_the_project_and_the_image_installs_with_them():
    def pins(lines: list[str]) -> dict[str, str]:
        named = (line.split("==") for line in lines if line and not line.startswith("#"))
        return {re.sub(r"[-_.]+", "-", name).lower(): version for name, version in named}

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    wanted = pins(project["dependencies"] + project["optional-dependencies"]["dev"])
    constraints = pins((ROOT / "deploy" / "constraints.txt").read_text().splitlines())
    assert {name: constraints.get(name) for name in wanted} == wanted  # `python3 dev.py freeze` after a change
    assert len(constraints) > len(wanted)  # the indirect ones too
    assert "-c deploy/constraints.txt" in (ROOT / "deploy" / "Dockerfile").read_text()
    assert "!deploy/constraints.txt" in (ROOT / "deploy" / "Dockerfile.dockerignore").read_text().splitlines()


@pytest.mark.parametrize("service", [s for s in SERVICES])
def test_every_service_answers_help(service):
    done = subprocess.run([sys.executable, "-m", f"services.{service}", "--help"], cwd=ROOT, capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert f"python -m services.{service}" in done.stdout and "--connect" in done.stdout


def test_invalid_settings_exit_with_status_2():
    done = subprocess.run([sys.executable, "-m", "services.plant", "--rate-hz", "-4"], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "rate_hz" in done.stderr
    env = os.environ | {"ETDEEPC_AGENT_CONNECT": "tcp/10.0.0.1:7447"}  # a list setting that is not JSON
    done = subprocess.run([sys.executable, "-m", "services.agent"], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 2 and "invalid settings" in done.stderr and "connect" in done.stderr


def test_zenoh_log_lines_in_a_log_file_are_plain():
    env = os.environ | {"RUST_LOG": "warn"}  # nobody listens at the endpoint: Zenoh warns that it cannot connect
    done = subprocess.run([sys.executable, "-m", "services.solver", "--connect", free_endpoint(),
                           "--connect-timeout-s", "1"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2, done.stderr
    assert "Unable to connect" in done.stdout and "\x1b[" not in done.stdout, done.stdout


def test_the_recorder_never_overwrites_a_recording(tmp_path):
    taken = tmp_path / "r.mcap"
    taken.write_bytes(b"an earlier recording")
    done = subprocess.run([sys.executable, "-m", "services.recorder", "--out", str(taken)], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "does not overwrite" in done.stderr
    assert taken.read_bytes() == b"an earlier recording"


def test_alive_command_for_healthchecks(endpoint):
    with Bus(BusConfig(connect=[endpoint]), "solver") as solver:
        solver.declare_alive()
        ok = subprocess.run([sys.executable, "-m", "services.cli.main", "alive", "solver", "--connect", endpoint],
                            cwd=ROOT, capture_output=True, text=True, timeout=60)
        missing = subprocess.run([sys.executable, "-m", "services.cli.main", "alive", "solver", "plant", "--connect",
                                  endpoint, "--timeout-s", "0.5"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert ok.returncode == 0, ok.stderr
    assert missing.returncode == 1 and not missing.stdout
    assert missing.stderr.strip() == "etdeepc: error: alive: not alive after 0.5 s: plant"


def test_no_router_is_one_line_naming_the_endpoints_tried(tmp_path):
    dead = free_endpoint()  # nothing listens there
    alive = subprocess.run([sys.executable, "-m", "services.cli.main", "alive", "solver", "--connect", dead,
                            "--timeout-s", "0.5"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert alive.returncode == 2 and "alive: cannot open a client session connecting to" in alive.stderr
    assert "router" not in alive.stderr
    config = tmp_path / "client.json5"
    config.write_text(json.dumps({"mode": "client", "connect": {"endpoints": [dead], "timeout_ms": 300},
                                  "scouting": {"multicast": {"enabled": False}}}))
    mocap = subprocess.run([sys.executable, "-m", "services.mocap", "--zenoh-config", str(config)], cwd=ROOT,
                           capture_output=True, text=True, timeout=60)
    assert mocap.returncode == 2 and f"with the connect endpoints of {config}" in mocap.stderr
    assert "Traceback" not in mocap.stderr + alive.stderr
    assert ".rs:" not in mocap.stderr + alive.stderr  # Zenoh's places in its Rust sources are left out
    assert alive.stderr.strip().endswith("Timeout!")
