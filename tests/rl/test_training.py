"""Training runs, policy files and the `train`/`evaluate` commands."""

from __future__ import annotations

import csv
import itertools
import json
import signal
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import PPO

from services.cli.main import main
from shared.arm.params import ArmParams
from shared.episode import twin_episode as episode
from shared.errors import EtdeepcError, InputError
from shared.references import circle
from shared.rl.agents import hyperparameters, make_model
from shared.rl.env import SoftArmTriggerEnv
from shared.rl.policy_io import greedy_act, load_model, load_policy, save_policy
from shared.rl.training import TrainConfig, replaces_best, run_training
from shared.trigger.policies import LearnedPolicy


def mean_return(controller, policy, rho: float, seeds=(0, 1, 2)) -> float:
    ref = circle(ArmParams())
    return float(np.mean([episode(controller, policy, ref, s, rho).metrics()["return"] for s in seeds]))


def test_short_ppo_run_beats_a_random_trigger(small_controller) -> None:
    """Small problem (N = 8), expensive solves (rho = 2): 2000 steps of PPO already pay off."""
    rho = 2.0
    rng = np.random.default_rng(0)
    random_return = mean_return(small_controller, LearnedPolicy(lambda o: int(rng.random() < 0.5), "random"), rho)
    env = SoftArmTriggerEnv({"rho": rho}, controller=small_controller)
    model = make_model(env, hyperparameters("ppo"), seed=0)
    model.learn(2000)
    learned_return = mean_return(small_controller, LearnedPolicy(greedy_act(model), "ppo"), rho)
    assert learned_return > random_return + 50.0


@pytest.mark.parametrize("algo", ["dqn", "a2c", "ppo"])
def test_policy_file_round_trip_gives_identical_actions(small_controller, tmp_path, algo) -> None:
    env = SoftArmTriggerEnv({"rho": 1.0}, controller=small_controller)
    model = make_model(env, hyperparameters(algo, {"learning_starts": 100} if algo == "dqn" else {}), seed=1)
    model.learn(400)
    path = save_policy(model, tmp_path / "p.zip", {"algo": algo, "rho": 1.0, "scales": None})
    loaded = load_policy(path)
    observations = np.random.default_rng(2).normal(0.0, 0.5, (300, 6))
    observations[:20] *= 60.0  # start-transient sized errors too
    before = [greedy_act(model)(o) for o in observations]
    assert [int(loaded.propose(o)) for o in observations] == before
    assert before == [int(model.predict(o.astype(np.float32), deterministic=True)[0]) for o in observations]
    reloaded, meta = load_model(path)
    assert meta["algo"] == algo
    for name, tensor in model.policy.state_dict().items():
        assert torch.equal(tensor, reloaded.policy.state_dict()[name]), name


def test_run_training_writes_policy_curve_and_provenance(tmp_path) -> None:
    config = TrainConfig(algo="ppo", rho=1.0, seed=0, steps=550, validate_every=1)  # PPO runs whole rollouts
    progress: list[tuple[int, int]] = []
    policy = run_training(config, tmp_path, on_progress=lambda done, total: progress.append((done, total)))
    assert policy == tmp_path / "policy.zip" and (tmp_path / "final.zip").is_file()
    assert progress[-1] == (550, 550)  # the bar ends full
    rows = list(csv.DictReader((tmp_path / "curve.csv").read_text().splitlines()))
    assert [int(r["episode"]) for r in rows] == [1, 2, 3] and all(r["val_score"] for r in rows)
    record = json.loads((tmp_path / "config.json").read_text())
    assert record["config"]["algo"] == "ppo" and record["seed"] == 0 and record["steps_run"] == 600
    assert record["hyperparameters"]["critic_lr"] == 1e-2
    assert record["provenance"]["git_revision"] and "stable-baselines3" in record["provenance"]["versions"]
    assert "circle" not in json.dumps(record["validation_references"]).replace("circle_", "")
    assert record["selected"]["episode"] in (1, 2, 3) and "val_score" in record["selected"]
    with zipfile.ZipFile(policy) as archive:
        meta = json.loads(archive.read("etdeepc.json"))
    assert meta["algo"] == "ppo" and meta["rho"] == 1.0 and meta["checkpoint"] == "validation"
    assert meta["data_seed"] == 0  # the data set whose controller made its observations
    assert meta["episode"] == record["selected"]["episode"]


