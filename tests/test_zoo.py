"""rl-zoo3 integration (sb3_drdt3.zoo, python -m sb3_drdt3.train / enjoy, zoo_hyperparams/*.yml).

Every run uses a tiny local Minari dataset (no network) and a tiny model: a few dozen gradient steps
at batch 16. Subprocesses run with OMP_NUM_THREADS=1. The PostgreSQL test uses the server at
DRDT3_TEST_POSTGRES_URL when it is set (.ci/run starts one and sets it); otherwise it starts a
throwaway server of its own when PostgreSQL's server binaries (initdb, pg_ctl) are installed, and is
skipped when they are not.
"""

from __future__ import annotations

import argparse
import copy
import inspect
import json
import os
import pwd
import shutil
import socket as socketlib
import subprocess
import sys
import tempfile
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import gymnasium as gym
import minari
import numpy as np
import optuna
import pytest
import torch as th
import yaml
from stable_baselines3.common.callbacks import EvalCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnvWrapper

from sb3_drdt3 import DRDT3, DT, DT3, VecRewardFeedback, zoo
from sb3_drdt3.data import DatasetError, collect_dataset, load_trajectories
from sb3_drdt3.policies import SeqPolicy

th.set_num_threads(1)
zoo.register_envs()  # AntMaze and Adroit (gymnasium-robotics)
REPO = Path(__file__).resolve().parent.parent
HYPERPARAMS = REPO / "zoo_hyperparams"
PAPER_FILES = {"drdt3": DRDT3, "dt3": DT3, "dt": DT}
# Env id -> Minari id of the paper's YAML entries.
PAPER_ENTRIES = {
    "Hopper-v5": "mujoco/hopper/medium-v0",
    "Walker2d-v5": "mujoco/walker2d/medium-v0",
    "HalfCheetah-v5": "mujoco/halfcheetah/medium-v0",
    "Ant-v5": "mujoco/ant/medium-v0",
    "Humanoid-v5": "mujoco/humanoid/medium-v0",
    "AntMaze_UMaze-v4": "D4RL/antmaze/umaze-v1",
    "AdroitHandPen-v1": "D4RL/pen/human-v2",
    "AdroitHandDoor-v1": "D4RL/door/human-v2",
}
# Minari's remote ids a user will load (no network here, so the catalogue is written out).
REMOTE_IDS = {
    *(f"mujoco/{env}/{level}-v0" for env in ("hopper", "walker2d", "halfcheetah", "ant", "humanoid")
      for level in ("simple", "medium", "expert")),
    "D4RL/antmaze/umaze-v1",
    "D4RL/antmaze/umaze-diverse-v1",
    *(f"D4RL/{task}/{kind}-v2" for task in ("pen", "door") for kind in ("human", "cloned")),
}
# Top-level YAML keys rl-zoo (or sb3_drdt3.zoo) consumes; the others are constructor arguments.
ZOO_KEYS = {
    "n_timesteps", "policy", "policy_kwargs", "env_kwargs", "eval_env_kwargs", "env_wrapper",
    "vec_env_wrapper", "callback", "n_envs", "monitor_kwargs", "search_space", "env_from_dataset", "eval_maze",
}
PENDULUM_ID = "local/pendulum/random-v0"
TINY_POLICY = {"embed_dim": 32, "n_heads": 2}
SUBPROCESS_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
POSTGRES_URL = os.environ.get("DRDT3_TEST_POSTGRES_URL")


