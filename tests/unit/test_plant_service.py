"""The plant's side of the protocol (:class:`shared.plant_host.PlantHost`): which commands move the arm."""

from __future__ import annotations

import time

import pytest
from pydantic import ValidationError

from services.plant.service import PlantSettings
from shared.arm.params import ArmParams
from shared.arm.twin import SimArm
from shared.errors import InputError
from shared.messages import ArmCommand, ArmState, ResetRequest
from shared.plant_host import PlantHost


class Outbox:
    def __init__(self) -> None:
        self.sent: list[ArmState] = []

    def put(self, state: ArmState) -> None:
        self.sent.append(state)


def twin_host(out: Outbox, clock: str = "lockstep", now=time.monotonic) -> PlantHost:
    params = ArmParams()
    return PlantHost(SimArm(params, seed=0), params.actuator, clock, out.put, now=now)


def command(episode: int, step: int, steps: float = 100.0) -> ArmCommand:
    return ArmCommand(episode=episode, step=step, motor_steps=(steps, 0.0, 0.0))


def test_only_the_reset_episode_moves_the_arm_each_step_once_in_order() -> None:
    out = Outbox()
    plant = twin_host(out)
    plant.reset(ResetRequest(episode=2, seed=0))
    assert plant.apply(command(2, 0))
    assert not plant.apply(command(1, 1, steps=900.0))  # a replayed or stale episode
    assert not plant.apply(command(2, 0, steps=900.0))  # step 0 again
    assert plant.apply(command(2, 1))
    assert [(s.episode, s.step) for s in out.sent] == [(2, -1), (2, 0), (2, 1)]
    assert all(s.motor_steps[0] == (0.0 if s.step < 0 else 100.0) for s in out.sent)
    assert plant.ignored == 2
    plant.reset(ResetRequest(episode=3, seed=0))
    assert plant.apply(command(3, 0)), "a reset starts the step count again"


def test_before_any_reset_the_plant_follows_the_first_command() -> None:
    out = Outbox()
    plant = twin_host(out)
    assert plant.apply(command(7, 4))
    assert not plant.apply(command(8, 5))
    assert [(s.episode, s.step) for s in out.sent] == [(7, 4)]
    plant.hold(0.0)  # sampled again with the held command: same step and command, a new measurement
    held, answer = out.sent[-1], out.sent[-2]
    assert (held.episode, held.step, held.motor_steps) == (answer.episode, answer.step, answer.motor_steps)
    assert held.sim_tip_mm != answer.sim_tip_mm and abs(held.sim_tip_mm[0] - answer.sim_tip_mm[0]) < 0.2


def test_a_held_sample_waits_half_a_period_more_after_an_answer() -> None:
    """On a wall clock a command a little late must not race a held sample (which advances the
    effects, e.g. the latency line, by one sample more); once holding, one sample a period."""
    now = [0.0]
    out = Outbox()
    plant = twin_host(out, "wallclock", now=lambda: now[0])
    plant.reset(ResetRequest(episode=2, seed=0))
    assert plant.apply(command(2, 0))
    now[0] = 0.26  # the next command of a 4 Hz agent is 10 ms late
    plant.hold(0.25)
    assert [s.step for s in out.sent] == [-1, 0], "no held sample one period after an answer"
    assert plant.hold_due(0.25) == 0.375
    now[0] = 0.375
    plant.hold(0.25)
    now[0] = 0.6
    plant.hold(0.25)  # one period after the held sample: not yet
    now[0] = 0.625
    plant.hold(0.25)
    assert [s.step for s in out.sent] == [-1, 0, 0, 0]


def test_a_repeated_last_command_gets_its_answer_again_without_moving_the_arm() -> None:
    """A link that lost the answer (a router restarted meanwhile) sends the command again: the same
    state comes back, and the run continues as if nothing had happened."""
    once, twice = Outbox(), Outbox()
    plain, repeated = twin_host(once), twin_host(twice)
    for plant in (plain, repeated):
        plant.reset(ResetRequest(episode=2, seed=5))
        assert plant.apply(command(2, 0))
    assert not repeated.apply(command(2, 0))  # the repeat is answered, not applied
    for plant in (plain, repeated):
        assert plant.apply(command(2, 1, steps=300.0))
    assert twice.sent[2] == twice.sent[1]  # the answer of step 0, again

    def content(states: list[ArmState]) -> list[dict]:
        return [s.model_dump(exclude={"stamp_ns"}) for s in states]

    assert content(twice.sent[:2] + twice.sent[3:]) == content(once.sent)  # noise and twin as without it
    assert repeated.ignored == 0


