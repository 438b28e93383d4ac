"""Services settle their heap (collect, then ``gc.freeze``) once started and before each episode,
so that no full collection over the start-up heap lands on a control step; ``freeze_heap`` off
leaves the collector alone. Automatic collection is off in these tests, so only the service's own
collection can free the test's reference cycle."""

from __future__ import annotations

import gc
import weakref
from collections.abc import Iterator

import pytest

from services.mocap.service import MocapSettings
from services.mocap.service import run as run_mocap
from shared.bus import Bus
from shared.messages import EpisodeRequest
from shared.topics import RUN
from tests.integration.conftest import settings_for, start_loop_services


class _Cycle:
    """An object only the cycle collector can free."""

    def __init__(self) -> None:
        self.me = self


def garbage_cycle() -> weakref.ref:
    """A weak reference to a fresh, unreachable reference cycle."""
    return weakref.ref(_Cycle())


def frozen(obj: object) -> bool:
    """Whether the tracked ``obj`` sits in the permanent generation (``gc.get_objects`` leaves it out)."""
    assert gc.is_tracked(obj)
    return not any(o is obj for o in gc.get_objects())


@pytest.fixture
def manual_gc() -> Iterator[None]:
    """Automatic collection off; whatever the services froze is unfrozen again afterwards."""
    gc.disable()
    try:
        yield
    finally:
        gc.unfreeze()
        gc.enable()


@pytest.mark.parametrize("freeze", [True, False])
def test_a_service_settles_its_heap_before_it_is_alive(services, bus: Bus, bus_config, manual_gc, freeze):
    live, cycle = [object()], garbage_cycle()
    services(run_mocap, settings_for(MocapSettings, bus_config, freeze_heap=freeze))
    bus.wait_alive(["mocap"], 30)
    assert (cycle() is None) is freeze
    assert frozen(live) is freeze


def test_the_agent_settles_its_heap_before_each_episode(services, bus: Bus, bus_config, dataset_file, manual_gc):
    start_loop_services(services, bus_config, dataset_file, freeze_heap=True)
    bus.wait_alive(["plant", "mocap", "solver", "agent"], 60)
    live, cycle = [object()], garbage_cycle()
    assert not frozen(live)
    runs = bus.client(RUN, 60)
    assert runs.wait_for_server(10)
    assert runs.call(EpisodeRequest(steps=5, seed=0)).steps == 5
    assert cycle() is None and frozen(live)