@pytest.fixture(autouse=True)
def _work_in_tmp(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Run in a temporary directory: MuJoCo writes MUJOCO_LOG.TXT into the working directory."""
    monkeypatch.chdir(tmp_path)


def load_entry(name: str, env_id: str) -> dict[str, Any]:
    return copy.deepcopy(yaml.safe_load((HYPERPARAMS / f"{name}.yml").read_text())[env_id])


def write_yaml(path: Path, env_id: str, entry: dict[str, Any]) -> Path:
    path.write_text(yaml.safe_dump({env_id: entry}))
    return path


def shrink(entry: dict[str, Any], dataset: str, n_timesteps: int, max_timestep: int, **overrides: Any) -> dict:
    """A YAML entry made tiny: local dataset, batch 16, a 32-wide model, short warm-up."""
    entry = copy.deepcopy(entry)
    policy_kwargs = {**entry.get("policy_kwargs", {}), **TINY_POLICY, "max_timestep": max_timestep}
    entry.update(dataset=dataset, n_timesteps=n_timesteps, batch_size=16, warmup_steps=10, policy_kwargs=policy_kwargs)
    entry.update(overrides)
    return entry


def pendulum_entry(n_timesteps: int = 40, **overrides: Any) -> dict[str, Any]:
    """custom_example.yml's entry on the local random Pendulum dataset, 50-step episodes."""
    entry = shrink(load_entry("custom_example", "Pendulum-v1"), PENDULUM_ID, n_timesteps, 200)
    entry["env_kwargs"] = {"max_episode_steps": 50}
    entry.update(overrides)
    return entry


@pytest.fixture
def pendulum_dataset(minari_tmp: Path) -> str:
    collect_dataset(gym.make("Pendulum-v1"), None, PENDULUM_ID, 400, seed=0, ref_min_score=-1200.0, ref_max_score=-150.0)
    return PENDULUM_ID


def feedback_wrappers(venv: Any) -> list[type]:
    """The VecEnvWrapper classes of ``venv``, outermost first."""
    chain = []
    while isinstance(venv, VecEnvWrapper):
        chain.append(type(venv))
        venv = venv.venv
    return chain


def flat_params(model: DRDT3) -> th.Tensor:
    return th.cat([p.detach().flatten() for p in model.policy.parameters()])


class HandFlattened(gym.ObservationWrapper):
    """A Dict-observation env seen as a Box: the leaves concatenated in sb3_drdt3's documented order
    (``observation``, ``desired_goal``, then the other keys sorted), written out here."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        keys = list(env.observation_space.spaces)
        self.keys = [k for k in ("observation", "desired_goal") if k in keys] + sorted(
            k for k in keys if k not in ("observation", "desired_goal")
        )
        leaves = [env.observation_space[k] for k in self.keys]
        low = np.concatenate([leaf.low.ravel() for leaf in leaves]).astype(np.float32)
        high = np.concatenate([leaf.high.ravel() for leaf in leaves]).astype(np.float32)
        self.observation_space = gym.spaces.Box(low, high, dtype=np.float32)

    def observation(self, obs: dict) -> np.ndarray:
        return np.concatenate([np.asarray(obs[k], np.float32).ravel() for k in self.keys])


def check_dict_predict_equals_box_predict(model: DRDT3, make_env: Any, n_steps: int = 12) -> None:
    """The Dict-observation model and a Box-observation copy with its weights, on the hand-flattened
    observations of the same env and seed, take the same actions."""
    box = DRDT3(
        "MlpSeqPolicy", HandFlattened(make_env()), context_len=model.context_len, refiner=model.refiner,
        n_diffusion_steps=model.n_diffusion_steps, return_scale=model.return_scale,
        policy_kwargs=dict(model.policy_kwargs),
    )
    box.policy.load_state_dict(model.policy.state_dict())
    actions = {}
    for name, agent, env in (("dict", model, make_env()), ("box", box, HandFlattened(make_env()))):
        obs, _ = env.reset(seed=3)
        state, start, reward, taken = None, np.array([True]), np.zeros(1), []
        for _ in range(n_steps):
            batch = {k: v[None] for k, v in obs.items()} if isinstance(obs, dict) else obs[None]
            action, state = agent.predict(batch, state, start, deterministic=True, rewards=reward)
            taken.append(action[0])
            obs, r, terminated, truncated, _ = env.step(action[0])
            reward, start = np.array([r]), np.array([terminated or truncated])
            if terminated or truncated:
                obs, _ = env.reset()
        actions[name] = np.array(taken)
    np.testing.assert_allclose(actions["dict"], actions["box"], rtol=0, atol=1e-6)


def subprocess_env() -> dict[str, str]:
    """The test's environment (MINARI_DATASETS_PATH included), one thread, this checkout importable."""
    path = os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH", "")) if p)
    return {**os.environ, **SUBPROCESS_ENV, "PYTHONPATH": path}


def run_module(module: str, args: list[str], timeout: float = 150) -> subprocess.CompletedProcess:
    env = subprocess_env()
    return subprocess.run(
        [sys.executable, "-m", module, *args], capture_output=True, text=True, timeout=timeout, env=env, cwd=os.getcwd()
    )


def run_train(args: list[str]) -> None:
    zoo.train([*args, "--seed", "0", "--num-threads", "1"])


# ---------------------------------------------------------------------- YAML files
def test_yaml_files_parse_and_name_existing_envs_and_datasets() -> None:
    constructor_args = set(inspect.signature(DRDT3.__init__).parameters) - {"self", "policy", "env"}
    policy_args = set(inspect.signature(SeqPolicy.__init__).parameters)
    built: set[str] = set()
    for path in sorted(HYPERPARAMS.glob("*.yml")):
        entries = yaml.safe_load(path.read_text())
        assert entries, path
        for env_id, entry in entries.items():
            where = f"{path.name}:{env_id}"
            assert env_id in gym.envs.registry, where
            assert set(entry) - ZOO_KEYS <= constructor_args, (where, set(entry) - ZOO_KEYS - constructor_args)
            assert set(entry["policy_kwargs"]) <= policy_args, where
            assert entry["policy"] in DRDT3.policy_aliases, where
            assert isinstance(entry["n_timesteps"], int) and entry["n_timesteps"] > 0, where
            assert entry.get("vec_env_wrapper") in (None, "sb3_drdt3.wrappers.VecRewardFeedback"), where
            assert "normalize" not in entry and "frame_stack" not in entry, where
            if path.stem in PAPER_FILES:
                assert entry["dataset"] in REMOTE_IDS, where
            else:
                assert entry["dataset"].startswith("local/"), where  # built with collect_dataset
            for kwargs in (entry.get("env_kwargs") or {}, entry.get("eval_env_kwargs") or {}):
                key = json.dumps([env_id, kwargs], sort_keys=True)
                if key not in built:  # the kwargs construct the env
                    gym.make(env_id, **kwargs).close()
                    built.add(key)
            obs_space = gym.spec(env_id).make(**(entry.get("env_kwargs") or {})).observation_space
            dict_obs = isinstance(obs_space, gym.spaces.Dict)
            assert (entry["policy"] == "MultiInputSeqPolicy") == dict_obs, where


@pytest.mark.parametrize("name", sorted(PAPER_FILES))
def test_paper_yaml_entries(name: str) -> None:
    entries = yaml.safe_load((HYPERPARAMS / f"{name}.yml").read_text())
    assert {env_id: entry["dataset"] for env_id, entry in entries.items()} == PAPER_ENTRIES
    for env_id, entry in entries.items():
        assert entry["n_timesteps"] == 100_000  # 50 epochs x 2000 gradient steps
        assert (entry["learning_rate"], entry["batch_size"], entry["context_len"]) == (3e-4, 2048, 6)
        assert entry["policy_kwargs"]["embed_dim"] == 128
        # every entry: the paper's rule (eta x the best dataset return), eta 1
        assert entry["target_return"] is None and entry["rtg_scale_factor"] == 1.0, env_id
        assert entry.get("precision", "fp32") in ("fp32", "bf16")
        if name != "dt":
            assert entry["dt3_loss_reduction"] == "sum"
        if env_id.startswith(("AntMaze", "Adroit")):  # Minari's data: the paper's rule, env from the dataset
            assert entry["target_return"] is None and entry["env_from_dataset"] is True
        assert entry["return_scale"] == (100.0 if env_id.startswith("AntMaze") else 1000.0)
        if name == "drdt3":
            assert (entry["n_diffusion_steps"], entry["dt3_loss_coef"], entry["refiner"]) == (5, 0.2, "diffusion")
        else:
            assert entry["refiner"] is None
        expected_blocks = "gpt" if name == "dt" else "attention_ttt"
        assert entry["policy_kwargs"]["sequence_model"] == expected_blocks
    maze = entries["AntMaze_UMaze-v4"]
    assert maze["env_kwargs"]["continuing_task"] is True and maze["env_kwargs"]["reset_target"] is False
    assert maze["eval_maze"] == "data"
    assert maze["eval_env_kwargs"]["maze_map"] != maze["env_kwargs"]["maze_map"]


# ---------------------------------------------------------------------- experiment manager
def make_manager(
    config: Path, env_id: str, tmp_path: Path, cli_env_kwargs: dict | None = None, **kwargs: Any
) -> zoo.OfflineExperimentManager:
    """rl-zoo's manager as ``train`` builds it; ``cli_env_kwargs`` plays ``--env-kwargs``."""
    zoo.register()
    args = argparse.Namespace(env_kwargs=cli_env_kwargs)
    return zoo.OfflineExperimentManager(
        args, "drdt3", env_id, str(tmp_path / "logs"), config=str(config), eval_freq=10,
        env_kwargs=cli_env_kwargs, **kwargs,
    )


@pytest.mark.parametrize("yaml_wrapper", [True, False])
def test_manager_wraps_envs_once_and_uses_eval_env_kwargs(pendulum_dataset: str, tmp_path: Path, yaml_wrapper: bool) -> None:
    entry = pendulum_entry(eval_env_kwargs={"max_episode_steps": 30})
    if not yaml_wrapper:
        entry.pop("vec_env_wrapper")
    manager = make_manager(write_yaml(tmp_path / "p.yml", "Pendulum-v1", entry), "Pendulum-v1", tmp_path)
    model, saved = manager.setup_experiment()
    assert isinstance(model, DRDT3) and saved["dataset"] == pendulum_dataset
    assert feedback_wrappers(model.env) == [VecRewardFeedback]
    (eval_callback,) = [cb for cb in manager.callbacks if isinstance(cb, EvalCallback)]
    model._init_callback(manager.callbacks)
    assert feedback_wrappers(eval_callback.eval_env) == [VecRewardFeedback]
    assert model.env.get_attr("spec")[0].max_episode_steps == 50
    assert eval_callback.eval_env.get_attr("spec")[0].max_episode_steps == 30  # the YAML's eval_env_kwargs


def test_manager_refuses_normalize_and_ignores_n_envs(pendulum_dataset: str, tmp_path: Path) -> None:
    config = write_yaml(tmp_path / "n.yml", "Pendulum-v1", pendulum_entry(normalize=True))
    with pytest.raises(ValueError, match="normalize"):
        make_manager(config, "Pendulum-v1", tmp_path).setup_experiment()
    config = write_yaml(tmp_path / "e.yml", "Pendulum-v1", pendulum_entry(n_envs=4))
    manager = make_manager(config, "Pendulum-v1", tmp_path)
    with pytest.warns(UserWarning, match="n_envs=4 is ignored"):
        model, _ = manager.setup_experiment()
    assert manager.n_envs == 1 and model.env.num_envs == 1
    config = write_yaml(tmp_path / "s.yml", "Pendulum-v1", pendulum_entry(search_space={"gamma": [0.9]}))
    with pytest.raises(ValueError, match="Unknown search_space"):
        make_manager(config, "Pendulum-v1", tmp_path).setup_experiment()


@pytest.mark.parametrize("yaml_eval", [False, True])
def test_cli_env_kwargs_go_on_top_of_the_yaml_env_kwargs(pendulum_dataset: str, tmp_path: Path, yaml_eval: bool) -> None:
    """rl-zoo replaces a YAML entry's env_kwargs with --env-kwargs; for our algorithms they go on top (the
    module docstring), for the training env and the evaluation env alike."""
    entry = pendulum_entry(env_kwargs={"max_episode_steps": 50, "g": 5.0})
    if yaml_eval:
        entry["eval_env_kwargs"] = {"max_episode_steps": 30, "g": 5.0}
    config = write_yaml(tmp_path / "p.yml", "Pendulum-v1", entry)
    manager = make_manager(config, "Pendulum-v1", tmp_path, cli_env_kwargs={"g": 7.0})
    manager.args = argparse.Namespace()  # built in code: the constructor's env_kwargs alone count
    model, _ = manager.setup_experiment()
    model._init_callback(manager.callbacks)
    (eval_callback,) = [cb for cb in manager.callbacks if isinstance(cb, EvalCallback)]
    train_spec, eval_spec = model.env.get_attr("spec")[0], eval_callback.eval_env.get_attr("spec")[0]
    assert (train_spec.max_episode_steps, train_spec.kwargs["g"]) == (50, 7.0)
    assert (eval_spec.max_episode_steps, eval_spec.kwargs["g"]) == (30 if yaml_eval else 50, 7.0)
    assert model.env.get_attr("g")[0] == eval_callback.eval_env.get_attr("g")[0] == 7.0


def test_search_space_entries_are_checked_and_yaml_numbers_read(pendulum_dataset: str, tmp_path: Path) -> None:
    # PyYAML reads YAML 1.1, where 1e-1 (no dot) is a string: read as the number it spells, as a range's bounds are.
    space = yaml.safe_load("dt3_loss_coef: [1e-1, 2e-1]\nlearning_rate: {low: 1e-5, high: 1e-3, log: true}")
    assert space["dt3_loss_coef"] == ["1e-1", "2e-1"] and space["learning_rate"]["low"] == "1e-5"
    params = zoo.sample_drdt3_params(optuna.create_study().ask(), 1, 1, {}, search_space=space)
    assert params["dt3_loss_coef"] in (0.1, 0.2) and 1e-5 <= params["learning_rate"] <= 1e-3
    assert zoo._search_space({"batch_size": ["64", 128]}, True)["batch_size"] == [64, 128]
    # integer parameters: ranges sampled as integers, choices whole numbers; every trial's values build a model
    ints = {"context_len": {"low": 2, "high": 6}, "n_diffusion_steps": {"low": 2, "high": 9, "log": True},
            "embed_dim": ["1.6e1", 32], "batch_size": ["1e2"]}
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    for _ in range(5):
        params = zoo.sample_drdt3_params(study.ask(), 1, 1, {}, search_space=ints)
        assert type(params["context_len"]) is int and 2 <= params["context_len"] <= 6
        assert type(params["n_diffusion_steps"]) is int and 2 <= params["n_diffusion_steps"] <= 9
        assert params["policy_kwargs"]["embed_dim"] in (16, 32) and type(params["policy_kwargs"]["embed_dim"]) is int
        assert params["batch_size"] == 100 and type(params["batch_size"]) is int
        params["policy_kwargs"]["n_heads"] = 4
        DRDT3("MlpSeqPolicy", "Pendulum-v1", **params)  # (the constructor refuses floats and bad widths)
    # what Optuna itself takes: a one-point range, log as 0/1
    one_point = {"learning_rate": {"low": 1e-4, "high": 1e-4, "log": 1}}
    assert zoo._search_space(one_point, True)["learning_rate"] == {"low": 1e-4, "high": 1e-4, "log": True}
    for bad, match in [
        ({"learning_rate": {"low": 1e-5}}, "keys low, high"),
        ({"learning_rate": {"low": 1e-5, "high": 1e-3, "step": 1e-5}}, "keys low, high"),
        ({"learning_rate": {"low": 1e-3, "high": 1e-5}}, "low <= high"),
        ({"learning_rate": {"low": 0.0, "high": 1e-3, "log": True}}, "low > 0"),
        ({"learning_rate": {"low": 1e-5, "high": 1e-3, "log": "yes"}}, "log must be true or false"),
        ({"batch_size": []}, "empty list"),
        ({"batch_size": ["big"]}, "'big' is not a number"),
        ({"dt3_loss_coef": [True]}, "True is not a number"),
        ({"embed_dim": 64}, "must be a list of choices"),
        ({"n_diffusion_steps": [2.5, 3]}, "2.5 is not an integer"),
        ({"context_len": {"low": 2.5, "high": 6}}, "2.5 is not an integer"),
        ({"batch_size": ["1e-1"]}, "0.1 is not an integer"),
        ({"embed_dim": {"low": 16, "high": 64}}, "takes a list of choices only .*multiple of the attention's n_heads"),
    ]:
        with pytest.raises(ValueError, match=match):
            zoo._search_space(bad, with_refiner=True)
    # and the manager refuses a bad space at set-up, before a trial runs
    config = write_yaml(tmp_path / "s.yml", "Pendulum-v1", pendulum_entry(search_space={"learning_rate": {"low": 1e-5}}))
    with pytest.raises(ValueError, match="keys low, high"):
        make_manager(config, "Pendulum-v1", tmp_path).setup_experiment()


# ---------------------------------------------------------------------- train / continue / enjoy
def test_train_writes_zoo_layout_continues_and_enjoy_replays(pendulum_dataset: str, tmp_path: Path) -> None:
    entry = pendulum_entry(n_timesteps=40)
    entry.pop("vec_env_wrapper")  # the algorithm and sb3_drdt3.enjoy must add the reward feedback
    config = write_yaml(tmp_path / "p.yml", "Pendulum-v1", entry)
    logs = tmp_path / "logs"
    common = ["--algo", "drdt3", "--env", "Pendulum-v1", "-conf", str(config), "-f", str(logs)]
    run_train([*common, "--eval-freq", "20", "--eval-episodes", "1", "--save-freq", "20", "--log-interval", "-2"])

    run = logs / "drdt3" / "Pendulum-v1_1"
    for name in ["Pendulum-v1.zip", "best_model.zip", "evaluations.npz", "rl_model_20_steps.zip", "rl_model_40_steps.zip"]:
        assert (run / name).is_file(), name
    saved = yaml.load((run / "Pendulum-v1" / "config.yml").read_text(), Loader=yaml.UnsafeLoader)
    assert dict(saved)["dataset"] == pendulum_dataset and dict(saved)["n_timesteps"] == 40
    evaluations = np.load(run / "evaluations.npz")
    np.testing.assert_array_equal(evaluations["timesteps"], [20, 40])  # gradient steps
    np.testing.assert_array_equal(evaluations["ep_lengths"], [[50], [50]])
    model = DRDT3.load(run / "Pendulum-v1.zip")
    assert (model.num_timesteps, model.dataset, model.batch_size) == (40, pendulum_dataset, 16)

    # -i: continue training the saved agent (the dataset comes from the YAML, loaded at learn).
    run_train([*common, "-i", str(run / "Pendulum-v1.zip"), "-n", "10", "--eval-freq", "-1", "--save-replay-buffer"])
    resumed = DRDT3.load(logs / "drdt3" / "Pendulum-v1_2" / "Pendulum-v1.zip")
    assert resumed._n_updates == 50  # 40 + 10 gradient steps on the same weights and optimizer
    # The weights continue from the zip: the first run's model loaded here (as rl-zoo's -i loads it,
    # with the run's seed) and trained for the same 10 steps ends with the resumed run's weights.
    reference = DRDT3.load(run / "Pendulum-v1.zip", env=gym.make("Pendulum-v1"), dataset=pendulum_dataset, seed=0)
    reference.learn(10)
    assert not th.equal(flat_params(resumed), flat_params(DRDT3.load(run / "Pendulum-v1.zip")))
    th.testing.assert_close(flat_params(resumed), flat_params(reference), rtol=0, atol=1e-6)

    # enjoy replays the first run; without reward feedback predict would raise on the second step.
    result = run_module(
        "sb3_drdt3.enjoy",
        ["--algo", "drdt3", "--env", "Pendulum-v1", "-f", str(logs), "--exp-id", "1", "--no-render", "-n", "50",
         "--num-threads", "1"],
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert "Episode Length 50" in result.stdout and "Mean reward" in result.stdout


# ---------------------------------------------------------------------- AntMaze / Adroit entries
@pytest.mark.parametrize(
    ("env_id", "local_id", "ref_scores"),
    [
        ("AntMaze_UMaze-v4", "local/antmaze/umaze-v0", (0.0, 1.0)),  # D4RL antmaze-umaze reference scores
        ("AdroitHandPen-v1", "local/pen/random-v0", (96.262, 3076.833)),  # D4RL pen reference scores
    ],
)
def test_robotics_entries_end_to_end(
    minari_tmp: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture,
    env_id: str,
    local_id: str,
    ref_scores: tuple[float, float],
) -> None:
    entry = load_entry("drdt3", env_id)
    env_kwargs = {**(entry.get("env_kwargs") or {}), "max_episode_steps": 100}
    eval_env_kwargs = {**(entry.get("eval_env_kwargs") or entry.get("env_kwargs") or {}), "max_episode_steps": 30}
    collect_dataset(
        gym.make(env_id, **env_kwargs), None, local_id, 200, seed=0,
        ref_min_score=ref_scores[0], ref_max_score=ref_scores[1], eval_env=gym.make(env_id, **eval_env_kwargs),
    )
    entry = shrink(entry, local_id, 20, 100, env_kwargs=env_kwargs, eval_env_kwargs=eval_env_kwargs)
    if "eval_maze" in entry:
        entry["eval_maze"] = "eval_spec"  # evaluate on the dataset's eval env spec (30-step episodes here)
    config = write_yaml(tmp_path / "e.yml", env_id, entry)
    logs = tmp_path / "logs"
    run_train(["--algo", "drdt3", "--env", env_id, "-conf", str(config), "-f", str(logs), "--eval-freq", "20",
               "--eval-episodes", "1"])

    run = logs / "drdt3" / f"{env_id}_1"
    evaluations = np.load(run / "evaluations.npz")
    np.testing.assert_array_equal(evaluations["ep_lengths"], [[30]])  # evaluated on the eval env spec
    assert (run / "best_model.zip").is_file()
    model = DRDT3.load(run / f"{env_id}.zip")
    buffer = load_trajectories(local_id)
    if isinstance(model.observation_space, gym.spaces.Dict):  # AntMaze
        check_dict_predict_equals_box_predict(model, lambda: buffer.make_env(eval_env=True))
    eval_env = model.wrap_env(buffer.make_env(eval_env=True))
    returns, _ = evaluate_policy(model, eval_env, n_eval_episodes=1, return_episode_rewards=True)
    score = buffer.normalized_score(np.mean(returns))
    minari_score = minari.get_normalized_score(minari.load_dataset(local_id), np.asarray(returns, dtype=np.float32))
    np.testing.assert_allclose(score, 100.0 * np.mean(minari_score), rtol=1e-4, atol=1e-4)
    assert np.isfinite(score)

    # enjoy replays on the eval env spec too (30-step episodes, the training env has 100).
    capsys.readouterr()
    zoo.enjoy(["--algo", "drdt3", "--env", env_id, "-f", str(logs), "--no-render", "-n", "30", "--num-threads", "1"])
    assert "Episode Length 30" in capsys.readouterr().out


# ---------------------------------------------------------------------- -optimize with several workers
def optimize_config(tmp_path: Path) -> Path:
    space = {"batch_size": [16, 32], "context_len": [2, 4], "embed_dim": [16, 32], "n_diffusion_steps": [2, 3]}
    return write_yaml(tmp_path / "opt.yml", "Pendulum-v1", pendulum_entry(n_timesteps=30, search_space=space))


def run_workers(storage: str, study_name: str, config: Path, tmp_path: Path, n_workers: int = 2) -> None:
    """``n_workers`` parallel ``-optimize`` processes on one study, two trials each."""
    env = subprocess_env()
    workers = []
    for i in range(n_workers):
        args = [
            "--algo", "drdt3", "--env", "Pendulum-v1", "-conf", str(config), "-optimize",
            "--storage", storage, "--study-name", study_name, "--n-trials", "2", "--n-evaluations", "1",
            "--eval-episodes", "1", "--no-optim-plots", "--seed", str(i + 1), "--num-threads", "1",
            "-f", str(tmp_path / f"worker{i}"),
        ]  # fmt: skip
        workers.append(
            subprocess.Popen(
                [sys.executable, "-m", "sb3_drdt3.train", *args],
                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, cwd=os.getcwd(),
            )
        )
    outputs = [worker.communicate(timeout=170)[0] for worker in workers]
    for worker, output in zip(workers, outputs):
        assert worker.returncode == 0, output[-4000:]
        assert "Number of finished trials" in output


def check_study(study: optuna.Study, n_trials: int) -> None:
    trials = study.get_trials(deepcopy=False)
    assert len(trials) == n_trials
    assert sorted(t.number for t in trials) == list(range(n_trials))  # distinct, none lost
    assert all(t.state in (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED) for t in trials)
    assert any(t.state == optuna.trial.TrialState.COMPLETE for t in trials)


def test_optimize_two_workers_journal_file_and_trial_id(pendulum_dataset: str, tmp_path: Path) -> None:
    config = optimize_config(tmp_path)
    journal = tmp_path / "optuna" / "study.log"  # rl-zoo opens a ".log" path as a JournalFileBackend
    journal.parent.mkdir()
    storage = optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(str(journal)))
    optuna.create_study(storage=storage, study_name="drdt3-journal", direction="maximize")
    run_workers(str(journal), "drdt3-journal", config, tmp_path)
    study = optuna.load_study(storage=storage, study_name="drdt3-journal")
    check_study(study, 4)

    # --trial-id: train with trial 0's hyperparameters (the converter maps them to constructor kwargs).
    params = study.trials[0].params
    logs = tmp_path / "logs"
    run_train(["--algo", "drdt3", "--env", "Pendulum-v1", "-conf", str(config), "-f", str(logs), "-n", "5",
               "--eval-freq", "-1", "--storage", str(journal), "--study-name", "drdt3-journal", "--trial-id", "0"])
    saved = dict(yaml.load((logs / "drdt3" / "Pendulum-v1_1" / "Pendulum-v1" / "config.yml").read_text(),
                           Loader=yaml.UnsafeLoader))
    for name in ("batch_size", "context_len", "n_diffusion_steps", "learning_rate", "dt3_loss_coef", "rtg_scale_factor"):
        assert saved[name] == params[name], name
    assert saved["target_return"] is None  # eta sets the target
    assert saved["policy_kwargs"] == {**pendulum_entry()["policy_kwargs"], "embed_dim": params["embed_dim"]}
    model = DRDT3.load(logs / "drdt3" / "Pendulum-v1_1" / "Pendulum-v1.zip")
    assert (model.batch_size, model.context_len, model.policy.embed_dim) == (
        params["batch_size"], params["context_len"], params["embed_dim"]
    )


@pytest.mark.parametrize("algo", ["dt3", "dt"])
def test_optimize_the_presets_without_a_refiner(
    algo: str, pendulum_dataset: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``--algo dt3`` / ``--algo dt -optimize``: their sampler runs, searches no refiner parameter (zeta,
    N), and the trial's model is the preset with the sampled values."""
    built: list[DRDT3] = []

    class Recording(zoo.OFFLINE_ALGOS[algo]):  # the preset, remembering the models it builds
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            built.append(self)

    monkeypatch.setitem(zoo.OFFLINE_ALGOS, algo, Recording)
    journal = tmp_path / "study.log"
    storage = optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(str(journal)))
    optuna.create_study(storage=storage, study_name=algo, direction="maximize")
    run_train(["--algo", algo, "--env", "Pendulum-v1", "-conf", str(optimize_config(tmp_path)), "-optimize",
               "--storage", str(journal), "--study-name", algo, "--n-trials", "1", "--n-evaluations", "1",
               "--eval-episodes", "1", "--no-optim-plots", "-f", str(tmp_path / "logs")])
    (trial,) = optuna.load_study(storage=storage, study_name=algo).trials
    assert trial.state == optuna.trial.TrialState.COMPLETE
    assert set(trial.params) == {"learning_rate", "batch_size", "context_len", "embed_dim", "rtg_scale_factor"}
    (model,) = built
    assert model.policy.refiner is None
    assert model.policy.sequence_model == ("gpt" if algo == "dt" else "attention_ttt")
    assert model.dt3_loss == ("l2" if algo == "dt" else "l1") and model.num_timesteps == 30
    assert (model.batch_size, model.context_len, model.policy.embed_dim, model.rtg_scale_factor) == (
        trial.params["batch_size"], trial.params["context_len"], trial.params["embed_dim"],
        trial.params["rtg_scale_factor"],
    )
    assert model.learning_rate == pytest.approx(trial.params["learning_rate"])


def test_optimize_stops_on_a_dataset_error_instead_of_pruning_every_trial(
    pendulum_dataset: str, tmp_path: Path
) -> None:
    """rl-zoo turns a ValueError from learn into a pruned trial; a dataset that cannot load is not a bad trial."""
    entry = pendulum_entry(n_timesteps=30, search_space={"batch_size": [16, 32]})
    entry["dataset"] = "test/pendulum/missing-v0"
    config = write_yaml(tmp_path / "missing.yml", "Pendulum-v1", entry)
    journal = tmp_path / "study.log"
    storage = optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(str(journal)))
    optuna.create_study(storage=storage, study_name="missing", direction="maximize")
    with pytest.raises(DatasetError, match="missing-v0"):
        run_train(["--algo", "drdt3", "--env", "Pendulum-v1", "-conf", str(config), "-optimize",
                   "--storage", str(journal), "--study-name", "missing", "--n-trials", "3", "--n-evaluations", "1",
                   "--eval-episodes", "1", "--no-optim-plots", "-f", str(tmp_path / "logs")])
    states = [t.state for t in optuna.load_study(storage=storage, study_name="missing").trials]
    assert states == [optuna.trial.TrialState.FAIL]  # one trial, failed; not three pruned


