"""Every settings model refuses NaN and infinity, and the values a service could not run with, naming the field."""

from __future__ import annotations

import math

import pytest
from pydantic import ValidationError
from pydantic_settings import SettingsError

from services.agent.service import AgentSettings
from services.plant.service import PlantSettings
from services.recorder.service import RecorderSettings
from services.replay.service import ReplaySettings
from services.shell import main
from services.solver.service import SolverSettings
from services.trainer.service import TrainerSettings
from shared.arm.effects import NonIdealEffects
from shared.arm.params import ArmParams, TendonModel
from shared.deepc.config import DeePCConfig
from shared.errors import InputError
from shared.limits import MAX_ENV_EPISODE_STEPS, MAX_TRAIN_STEPS
from shared.messages import TrainRequest
from shared.rl.agents import hyperparameters
from shared.rl.config import EnvConfig, validated
from shared.rl.sweep import SweepConfig
from shared.rl.training import TrainConfig


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("build, field", [
    (lambda v: DeePCConfig(u_min_steps=v), "u_min_steps"),
    (lambda v: DeePCConfig(q_weight=v), "q_weight"),
    (lambda v: ArmParams(noise_std_mm=v), "noise_std_mm"),
    (lambda v: TendonModel(length_mm=v), "length_mm"),
    (lambda v: NonIdealEffects(max_rate_steps_per_s=v), "max_rate_steps_per_s"),
    (lambda v: TrainConfig(algo="ppo", rho=v), "rho"),
    (lambda v: SweepConfig(rhos=[0.5, v]), "rhos"),
    (lambda v: SolverSettings(connect_timeout_s=v), "connect_timeout_s"),
])
def test_models_refuse_non_finite_numbers(build, field, value) -> None:
    with pytest.raises(ValidationError, match=field):
        build(value)


@pytest.mark.parametrize("value", [math.nan, math.inf])
@pytest.mark.parametrize("build, field", [
    (lambda v: validated(EnvConfig, {"rho": v}), "rho"),
    (lambda v: validated(EnvConfig, {"weight": v}), "weight"),
    (lambda v: validated(EnvConfig, {"randomisation": {"backlash_steps": (1.0, v)}}), "randomisation.backlash_steps"),
    (lambda v: hyperparameters("ppo", {"actor_lr": v}), "hyper.actor_lr"),
    (lambda v: hyperparameters("dqn", {"learning_rate": v}), "hyper.learning_rate"),
])
def test_rl_settings_refuse_non_finite_numbers_as_input_errors(build, field, value) -> None:
    with pytest.raises(InputError, match=field):
        build(value)


@pytest.mark.parametrize("settings, option, field", [
    (PlantSettings, "--seed", "seed"),
    (AgentSettings, "--seed", "seed"),
    (SolverSettings, "--data-seed", "data_seed"),
])
@pytest.mark.parametrize("value", ["-1", str(2**63)])
def test_service_seeds_out_of_range_are_refused_at_start(settings, option, field, value, capsys) -> None:
    """A negative noise seed or one beyond the messages' 64 bits is a bad setting (status 2, naming it),
    not a traceback at the first reset."""
    assert main(settings, lambda _settings, _stop: 0, [option, value]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"invalid settings: {field}: "), err


@pytest.mark.parametrize("settings, argv, field", [
    (SolverSettings, ["--rank", "0"], "rank"),
    (AgentSettings, ["--pose-timeout-s", "1e20"], "pose_timeout_s"),  # Zenoh's and Python's waits overflow
    (AgentSettings, ["--solve-deadline-s", "2e6"], "solve_deadline_s"),
    (TrainerSettings, ["--solve-deadline-s", "1e20"], "solve_deadline_s"),
    (RecorderSettings, ["--key-expr", "softarm//tip"], "key_expr"),
    (RecorderSettings, ["--key-expr", "softarm/**/**"], "key_expr"),
    (PlantSettings, ["--io-threads", "100000"], "io_threads"),  # Zenoh panics when the OS refuses the threads
    (ReplaySettings, ["--file", "x.mcap", "--speed", "1e-300"], "speed"),  # its waits overflowed
])
def test_settings_a_service_could_not_run_with_are_refused_at_start(settings, argv, field, capsys) -> None:
    assert main(settings, lambda _settings, _stop: 0, argv) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"invalid settings: {field}: ") and len(err.strip().splitlines()) == 1, err
    assert "Traceback" not in err and ".rs:" not in err  # Zenoh's words without its source locations
    assert "Value error" not in err  # a validator's own words, without pydantic's prefix