def test_an_interrupted_run_keeps_its_weights_and_best_checkpoint_and_says_where_it_stopped(tmp_path) -> None:
    class StopError(Exception):
        pass

    def stop_at_300(done: int, _total: int) -> None:
        if done >= 300:
            raise StopError("asked to stop")

    config = TrainConfig(algo="ppo", rho=1.0, seed=0, steps=1000, validate_every=1)
    with pytest.raises(StopError):
        run_training(config, tmp_path, on_progress=stop_at_300)
    record = json.loads((tmp_path / "interrupted.json").read_text())
    assert record["stopped_by"] == "StopError: asked to stop" and record["steps_run"] == 300
    assert record["config"]["steps"] == 1000 and record["provenance"]["git_revision"]
    assert record["best_so_far"]["episode"] == 1  # the one validation before the stop
    assert record["files"] == {"weights": "interrupted.zip", "curve": "curve.csv", "best_so_far": "best_so_far.zip"}
    assert load_policy(tmp_path / "interrupted.zip").name.startswith("ppo:")
    assert load_policy(tmp_path / "best_so_far.zip").name.startswith("ppo:")
    assert not (tmp_path / "config.json").exists() and not (tmp_path / "best.part.zip").exists()
    (tmp_path / "best.part.zip").write_bytes(b"of a worker killed while it saved a checkpoint")
    run_training(config.model_copy(update={"steps": 200, "selection": "last"}), tmp_path)  # into the same directory
    assert (tmp_path / "config.json").is_file()
    stale = ("interrupted.json", "interrupted.zip", "best_so_far.zip", "best.part.zip")
    assert not [name for name in stale if (tmp_path / name).exists()]


def test_a_validation_is_labelled_with_the_steps_its_weights_have_learned_from(small_controller, tmp_path) -> None:
    """An episode's end comes before its rollout's update: PPO's first validation sees the initial weights."""
    from shared.rl.callbacks import CurveRecorder

    env = SoftArmTriggerEnv({"rho": 1.0}, controller=small_controller)
    model = make_model(env, hyperparameters("ppo"), seed=0)
    initial = [t.clone() for t in model.policy.parameters()]
    seen = []

    def validate(episode: int, timesteps: int, trained: int) -> None:
        unchanged = all(torch.equal(a, b) for a, b in zip(initial, model.policy.parameters(), strict=True))
        seen.append((episode, timesteps, trained, unchanged))

    model.learn(600, callback=CurveRecorder(tmp_path / "curve.csv", validate))
    assert seen == [(1, 200, 0, True), (2, 400, 200, False), (3, 600, 400, False)]


@pytest.mark.parametrize("best, selected", [("first", (1, 200, 0)), ("final", (2, 400, 400))])
def test_the_kept_checkpoint_says_how_many_steps_its_weights_learned_from(tmp_path, monkeypatch, best,
                                                                          selected) -> None:
    """Validations at episodes 1 and 2 (before their rollouts' updates) and at the end (after the last)."""
    calls = itertools.count()  # two validation references a check

    def scripted(*_args) -> float:
        first = next(calls) < 2
        return float(first) if best == "first" else -float(first)

    monkeypatch.setattr("shared.rl.training.score", scripted)
    run_training(TrainConfig(algo="ppo", rho=1.0, seed=0, steps=400, validate_every=1), tmp_path)
    kept = json.loads((tmp_path / "config.json").read_text())["selected"]
    assert (kept["episode"], kept["timesteps"], kept["trained_timesteps"]) == selected


def test_validation_ties_go_to_the_later_checkpoint() -> None:
    assert replaces_best(-5.0, None) == (True, 1)
    best = {"val_score": -5.0, "ties": 1}
    assert replaces_best(-6.0, best) == (False, 1)
    assert replaces_best(-5.0, best) == (True, 2)
    assert replaces_best(-5.0, best | {"ties": 2}) == (True, 3)
    assert replaces_best(-4.0, best | {"ties": 3}) == (True, 1)