@pytest.fixture(scope="module")
def postgres_url() -> Iterator[str]:
    """DRDT3_TEST_POSTGRES_URL, else a throwaway local server (Unix socket only, trust authentication,
    in a temporary folder; as the ``postgres`` user when the tests run as root), stopped afterwards."""
    if POSTGRES_URL:
        yield POSTGRES_URL
        return
    initdb, pg_ctl = shutil.which("initdb"), shutil.which("pg_ctl")
    if not (initdb and pg_ctl):
        pytest.skip("DRDT3_TEST_POSTGRES_URL not set and no PostgreSQL server binaries (initdb, pg_ctl) found")
    prefix: list[str] = []
    base = Path(tempfile.mkdtemp(prefix="drdt3-pg-"))  # not under pytest's root-only tmp folders
    if os.geteuid() == 0:  # initdb refuses to run as root
        runuser = shutil.which("runuser")
        try:
            user = pwd.getpwnam("postgres")
        except KeyError:
            user = None
        if runuser is None or user is None:
            shutil.rmtree(base)
            pytest.skip("running as root without a 'postgres' user (or runuser) to start a PostgreSQL server")
        prefix = [runuser, "-u", "postgres", "--"]
        os.chown(base, user.pw_uid, user.pw_gid)
    data, socket_dir = base / "data", base
    with socketlib.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    run = dict(check=True, capture_output=True, text=True, timeout=120)
    try:
        subprocess.run([*prefix, initdb, "-D", str(data), "-A", "trust", "-U", "drdt3", "-E", "UTF8", "--no-sync"], **run)
        options = f"-p {port} -k {socket_dir} -c listen_addresses='' -c fsync=off"
        subprocess.run([*prefix, pg_ctl, "-D", str(data), "-l", str(base / "server.log"), "-o", options, "-w", "start"], **run)
    except (subprocess.CalledProcessError, subprocess.TimeoutExpired) as error:
        subprocess.run([*prefix, pg_ctl, "-D", str(data), "-m", "immediate", "stop"], capture_output=True, timeout=60)
        shutil.rmtree(base, ignore_errors=True)
        pytest.skip(f"could not start a local PostgreSQL server: {str(error.stderr or error)[-500:]}")
    try:
        yield f"postgresql+psycopg2://drdt3@/postgres?host={socket_dir}&port={port}"
    finally:
        subprocess.run([*prefix, pg_ctl, "-D", str(data), "-m", "immediate", "-w", "stop"], capture_output=True, timeout=60)
        shutil.rmtree(base, ignore_errors=True)