def test_a_training_job_is_at_most_ten_million_steps() -> None:
    TrainRequest(steps=MAX_TRAIN_STEPS)  # the limit itself is a valid job and a valid run
    TrainConfig(algo="ppo", rho=1, steps=MAX_TRAIN_STEPS)
    with pytest.raises(ValidationError, match="steps"):
        TrainRequest(steps=MAX_TRAIN_STEPS + 1)
    with pytest.raises(ValidationError, match="steps"):
        TrainConfig(algo="ppo", rho=1, steps=MAX_TRAIN_STEPS + 1)


def test_a_training_run_refuses_episodes_longer_than_the_environment_takes() -> None:
    TrainConfig(algo="ppo", rho=1, episode_steps=MAX_ENV_EPISODE_STEPS).env_config()
    with pytest.raises(ValidationError, match="episode_steps"):
        TrainConfig(algo="ppo", rho=1, episode_steps=MAX_ENV_EPISODE_STEPS + 1)


def test_the_agent_has_no_window_settings_of_its_own() -> None:
    """T_ini and N are the solver's: an agent with other windows would send requests no replica can solve."""
    with pytest.raises(ValidationError, match="t_ini"):
        AgentSettings(t_ini=10)


def test_agent_refuses_a_settle_time_beyond_the_wall_clock_period_at_start(capsys) -> None:
    """settle_s >= the period would fail every episode; it is a bad setting (status 2, naming it)."""
    argv = ["--clock", "wallclock", "--rate-hz", "4", "--settle-s", "0.3"]
    assert main(AgentSettings, lambda _settings, _stop: 0, argv) == 2
    err = capsys.readouterr().err
    assert "invalid settings" in err and "settle_s" in err
    assert AgentSettings(clock="wallclock", settle_s=0.2).settle_s == 0.2
    assert AgentSettings(clock="lockstep", settle_s=0.3).settle_s == 0.3  # unused in lockstep


def test_the_agents_solve_deadline_fits_its_clock() -> None:
    """On a wall clock a solve that times out must leave the step on time: the default deadline is
    half of what the period leaves after the settle time; a longer one given is kept, with a warning."""
    assert AgentSettings().solve_deadline_s == 1.0
    assert AgentSettings(clock="wallclock").solve_deadline_s == pytest.approx(0.5 * (0.25 - 0.1))
    assert AgentSettings(clock="wallclock", rate_hz=10).solve_deadline_s == pytest.approx(0.5 * (0.1 - 0.05))
    assert AgentSettings(clock="wallclock").late_solve_warning() is None
    assert AgentSettings(clock="lockstep", solve_deadline_s=30).late_solve_warning() is None
    slow = AgentSettings(clock="wallclock", solve_deadline_s=0.15)
    assert slow.solve_deadline_s == 0.15
    assert slow.late_solve_warning().startswith("solve_deadline_s 0.15 s is not shorter than the 0.15 s")


def test_a_rho_beyond_the_largest_is_refused_everywhere_naming_it() -> None:
    """Past 1e6 a solve outweighs any tracking error; by 1e39 rewards overflow torch's float32 and
    returns overflow at 1e308: every configuration that takes a rho refuses it."""
    for build in (lambda: AgentSettings(rho=1e308), lambda: TrainConfig(algo="ppo", rho=2e6),
                  lambda: EnvConfig(rho=1e39), lambda: SweepConfig(rhos=[0.5, 1e7])):
        with pytest.raises(ValidationError, match="rho") as info:
            build()
        assert "less than or equal to 1000000" in str(info.value)
    assert TrainConfig(algo="ppo", rho=1e6).rho == 1e6


def test_one_field_of_a_settings_group_can_come_from_its_own_environment_variable(monkeypatch) -> None:
    monkeypatch.setenv("ETDEEPC_PLANT_EFFECTS__LATENCY_SAMPLES", "2")
    assert PlantSettings().effects.latency_samples == 2
    monkeypatch.setenv("ETDEEPC_PLANT_EFFECTS__LATENCY_SAMPLES", "-1")
    with pytest.raises(ValidationError, match="latency_samples"):
        PlantSettings()


def test_a_misspelt_environment_variable_is_refused_naming_it_and_the_setting_meant(monkeypatch, capsys) -> None:
    """A typo in a variable's name would otherwise leave the default in force without a word."""
    monkeypatch.setenv("ETDEEPC_PLANT_RAT_HZ", "2")
    assert main(PlantSettings, lambda _settings, _stop: 0, []) == 2
    err = capsys.readouterr().err
    assert "ETDEEPC_PLANT_RAT_HZ" in err and "did you mean ETDEEPC_PLANT_RATE_HZ?" in err


