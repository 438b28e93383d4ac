"""The solver on another machine: a solver process in its own network namespace, joined to this
host only by a veth pair, serves the loop through the router. Needs root (CAP_NET_ADMIN) and iproute2.
"""

from __future__ import annotations

import os
import random
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from services.agent.service import AgentSettings
from services.agent.service import run as run_agent
from services.mocap.service import MocapSettings
from services.mocap.service import run as run_mocap
from services.plant.service import PlantSettings
from services.plant.service import run as run_plant
from shared.arm.twin import SimArm
from shared.bus_config import BusConfig
from shared.bus_router import open_router
from shared.episode import run_episode
from shared.messages import EpisodeRequest
from shared.policy_spec import parse_policy
from shared.references import circle, preview
from shared.topics import RUN, SOLVE
from shared.wire import solve_request
from tests.integration.conftest import free_port, settings_for

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.skipif(os.name != "posix" or os.geteuid() != 0 or shutil.which("ip") is None,
                                reason="network namespaces need root and iproute2 (ip)")


def ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True, timeout=10)


@pytest.fixture
def namespace():
    """(namespace name, host address, namespace address): a /30 over a fresh veth pair."""
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    taken = {line.split()[0] for line in listed.splitlines() if line.strip()}
    tag = random.choice([t for t in range(20, 220) if f"etdeepc-{t}" not in taken])  # another run's stays its own
    name, host_if, ns_if = f"etdeepc-{tag}", f"etdh{tag}", f"etdn{tag}"
    host_ip, ns_ip = f"10.213.{tag}.1", f"10.213.{tag}.2"
    made: list[str] = []  # what this fixture created, so that a failure removes only that
    try:
        ip("netns", "add", name)
        made.append("netns")
        ip("link", "add", host_if, "type", "veth", "peer", "name", ns_if)
        made.append("link")
        ip("link", "set", ns_if, "netns", name)
        ip("addr", "add", f"{host_ip}/30", "dev", host_if)
        ip("link", "set", host_if, "up")
        ip("netns", "exec", name, "ip", "addr", "add", f"{ns_ip}/30", "dev", ns_if)
        ip("netns", "exec", name, "ip", "link", "set", ns_if, "up")
        ip("netns", "exec", name, "ip", "link", "set", "lo", "up")
    except subprocess.CalledProcessError as exc:
        if "netns" in made:
            subprocess.run(["ip", "netns", "del", name], capture_output=True)
        if "link" in made:
            subprocess.run(["ip", "link", "del", host_if], capture_output=True)
        pytest.skip(f"cannot create a network namespace here: {exc.stderr.strip()}")
    yield name, host_ip, ns_ip
    subprocess.run(["ip", "netns", "del", name], capture_output=True)  # takes its end of the veth pair along
    subprocess.run(["ip", "link", "del", host_if], capture_output=True)


def test_solver_in_another_namespace_serves_the_loop_through_the_router(namespace, services, dataset_file,
                                                                        controller, params):
    name, host_ip, ns_ip = namespace
    remote_endpoint, local_endpoint = f"tcp/{host_ip}:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    # Inside the namespace, 127.0.0.1 is the namespace's own loopback: only the veth reaches this host.
    probe = subprocess.run(["ip", "netns", "exec", name, sys.executable, "-c",
                            f"import socket; s = socket.socket(); s.settimeout(1); "
                            f"print(s.connect_ex(('127.0.0.1', {local_endpoint.rsplit(':', 1)[1]})))"],
                           capture_output=True, text=True, timeout=30)
    assert probe.stdout.strip() != "0"
    with open_router([local_endpoint, remote_endpoint]) as router:
        solver = subprocess.Popen(["ip", "netns", "exec", name, sys.executable, "-m", "services.solver",
                                   "--connect", remote_endpoint, "--dataset", str(dataset_file),
                                   "--replica", f"solver@{ns_ip}", "--log-level", "WARNING"],
                                  cwd=ROOT, stderr=subprocess.PIPE, text=True)
        try:
            local = BusConfig(connect=[local_endpoint])
            services(run_plant, settings_for(PlantSettings, local), "plant")
            services(run_mocap, settings_for(MocapSettings, local), "mocap")
            # a generous deadline: a solve late on a loaded machine would cost the match below, not show the link
            services(run_agent, settings_for(AgentSettings, local, solve_deadline_s=5.0), "agent")
            router.wait_alive(["solver", "plant", "mocap", "agent"], 60)
            reply = router.client(SOLVE, 5).call(solve_request(np.zeros((20, 3)), np.tile([0.0, 0.0, -93.0], (20, 1)),
                                                               preview(circle(params), 0, 25), 1))
            assert reply.solver_id == f"solver@{ns_ip}"
            summary = router.client(RUN, 120).call(EpisodeRequest(steps=60, seed=4))
        finally:
            solver.terminate()
            _, err = solver.communicate(timeout=15)
    assert solver.returncode == 0, err[-2000:]
    expected = run_episode(SimArm(params, seed=4), controller.loop(), parse_policy("periodic"), circle(params, 60),
                           seed=4).metrics()
    assert summary.solve_failures == 0
    assert summary.rmse_mm == pytest.approx(expected["rmse_mm"], abs=1e-9)