def test_cli_train_then_evaluate(tmp_path, capsys) -> None:
    out = tmp_path / "run"
    assert main(["-q", "train", "--algo", "a2c", "--rho", "0.5", "--steps", "400", "--selection", "last",
                 "--out", str(out)]) == 0
    assert main(["-q", "evaluate", "--policy", str(out / "policy.zip"), "--steps", "60", "--json"]) == 0
    record = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert record["policy"] == "a2c:run" and record["steps"] == 60 and 0 < record["trigger_rate"] <= 1


@pytest.mark.parametrize("argv, needle", [
    (["train", "--algo", "sac", "--rho", "1", "--out", "x"], "algo: unknown algorithm 'sac'"),
    (["train", "--algo", "ppo", "--rho", "0", "--out", "x"], "rho: must be a number in (0, 1e+06]"),
    (["train", "--algo", "ppo", "--rho", "-0.5", "--out", "x"], "rho: must be a number in (0, 1e+06]"),
    (["train", "--algo", "ppo", "--rho", "1e39", "--out", "x"], "rho: must be a number in (0, 1e+06]"),  # float32 inf
    (["evaluate", "--policy", "missing/policy.zip"], "missing/policy.zip"),
])
def test_cli_bad_input_is_one_line_naming_it(argv, needle, capsys) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1 and "Traceback" not in err


def test_incompatible_or_foreign_policy_files_are_named(tmp_path, capsys) -> None:
    cartpole = PPO("MlpPolicy", gym.make("CartPole-v1"), n_steps=64, batch_size=64, device="cpu")
    foreign = save_policy(cartpole, tmp_path / "cartpole.zip", {"algo": "ppo"})
    with pytest.raises(InputError, match="incompatible policy"):
        load_policy(foreign)
    plain = tmp_path / "plain.zip"
    cartpole.save(plain)
    with pytest.raises(InputError, match="no etdeepc.json"):
        load_policy(plain)
    assert main(["evaluate", "--policy", str(foreign)]) == 2
    err = capsys.readouterr().err.strip()
    assert str(foreign) in err and len(err.splitlines()) == 1

    class Shaped(gym.Env):  # the trigger MDP's spaces, nothing else
        observation_space = gym.spaces.Box(-np.inf, np.inf, (6,), np.float32)
        action_space = gym.spaces.Discrete(2)

    shaped = PPO("MlpPolicy", Shaped(), n_steps=64, batch_size=64, device="cpu")
    for scales in ({"foo": 1.0}, {"error_mm": "a", "delta_mm": 1.0, "stage_cost": 1.0},
                   {"error_mm": 0.0, "delta_mm": 1.0, "stage_cost": 1.0}):
        damaged = save_policy(shaped, tmp_path / "damaged.zip", {"algo": "ppo", "scales": scales})
        with pytest.raises(InputError, match="scales") as info:
            load_policy(damaged)
        assert info.value.field == str(damaged)


def _with_meta(source: Path, target: Path, edit) -> Path:
    """A copy of the policy file ``source`` whose etdeepc.json is ``edit(meta)``."""
    with zipfile.ZipFile(source) as old, zipfile.ZipFile(target, "w") as new:
        for item in old.infolist():
            data = old.read(item.filename)
            new.writestr(item, json.dumps(edit(json.loads(data))) if item.filename == "etdeepc.json" else data)
    return target


def test_evaluating_a_policy_on_another_data_set_than_its_own_is_said(tmp_path, caplog, dataset) -> None:
    committed = Path(__file__).parents[2] / "models" / "ppo_rho1_seed0" / "policy.zip"
    dataset_file = dataset.save(tmp_path / "dataset.npz")  # seed 0's
    for trained, warned in ((3, True), (0, False)):
        policy = _with_meta(committed, tmp_path / f"seed{trained}.zip", lambda meta, s=trained: meta | {"data_seed": s})
        options = ["--policy", str(policy), "--dataset", str(dataset_file), "--steps", "5"]
        for argv in (["evaluate", *options], ["compare", *options, "--seeds", "0"]):
            caplog.clear()
            assert main(argv) == 0
            said = f"trained on the data set of seed {trained}; this controller is built from seed 0's" in caplog.text
            assert said == warned, (argv[0], trained)