def test_environment_variables_of_known_settings_and_of_other_services_pass(monkeypatch) -> None:
    from services.shell import check_environment

    environ = {"etdeepc_plant_rate_hz": "2", "ETDEEPC_PLANT_EFFECTS__LATENCY_SAMPLES": "1",
               "ETDEEPC_AGENT_POLICY": "periodic", "ETDEEPC_PLANT_": "x", "PATH": "/bin"}
    check_environment(PlantSettings, environ)  # names compare case-insensitively, as the settings read them
    monkeypatch.setenv("etdeepc_plant_rate_hz", "2")
    assert main(PlantSettings, lambda settings, _stop: 0 if settings.rate_hz == 2 else 1, []) == 0
    with pytest.raises(SettingsError, match="ETDEEPC_AGENT_POLICIES: AgentSettings has no setting 'policies'"):
        check_environment(AgentSettings, environ | {"ETDEEPC_AGENT_POLICIES": "periodic"})


def test_a_misspelt_service_to_wait_for_is_refused_at_start_not_after_the_timeout(capsys) -> None:
    from services.replay.service import ReplaySettings

    assert main(AgentSettings, lambda _settings, _stop: 0, ["--autostart", "1", "--require", "plnt"]) == 2
    err = capsys.readouterr().err
    assert "invalid settings: require.0:" in err and "'plnt'" in err
    assert main(ReplaySettings, lambda _settings, _stop: 0, ["--file", "x.mcap", "--wait-for", "solvr"]) == 2
    assert "wait_for.0:" in capsys.readouterr().err


def test_output_paths_that_cannot_be_written_are_named_at_start(tmp_path) -> None:
    """A recorder or trainer whose output is in the way of a file says so at start, naming the setting,
    instead of declaring itself ready and failing at its first recording or job."""
    import threading

    from services.recorder.service import RecorderSettings
    from services.recorder.service import run as run_recorder
    from services.trainer.service import TrainerSettings
    from services.trainer.service import run as run_trainer

    blocker = tmp_path / "a-file"
    blocker.write_text("")
    nowhere = ["tcp/127.0.0.1:9"]  # never reached: the check comes before the session
    for run, settings, field in ((run_recorder, RecorderSettings(out=blocker / "x.mcap", connect=nowhere), "out"),
                                 (run_recorder, RecorderSettings(out=tmp_path / "x.txt", connect=nowhere), "out"),
                                 (run_trainer, TrainerSettings(out_dir=blocker, connect=nowhere), "out_dir"),
                                 (run_trainer, TrainerSettings(out_dir=blocker / "jobs", connect=nowhere), "out_dir")):
        with pytest.raises(InputError) as info:
            run(settings, threading.Event())
        assert info.value.field == field
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-file"]


@pytest.mark.parametrize("field", ["connect", "listen"])
def test_an_endpoint_without_a_protocol_is_refused_naming_the_setting(field) -> None:
    with pytest.raises(ValidationError, match=f"(?s){field}.*'garbage' is not an endpoint <protocol>/<address>"):
        PlantSettings(**{field: ["tcp/10.0.0.1:7447", "garbage"]})
    good = ["tcp/[::1]:7447", "unixsock-stream//tmp/z.sock", "udp/10.0.0.1:7447#iface=eth0"]
    assert getattr(PlantSettings(**{field: good}), field) == good


def test_a_group_whose_environment_variable_is_not_json_names_the_variable(monkeypatch, capsys) -> None:
    monkeypatch.setenv("ETDEEPC_PLANT_EFFECTS", '{"latency_samples": 2')
    assert main(PlantSettings, lambda _settings, _stop: 0, []) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("invalid settings: ETDEEPC_PLANT_EFFECTS: not a valid value for effects")
    assert "Expecting ',' delimiter" in err and len(err.splitlines()) == 1


def test_a_list_option_that_is_not_json_names_the_option(capsys) -> None:
    from services.mocap.service import MocapSettings

    assert main(MocapSettings, lambda _settings, _stop: 0, ["--offset-mm", "[1,2,nan]"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("invalid settings: --offset-mm: not a valid value for offset_mm (lists and groups are JSON)")
    assert len(err.splitlines()) == 1


def test_a_check_across_settings_names_its_field_without_echoing_every_setting(capsys) -> None:
    assert main(AgentSettings, lambda _settings, _stop: 0, ["--clock", "wallclock", "--settle-s", "0.3"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "invalid settings: AgentSettings: settle_s: 0.3 s must lie in [0, 0.25) s, the control period"