def test_the_watchdog_homes_the_arm_once_when_commands_stop_mid_episode(caplog) -> None:
    now = [0.0]
    out = Outbox()
    plant = twin_host(out, "wallclock", now=lambda: now[0])
    assert plant.watchdog_due(2.0) is None, "nothing to guard before a command"
    plant.reset(ResetRequest(episode=2, seed=0))
    assert plant.watchdog_due(2.0) is None
    now[0] = 0.5
    assert plant.apply(command(2, 0, steps=400.0))
    assert plant.watchdog_due(2.0) == 2.5 and plant.watchdog_due(0.0) is None  # 0 = off
    now[0] = 2.4
    assert not plant.watchdog(2.0) and len(out.sent) == 2
    now[0] = 2.5
    with caplog.at_level("WARNING", logger="shared.plant_host"):
        assert plant.watchdog(2.0)
    assert ["homing the arm" in r.getMessage() for r in caplog.records] == [True]
    home = out.sent[-1]
    assert (home.episode, home.step, home.motor_steps) == (2, 0, (0.0, 0.0, 0.0))
    assert abs(home.sim_tip_mm[0]) < 0.2, "the twin is measured at home (x 0 mm, within the noise)"
    assert plant.homings == 1 and plant.watchdog_due(2.0) is None
    now[0] = 10.0
    assert not plant.watchdog(2.0), "once"
    plant.hold(0.25)
    assert out.sent[-1].motor_steps == (0.0, 0.0, 0.0), "held samples hold home"
    assert plant.apply(command(2, 1, steps=100.0)), "an agent that comes back drives the arm again"
    assert plant.watchdog_due(2.0) == 12.0
    plant.reset(ResetRequest(episode=3, seed=0))
    assert plant.watchdog_due(2.0) is None


def test_after_the_episode_s_last_step_the_watchdog_homes_the_arm_without_a_warning(caplog) -> None:
    now = [0.0]
    out = Outbox()
    plant = twin_host(out, "wallclock", now=lambda: now[0])
    plant.reset(ResetRequest(episode=4, seed=0, steps=2))
    assert plant.apply(command(4, 0)) and not plant.episode_over()
    assert plant.apply(command(4, 1)) and plant.episode_over()
    now[0] = 5.0
    with caplog.at_level("INFO", logger="shared.plant_host"):
        assert plant.watchdog(2.0)
    assert [(r.levelname, "episode 4 ended" in r.getMessage()) for r in caplog.records] == [("INFO", True)]
    assert out.sent[-1].motor_steps == (0.0, 0.0, 0.0) and plant.homings == 1
    caplog.clear()
    plant.reset(ResetRequest(episode=5, seed=0))  # a client that does not say the length
    assert plant.apply(command(5, 0)) and plant.apply(command(5, 1)) and not plant.episode_over()
    now[0] = 10.0
    with caplog.at_level("INFO", logger="shared.plant_host"):
        assert plant.watchdog(2.0)
    assert [r.levelname for r in caplog.records] == ["WARNING"]


def test_a_narrower_range_refuses_commands_beyond_it_and_clips_none() -> None:
    out, refused = Outbox(), []
    params = ArmParams()
    plant = PlantHost(SimArm(params, seed=0), params.actuator, "lockstep", out.put, refused.append, max_abs_steps=500)
    plant.reset(ResetRequest(episode=1, seed=0))
    assert plant.apply(command(1, 0, steps=-500.0)), "the bound itself is within"
    assert not plant.apply(command(1, 1, steps=501.0))
    assert not plant.apply(command(1, 1, steps=4000.0))  # beyond the actuator too: refused as before
    assert [e.field for e in refused] == ["motor_steps", "motor_steps"]
    assert "outside the plant's range +-500 steps (max_abs_steps)" in str(refused[0])
    assert "outside the actuator range +-3200" in str(refused[1])
    assert [s.motor_steps[0] for s in out.sent] == [0.0, -500.0], "nothing moved, nothing clipped"
    assert plant.apply(command(1, 1, steps=200.0))


@pytest.mark.parametrize("bad", [0, -5, 3201, 2.5, True])
def test_a_narrower_range_outside_the_actuator_is_refused_naming_the_field(bad) -> None:
    params = ArmParams()
    with pytest.raises(InputError) as caught:
        PlantHost(SimArm(params, seed=0), params.actuator, "lockstep", Outbox().put, max_abs_steps=bad)
    assert caught.value.field == "max_abs_steps" and "1 to the actuator range 3200" in str(caught.value)


def test_the_plant_setting_of_the_range_is_checked_on_construction() -> None:
    assert PlantSettings().max_abs_steps is None
    assert PlantSettings(max_abs_steps=3200).max_abs_steps == 3200
    with pytest.raises(ValidationError, match="max_abs_steps: must be an integer from 1 to the actuator range"):
        PlantSettings(max_abs_steps=3201)