def test_a_policy_file_with_weights_of_the_wrong_shape_is_one_line_naming_it(tmp_path, capsys) -> None:
    import io

    committed = Path(__file__).parents[2] / "models" / "ppo_rho1_seed0" / "policy.zip"
    broken = tmp_path / "broken.zip"
    with zipfile.ZipFile(committed) as old, zipfile.ZipFile(broken, "w") as new:
        for item in old.infolist():
            data = old.read(item.filename)
            if item.filename == "policy.pth":  # every weight one row short: torch's error runs over many lines
                weights = {k: v[:-1] for k, v in torch.load(io.BytesIO(data)).items()}
                buffer = io.BytesIO()
                torch.save(weights, buffer)
                data = buffer.getvalue()
            new.writestr(item, data)
    assert main(["evaluate", "--policy", str(broken)]) == 2
    err = capsys.readouterr().err.strip()
    assert f"{broken}: cannot load the ppo policy (RuntimeError: " in err and "size mismatch" in err
    assert len(err.splitlines()) == 1 and len(err) < 400


def test_weights_that_are_not_plain_tensors_are_refused_without_advice_to_unpickle_them(tmp_path, capsys) -> None:
    committed = Path(__file__).parents[2] / "models" / "ppo_rho1_seed0" / "policy.zip"
    pickled = tmp_path / "pickled.zip"
    with zipfile.ZipFile(committed) as old, zipfile.ZipFile(pickled, "w") as new:
        for item in old.infolist():
            new.writestr(item, b"garbage" * 100 if item.filename == "policy.pth" else old.read(item.filename))
    assert main(["evaluate", "--policy", str(pickled)]) == 2
    err = capsys.readouterr().err.strip()
    assert "its weights are not plain tensors (" in err and "never unpickled" in err
    assert "weights_only" not in err and len(err.splitlines()) == 1


def test_policy_files_whose_normalisation_disagrees_with_their_network_are_named(tmp_path) -> None:
    committed = Path(__file__).parents[2] / "models" / "ppo_rho1_seed0" / "policy.zip"  # raw: a +-1000 mm box
    scales = {"error_mm": 0.08, "delta_mm": 0.04, "stage_cost": 0.06}

    def normalised(meta: dict, with_scales: bool) -> dict:
        meta["env"]["normalisation"]["enabled"] = True
        meta["scales"] = scales if with_scales else None
        return meta

    cases = {"raw_with_scales": (lambda meta: meta | {"scales": scales}, "has observation scales"),
             "normalised_no_scales": (lambda meta: normalised(meta, False), "has no observation scales"),
             "normalised_raw_box": (lambda meta: normalised(meta, True), "observation box"),
             "not_an_object": (lambda meta: [meta], "no JSON object"),
             # malformed blocks are input errors, not an AttributeError or ValueError from reading them
             "env_not_an_object": (lambda meta: meta | {"env": "raw"}, "malformed environment settings"),
             "normalisation_not_an_object": (lambda meta: meta | {"env": meta["env"] | {"normalisation": "on"}},
                                             "normalisation: malformed settings 'on'"),
             "clip_not_a_number": (lambda meta: normalised(meta, True) | {"env": meta["env"] | {
                 "normalisation": meta["env"]["normalisation"] | {"clip": "x"}}}, "malformed settings")}
    for name, (edit, needle) in cases.items():
        damaged = _with_meta(committed, tmp_path / f"{name}.zip", edit)
        with pytest.raises(InputError, match=needle) as info:
            load_policy(damaged)
        assert info.value.field == str(damaged)
    original = load_policy(committed)
    same = load_policy(_with_meta(committed, tmp_path / "same.zip", lambda meta: meta))
    observations = np.random.default_rng(0).normal(0.0, 0.5, (50, 6))
    actions = [same.propose(o) for o in observations]
    assert actions == [original.propose(o) for o in observations] and len(set(actions)) == 2


def test_an_output_path_that_is_a_file_is_named(tmp_path, capsys) -> None:
    taken = tmp_path / "taken"
    taken.write_text("")
    assert main(["train", "--algo", "ppo", "--rho", "1", "--steps", "200", "--out", str(taken)]) == 2
    assert "is a file, not a directory" in capsys.readouterr().err
    assert main(["sweep", "--algos", "ppo", "--rhos", "1", "--seeds", "0", "--out", str(taken)]) == 2
    assert "is a file, not a directory" in capsys.readouterr().err