def test_optimize_two_workers_postgres(pendulum_dataset: str, tmp_path: Path, postgres_url: str) -> None:
    study_name = f"drdt3-{uuid.uuid4().hex[:12]}"
    optuna.create_study(storage=postgres_url, study_name=study_name, direction="maximize")
    try:
        run_workers(postgres_url, study_name, optimize_config(tmp_path), tmp_path)
        check_study(optuna.load_study(storage=postgres_url, study_name=study_name), 4)
    finally:
        optuna.delete_study(storage=postgres_url, study_name=study_name)


# ---------------------------------------------------------------------- enjoy: a run folder's wrappers
def test_enjoy_refuses_a_config_wrapper_that_is_not_a_wrapper_class(tmp_path: Path) -> None:
    """rl-zoo's create_test_env imports what config.yml names as env_wrapper and calls it with the file's
    kwargs: ``pydoc.pipepager`` there would run a shell command. Only wrapper classes pass, and a module
    outside the wrapper packages is not even imported."""
    marker = tmp_path / "ran"
    called = []
    create = zoo._offline_test_env(lambda env_id, **kwargs: called.append(kwargs) or DummyVecEnv([lambda: gym.make(env_id)]), None)
    evil = [
        {"env_wrapper": [{"pydoc.pipepager": {"cmd": f"echo x > {marker}"}}]},
        {"env_wrapper": "os.system"},
        {"env_wrapper": "antigravity.Anything"},  # (importing it would open a browser)
        {"vec_env_wrapper": "gymnasium.wrappers.TimeLimit"},  # a gym.Wrapper is not a VecEnvWrapper
        {"env_wrapper": "sb3_drdt3.wrappers.VecRewardFeedback"},  # and the other way round
    ]
    for hyperparams in evil:
        with pytest.raises(ValueError, match="not a (Wrapper|VecEnvWrapper) class"):
            create("Pendulum-v1", hyperparams=dict(hyperparams), stats_path=str(tmp_path))
    assert not called and not marker.exists() and "antigravity" not in sys.modules
    # what DRDT3's own runs write, and rl-zoo's usual wrappers, pass on to rl-zoo
    create("Pendulum-v1", hyperparams={"vec_env_wrapper": "sb3_drdt3.wrappers.VecRewardFeedback",
                                       "env_wrapper": [{"gymnasium.wrappers.TimeLimit": {"max_episode_steps": 5}},
                                                       "gymnasium.wrappers.ClipAction"]},
           stats_path=str(tmp_path))
    assert len(called) == 1