def test_normalised_randomised_curriculum_run_applies_its_scales_when_loaded(tmp_path) -> None:
    config = TrainConfig(algo="ppo", rho=1.0, steps=400, selection="last", reference={"kind": "curriculum"},
                         randomisation={"enabled": True}, normalisation={"enabled": True})
    policy_path = run_training(config, tmp_path)
    model, meta = load_model(policy_path)
    assert meta["scales"]["stage_cost"] > 0 and meta["env"]["randomisation"]["enabled"]
    # On the nominal twin the loaded policy, fed raw errors, acts as the network on scaled ones.
    env = SoftArmTriggerEnv({"rho": 1.0, "normalisation": {"enabled": True}})
    policy = load_policy(policy_path)
    scaled, _ = env.reset(seed=0)
    for _ in range(60):
        raw = env.loop.observation
        expected = int(model.predict(scaled, deterministic=True)[0])
        assert int(policy.propose(raw)) == expected
        scaled = env.step(expected)[0]


@pytest.mark.parametrize("folder, rho, max_rate", [("ppo_rho0.5_seed0", 0.5, 0.7), ("ppo_rho1_seed0", 1.0, 0.5)])
def test_committed_models_load_and_trigger_sparsely(controller, folder, rho, max_rate) -> None:
    policy = load_policy(Path(__file__).parents[2] / "models" / folder / "policy.zip")
    metrics = episode(controller, policy, circle(ArmParams()), 0, rho).metrics()
    assert 0.2 < metrics["trigger_rate"] < max_rate and metrics["rmse_mm"] < 0.35


def test_time_breakdown_books_the_final_validation_outside_the_rollouts() -> None:
    from shared.rl.callbacks import Timings

    # 10 s: rollouts 6 s (env 3 s, one in-rollout validation 1 s), updates 3 s, final validation 1 s
    parts = Timings(total_s=10.0, env_s=3.0, rollout_s=6.0, validation_s=2.0, final_validation_s=1.0).summary()
    assert parts["env_s"] == 3.0 and parts["policy_and_sb3_s"] == pytest.approx(2.0)
    assert parts["update_s"] == pytest.approx(3.0) and parts["validation_s"] == 2.0
    assert sum(parts[k] for k in ("env_s", "policy_and_sb3_s", "update_s", "validation_s")) == pytest.approx(10.0)


def test_validation_scores_returns_with_the_environments_weight(small_controller) -> None:
    """Checkpoints are chosen by the objective trained on: the tracking part scales with W, the solve price does not."""
    from shared.rl.evaluation import evaluate
    from shared.trigger.policies import ThresholdPolicy

    refs, rho = {"circle": circle(ArmParams(), 40)}, 0.5
    nominal, doubled = (evaluate(small_controller, ThresholdPolicy(0.3), refs, [0], rho, weight=w)["circle"][0]
                        for w in (3.33, 6.66))
    assert doubled["solves"] == nominal["solves"] > 0
    tracking = [run["return"] + rho * run["solves"] for run in (nominal, doubled)]
    assert tracking[1] == pytest.approx(2 * tracking[0])


def test_an_a2c_policy_file_is_tested_by_sampling_at_its_temperature(tmp_path) -> None:
    """The reference tests A2C on softmax(logits / 0.5): the temperature travels in the policy file."""
    config = TrainConfig(algo="a2c", rho=1.0, steps=200, episode_steps=50, selection="last")
    path = run_training(config, tmp_path)
    for name in ("policy.zip", "final.zip"):
        with zipfile.ZipFile(tmp_path / name) as archive:
            assert json.loads(archive.read("etdeepc.json"))["eval_temperature"] == 0.5
    policy, observation = load_policy(path), np.zeros(6)

    def actions(seed: int) -> list[int]:
        policy.reset(seed)
        return [int(policy.propose(observation)) for _ in range(100)]

    assert actions(1) == actions(1) != actions(2)  # sampled, reproducibly per episode seed
    assert 0 < sum(actions(1)) < 100


def test_a_normalised_run_selects_on_the_return_it_trains_on(tmp_path) -> None:
    """The validation score of the kept checkpoint is the scaled return the training env pays for its episodes."""
    from shared.rl.curriculum import VALIDATION_SEED_BASE, validation_references

    config = TrainConfig(algo="ppo", rho=1.0, steps=200, validate_every=1, normalisation={"enabled": True})
    policy_path = run_training(config, tmp_path)
    selected = json.loads((tmp_path / "config.json").read_text())["selected"]
    policy = load_policy(policy_path)
    env = SoftArmTriggerEnv(config.env_config())
    returns = []
    for reference in validation_references(env.params, 200).values():
        env.reset(seed=0, options={"reference": reference, "plant_seed": VALIDATION_SEED_BASE})
        policy.reset(VALIDATION_SEED_BASE)
        for _ in range(200):
            env.step(int(policy.propose(env.loop.observation)))
        returns.append(env.episode_stats()["return"])
    assert selected["val_score"] == pytest.approx(np.mean(returns), rel=1e-9)


@pytest.mark.parametrize("algo", ["ppo", "dqn"])  # PPO raises on NaN logits; DQN's argmax goes on without a word
def test_a_run_whose_weights_stop_being_finite_is_called_diverged(tmp_path, monkeypatch, algo) -> None:
    from shared.rl import training

    made = []
    real = training.make_model
    monkeypatch.setattr(training, "make_model", lambda *args, **kwargs: made.append(real(*args, **kwargs)) or made[-1])

    def poison_at_300(done: int, _total: int) -> None:  # what an update with a far too large step leaves
        if done >= 300:
            with torch.no_grad():
                next(made[0].policy.parameters()).fill_(float("nan"))

    config = TrainConfig(algo=algo, rho=1.0, seed=0, steps=1000)
    with pytest.raises(EtdeepcError, match=rf"{algo} rho=1 seed=0: training diverged at step \d+ .*lower the learning"):
        run_training(config, tmp_path, on_progress=poison_at_300)
    assert json.loads((tmp_path / "interrupted.json").read_text())["steps_run"] >= 300
    assert not (tmp_path / "config.json").exists() and not (tmp_path / "policy.zip").exists()  # no policy to offer


def test_sigterm_stops_a_training_run_as_ctrl_c_does(tmp_path, monkeypatch, caplog) -> None:
    from shared.rl import training

    def terminated_at_300(done: int, _total: int) -> None:
        if done >= 300:
            assert signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL  # else the signal would end pytest
            signal.raise_signal(signal.SIGTERM)  # main() turns it into an interrupt: pytest lives on

    real = training.run_training
    monkeypatch.setattr(training, "run_training",
                        lambda config, out, on_progress=None, **kw: real(config, out, terminated_at_300, **kw))
    default = signal.getsignal(signal.SIGTERM)
    out = tmp_path / "run"
    assert main(["-q", "train", "--algo", "ppo", "--rho", "1", "--steps", "1000", "--out", str(out)]) == 143
    record = json.loads((out / "interrupted.json").read_text())
    assert record["stopped_by"] == "Terminated" and record["steps_run"] >= 300  # no empty message after it
    assert record["best_so_far"] is None and "best_so_far" not in record["files"]  # stopped before a validation
    assert "its weights are (no validation had run yet) in" in caplog.text
    assert (out / "interrupted.zip").is_file() and not (out / "config.json").exists()
    assert signal.getsignal(signal.SIGTERM) == default


def test_a_run_that_trains_more_steps_than_asked_says_why(tmp_path, caplog) -> None:
    assert main(["-q", "train", "--algo", "ppo", "--rho", "1", "--steps", "100", "--out", str(tmp_path / "r")]) == 0
    assert "200 steps run, not the 100 asked for: ppo collects rollouts of 200 steps" in caplog.text


def test_a_policy_file_records_the_data_set_it_was_trained_against(tmp_path) -> None:
    config = TrainConfig(algo="ppo", rho=1.0, seed=0, steps=200, data_seed=3, selection="last")
    with zipfile.ZipFile(run_training(config, tmp_path)) as archive:
        assert json.loads(archive.read("etdeepc.json"))["data_seed"] == 3
