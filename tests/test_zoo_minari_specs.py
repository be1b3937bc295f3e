"""AntMaze and Adroit YAML entries against tiny local Minari datasets with the real datasets' specs.

The datasets are written directly (``sb3_drdt3.data._minari.write_dataset``, i.e.
``minari.create_dataset_from_buffers``) with the env specs of Minari's generation scripts
(minari-dataset-generation-scripts): a continuing-task AntMaze_UMaze-v4 on the data's map with
700-step episodes, 200-step AdroitHandPen-v1, 300-step AdroitHandDoor-v1. Observations and actions
are random; the rewards are chosen so that every expected value (best return, target) is computed
here by hand. No env is stepped, and each model is trained for one gradient step.
"""

from __future__ import annotations

import argparse
import copy
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
import yaml
from gymnasium import spaces
from gymnasium.envs.registration import EnvSpec
from minari.data_collector import EpisodeBuffer
from stable_baselines3.common.callbacks import EvalCallback

from sb3_drdt3 import zoo
from sb3_drdt3.data._minari import write_dataset
from sb3_drdt3.evaluation import reference_scores

th.set_num_threads(1)
zoo.register_envs()
REPO = Path(__file__).resolve().parent.parent
HYPERPARAMS = REPO / "zoo_hyperparams"
PAPER_FILES = ("drdt3", "dt3", "dt")
# scripts/antmaze/create_antmaze_dataset.py: the umaze map the data was collected on, and
# EVAL_ENV_MAPS["umaze"], the dataset's eval_env_spec map.
DATA_MAP = [[1, 1, 1, 1, 1], [1, "g", 0, 0, 1], [1, 1, 1, 0, 1], [1, "r", 0, 0, 1], [1, 1, 1, 1, 1]]
EVAL_MAP = [[1, 1, 1, 1, 1], [1, 0, 0, "r", 1], [1, 0, 1, 1, 1], [1, 0, 0, "g", 1], [1, 1, 1, 1, 1]]
# DT's (Chen et al. 2021) MuJoCo targets scaled by its 1000: hopper 3600 ... halfcheetah 12000.
DT_SCALED_TARGETS = (3.6, 12.0)
# Reference scores written to the tiny datasets' metadata (none of them D4RL's constants).
REF_SCORES = {"AntMaze_UMaze-v4": (2.0, 350.0), "AdroitHandPen-v1": (150.0, 6100.0),
              "AdroitHandDoor-v1": (-40.0, 4100.0)}
TINY_POLICY = {"embed_dim": 32, "n_heads": 2}


@pytest.fixture(autouse=True)
def _work_in_tmp(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Run in a temporary directory: MuJoCo writes MUJOCO_LOG.TXT into the working directory."""
    monkeypatch.chdir(tmp_path)


def load_entry(name: str, env_id: str) -> dict[str, Any]:
    return copy.deepcopy(yaml.safe_load((HYPERPARAMS / f"{name}.yml").read_text())[env_id])


def data_spec(env_id: str, **kwargs: Any) -> EnvSpec:
    """The spec ``gym.make`` gives, as the generation scripts' collection env had."""
    env = gym.make(env_id, **kwargs)
    spec = env.spec
    env.close()
    assert spec is not None
    return spec


def antmaze_specs(max_episode_steps: int = 700, eval_max_episode_steps: int | None = None) -> tuple[EnvSpec, EnvSpec]:
    """``(env_spec, eval_env_spec)`` of D4RL/antmaze/umaze-v1, as create_antmaze_dataset.py builds them."""
    spec = data_spec("AntMaze_UMaze-v4", maze_map=DATA_MAP, continuing_task=True, reset_target=False,
                     max_episode_steps=max_episode_steps)
    eval_spec = copy.deepcopy(spec)
    eval_spec.kwargs["maze_map"] = EVAL_MAP
    if eval_max_episode_steps is not None:
        eval_spec.max_episode_steps = eval_max_episode_steps
    return spec, eval_spec


def episodes(
    observation_space: spaces.Space, action_space: spaces.Box, rewards: list[np.ndarray], seed: int = 0
) -> list[EpisodeBuffer]:
    """Episodes with random observations/actions and the given rewards, each cut by its time limit."""
    rng = np.random.default_rng(seed)

    def observations(space: spaces.Space, n: int) -> Any:
        if isinstance(space, spaces.Dict):
            return {key: observations(sub, n) for key, sub in space.spaces.items()}
        return rng.normal(size=(n, *space.shape)).astype(space.dtype)

    out = []
    for i, episode_rewards in enumerate(rewards):
        length = len(episode_rewards)
        truncations = np.zeros(length, dtype=bool)
        truncations[-1] = True
        out.append(EpisodeBuffer(
            id=i, seed=seed + i, observations=observations(observation_space, length + 1),
            actions=rng.uniform(action_space.low, action_space.high, (length, *action_space.shape)).astype(np.float32),
            rewards=np.asarray(episode_rewards, dtype=np.float64), terminations=np.zeros(length, dtype=bool),
            truncations=truncations,
        ))
    return out


def write(
    dataset_id: str,
    env_id: str,
    rewards: list[np.ndarray],
    env_spec: EnvSpec | None,
    eval_spec: EnvSpec | None = None,
    ref_scores: tuple[float, float] | None = None,
) -> None:
    """A local Minari dataset; ``env_spec=None`` stores no spec (the spaces come from ``env_id``)."""
    env = gym.make(env_spec if env_spec is not None else env_id)
    obs_space, act_space = env.observation_space, env.action_space
    env.close()
    low, high = ref_scores if ref_scores is not None else (None, None)
    write_dataset(
        dataset_id, episodes(obs_space, act_space, rewards), env=env_spec, observation_space=obs_space,
        action_space=act_space, eval_env=eval_spec, ref_min_score=low, ref_max_score=high,
    )


def tiny(entry: dict[str, Any], dataset_id: str, **overrides: Any) -> dict[str, Any]:
    """The entry, unchanged but for its dataset and a one-step, 32-wide model."""
    entry = copy.deepcopy(entry)
    entry.update(dataset=dataset_id, n_timesteps=1, batch_size=8, warmup_steps=1,
                 policy_kwargs={**entry["policy_kwargs"], **TINY_POLICY})
    entry.update(overrides)
    return entry


def setup(name: str, env_id: str, entry: dict[str, Any], tmp_path: Path, **kwargs: Any) -> tuple[Any, Any]:
    """``(manager, model)`` of rl-zoo's set-up for ``entry`` (an EvalCallback that never runs)."""
    zoo.register()
    config = tmp_path / f"{name}.yml"
    config.write_text(yaml.safe_dump({env_id: entry}))
    manager = zoo.OfflineExperimentManager(
        argparse.Namespace(env_kwargs=None), name, env_id, str(tmp_path / "logs"), config=str(config),
        eval_freq=10**6, **kwargs,
    )
    model, _ = manager.setup_experiment()
    return manager, model


def max_steps(venv: Any) -> int:
    return venv.get_attr("spec")[0].max_episode_steps


def eval_env(manager: Any) -> Any:
    (callback,) = [cb for cb in manager.callbacks if isinstance(cb, EvalCallback)]
    return callback.eval_env


def saved_config(manager: Any) -> dict[str, Any]:
    return dict(yaml.load((Path(manager.params_path) / "config.yml").read_text(), Loader=yaml.UnsafeLoader))


# ---------------------------------------------------------------------- AntMaze
@pytest.mark.parametrize("name", PAPER_FILES)
def test_antmaze_entry_follows_the_continuing_task_dataset(minari_tmp: Path, tmp_path: Path, name: str) -> None:
    spec, eval_spec = antmaze_specs()
    assert spec.max_episode_steps == 700 and spec.kwargs["continuing_task"] and not spec.kwargs["reset_target"]
    # Continuing task: reward 1 on every step from reaching the goal (at step s) to the 700-step limit.
    reach = [250, 140, 70]
    rewards = [np.r_[np.zeros(s), np.ones(700 - s)] for s in reach]
    best = max(700 - s for s in reach)  # 630
    write("local/antmaze/umaze-v1", "AntMaze_UMaze-v4", rewards, spec, eval_spec, REF_SCORES["AntMaze_UMaze-v4"])

    entry = load_entry(name, "AntMaze_UMaze-v4")
    assert entry["target_return"] is None  # the paper's rule, not CORL's 1.0
    manager, model = setup(name, "AntMaze_UMaze-v4", tiny(entry, "local/antmaze/umaze-v1"), tmp_path)
    assert manager.resolved_envs.env_source == "dataset local/antmaze/umaze-v1 env_spec"
    assert max_steps(model.env) == 700 and max_steps(eval_env(manager)) == 700
    model.learn(1)
    eta = entry["rtg_scale_factor"]
    assert model.target_return == pytest.approx(eta * best)
    assert model.policy.return_scale == entry["return_scale"]
    # The scaled target, and the largest return 700 steps allow, sit where DT's MuJoCo targets do.
    low, high = DT_SCALED_TARGETS
    assert low <= model.target_return / model.return_scale <= high
    assert spec.max_episode_steps * 1.0 / model.return_scale <= high
    assert (model.ref_min_score, model.ref_max_score) == REF_SCORES["AntMaze_UMaze-v4"]
    assert reference_scores(model)[2] == "dataset reference scores"


def test_umaze_eval_maze_default_is_the_data_layout(minari_tmp: Path, tmp_path: Path) -> None:
    for name in PAPER_FILES:
        entry = load_entry(name, "AntMaze_UMaze-v4")
        assert entry["eval_maze"] == "data", name
        assert entry["env_from_dataset"] is True, name
        # The fallback copies are the generation script's maps.
        assert entry["env_kwargs"]["maze_map"] == DATA_MAP and entry["eval_env_kwargs"]["maze_map"] == EVAL_MAP
    # As documented: Minari's eval maze is the data's maze turned by 180 degrees.
    assert np.array_equal(np.rot90(np.array(DATA_MAP, dtype=object), 2), np.array(EVAL_MAP, dtype=object))
    readme = " ".join((REPO / "README.md").read_text().split())  # (the README's claims, checked above)
    assert "`eval_maze` picks the evaluation maze: `data` (the shipped default) is the maze the data was" in readme
    assert "`eval_spec` is Minari's `eval_env_spec`, for umaze D4RL's mirrored \"eval\" maze (the data's layout " \
           "turned by 180 degrees" in readme

    spec, eval_spec = antmaze_specs(eval_max_episode_steps=50)
    write("local/antmaze/umaze-v1", "AntMaze_UMaze-v4", [np.ones(700)], spec, eval_spec)
    entry = tiny(load_entry("drdt3", "AntMaze_UMaze-v4"), "local/antmaze/umaze-v1")
    manager, _ = setup("drdt3", "AntMaze_UMaze-v4", entry, tmp_path)
    evaluation = eval_env(manager)
    assert evaluation.get_attr("spec")[0].kwargs["maze_map"] == DATA_MAP
    assert max_steps(evaluation) == 700  # the data's spec, not the eval spec's 50
    saved = saved_config(manager)
    assert saved["eval_maze"] == "data" and saved["eval_env_kwargs"]["maze_map"] == DATA_MAP
    assert "eval_maze: data" in saved["dataset_envs"]["eval_env"]
    assert saved["dataset_envs"]["reference_scores"] is None  # this dataset stores none


def test_eval_maze_eval_spec_uses_the_datasets_eval_env_spec(minari_tmp: Path, tmp_path: Path) -> None:
    spec, eval_spec = antmaze_specs(eval_max_episode_steps=50)
    write("local/antmaze/umaze-v1", "AntMaze_UMaze-v4", [np.ones(700)], spec, eval_spec, (0.0, 300.0))
    entry = tiny(load_entry("dt", "AntMaze_UMaze-v4"), "local/antmaze/umaze-v1")
    # -params eval_maze:"'eval_spec'" (rl-zoo's custom hyperparameters)
    manager, model = setup("dt", "AntMaze_UMaze-v4", entry, tmp_path, hyperparams={"eval_maze": "eval_spec"})
    evaluation = eval_env(manager)
    assert evaluation.get_attr("spec")[0].kwargs["maze_map"] == EVAL_MAP
    assert max_steps(evaluation) == 50  # read from the dataset's eval_env_spec (the YAML's copy has none)
    assert model.env.get_attr("spec")[0].kwargs["maze_map"] == DATA_MAP  # training env: the data's maze
    saved = saved_config(manager)
    assert saved["eval_maze"] == "eval_spec" and saved["eval_env_kwargs"]["maze_map"] == EVAL_MAP
    assert saved["dataset_envs"]["eval_env"] == "dataset local/antmaze/umaze-v1 eval_env_spec"
    assert saved["dataset_envs"]["reference_scores"] == [0.0, 300.0]


def test_eval_maze_errors() -> None:
    with pytest.raises(ValueError, match="eval_maze must be one of"):
        zoo.resolve_envs({"eval_maze": "mirrored"}, "AntMaze_UMaze-v4")
    with pytest.raises(ValueError, match="no eval_env_kwargs"):
        zoo.resolve_envs({"eval_maze": "eval_spec", "env_kwargs": {"continuing_task": True}}, "AntMaze_UMaze-v4")


def test_eval_maze_alone_reads_the_dataset_specs(minari_tmp: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``eval_maze`` without ``env_from_dataset``: training on the YAML's env, evaluation from the dataset."""
    spec, eval_spec = antmaze_specs(eval_max_episode_steps=50)
    write("local/antmaze/umaze-v1", "AntMaze_UMaze-v4", [np.ones(700)], spec, eval_spec)
    yaml_kwargs = {"maze_map": EVAL_MAP, "continuing_task": False, "max_episode_steps": 90}
    entry = {"dataset": "local/antmaze/umaze-v1", "env_kwargs": yaml_kwargs}

    resolved = zoo.resolve_envs({**entry, "eval_maze": "eval_spec"}, "AntMaze_UMaze-v4", {"reset_target": True})
    assert resolved.env_kwargs == {**yaml_kwargs, "reset_target": True}  # training: the YAML's, --env-kwargs on top
    assert resolved.eval_env_kwargs == {**dict(eval_spec.kwargs), "max_episode_steps": 50, "reset_target": True}
    assert resolved.eval_source == "dataset local/antmaze/umaze-v1 eval_env_spec"

    resolved = zoo.resolve_envs({**entry, "eval_maze": "data"}, "AntMaze_UMaze-v4")
    assert resolved.env_kwargs == yaml_kwargs
    assert resolved.eval_env_kwargs == {**dict(spec.kwargs), "max_episode_steps": 700}  # the data's maze
    assert resolved.eval_env_kwargs["maze_map"] == DATA_MAP

    # No eval_maze and no env_from_dataset: rl-zoo's rule, the dataset's metadata unread.
    resolved = zoo.resolve_envs(entry, "AntMaze_UMaze-v4")
    assert resolved.env_kwargs == resolved.eval_env_kwargs == yaml_kwargs

    # A dataset directory written with "~" is read (as load_trajectories reads it), not "missing".
    monkeypatch.setenv("HOME", str(minari_tmp))
    found = zoo.read_dataset_spec("~/local/antmaze/umaze-v1")
    assert found is not None and found.found and found.eval_env_spec is not None
    assert found.eval_env_spec.kwargs["maze_map"] == EVAL_MAP
    resolved = zoo.resolve_envs({"dataset": "~/local/antmaze/umaze-v1", "env_from_dataset": True}, "AntMaze_UMaze-v4")
    assert resolved.env_kwargs == {**dict(spec.kwargs), "max_episode_steps": 700}


# ---------------------------------------------------------------------- Adroit
@pytest.mark.parametrize("name", PAPER_FILES)
@pytest.mark.parametrize(
    ("env_id", "spec_steps", "lengths"),
    [
        ("AdroitHandPen-v1", 200, [200, 200, 200]),  # Minari pen v2: 200-step episodes (D4RL's had 100)
        ("AdroitHandDoor-v1", 300, [300, 262, 281]),  # door human v2: a 300-step limit, demos of 250-300
    ],
)
def test_adroit_entry_follows_the_dataset(
    minari_tmp: Path, tmp_path: Path, name: str, env_id: str, spec_steps: int, lengths: list[int]
) -> None:
    spec = data_spec(env_id, max_episode_steps=spec_steps)
    rng = np.random.default_rng(1)
    rewards = [rng.normal(8.0, 5.0, size=n).astype(np.float32) for n in lengths]
    best = max(float(np.sum(r, dtype=np.float64)) for r in rewards)
    write("local/adroit/human-v2", env_id, rewards, spec, None, REF_SCORES[env_id])

    entry = load_entry(name, env_id)
    assert entry["target_return"] is None  # not CORL's 100/200-step D4RL targets
    manager, model = setup(name, env_id, tiny(entry, "local/adroit/human-v2"), tmp_path)
    assert manager.resolved_envs.env_source == "dataset local/adroit/human-v2 env_spec"
    assert max_steps(model.env) == spec_steps and max_steps(eval_env(manager)) == spec_steps
    model.learn(1)
    assert model.target_return == pytest.approx(entry["rtg_scale_factor"] * best, rel=1e-6)
    assert model.policy.return_scale == entry["return_scale"]
    assert (model.ref_min_score, model.ref_max_score) == REF_SCORES[env_id]
    assert reference_scores(model) == (*REF_SCORES[env_id], "dataset reference scores")
    assert saved_config(manager)["dataset_envs"]["reference_scores"] == list(REF_SCORES[env_id])


# ---------------------------------------------------------------------- reading the spec, falling back
@pytest.mark.parametrize(
    ("env_id", "spec_steps"),
    [("AntMaze_UMaze-v4", 120), ("AdroitHandPen-v1", 100), ("AdroitHandDoor-v1", 200)],
)
def test_episode_length_is_read_from_the_dataset_spec(
    minari_tmp: Path, tmp_path: Path, capsys: pytest.CaptureFixture, env_id: str, spec_steps: int
) -> None:
    """Lengths that neither the registered env (700 / 200 / 200) nor the YAML's fallback (- / 200 / 300) have."""
    kwargs = {"maze_map": DATA_MAP, "continuing_task": True, "reset_target": False} if "Maze" in env_id else {}
    spec = data_spec(env_id, max_episode_steps=spec_steps, **kwargs)
    write("local/spec/test-v0", env_id, [np.ones(spec_steps), np.zeros(spec_steps)], spec)
    entry = tiny(load_entry("drdt3", env_id), "local/spec/test-v0")
    if "Maze" not in env_id:
        assert entry["env_kwargs"]["max_episode_steps"] != spec_steps
    manager, model = setup("drdt3", env_id, entry, tmp_path)
    assert max_steps(model.env) == spec_steps and max_steps(eval_env(manager)) == spec_steps
    out = capsys.readouterr().out
    assert f"env_spec: {env_id}, max_episode_steps={spec_steps}" in out
    assert "stores no reference scores" in out

    # --env-kwargs go on top of the dataset's spec.
    resolved = zoo.resolve_envs(entry, env_id, {"max_episode_steps": 7})
    assert resolved.env_kwargs == {**dict(spec.kwargs), "max_episode_steps": 7}
    assert resolved.eval_env_kwargs["max_episode_steps"] == 7


def test_falls_back_to_the_yaml_with_a_note(minari_tmp: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    # A door dataset without env spec nor reference scores: the YAML's 300-step fallback, raw returns.
    rewards = [np.full(30, 2.0), np.full(20, 1.0)]
    write("local/door/nospec-v0", "AdroitHandDoor-v1", rewards, None)
    entry = tiny(load_entry("drdt3", "AdroitHandDoor-v1"), "local/door/nospec-v0")
    manager, model = setup("drdt3", "AdroitHandDoor-v1", entry, tmp_path)
    assert max_steps(model.env) == max_steps(eval_env(manager)) == 300
    out = capsys.readouterr().out
    assert "stores no env_spec, so the training env uses the YAML's env_kwargs" in out
    assert "stores no reference scores" in out
    model.learn(1)
    assert model.target_return == pytest.approx(60.0)  # eta 1 x the best return, 30 x 2
    assert reference_scores(model)[:2] == (None, None)
    assert saved_config(manager)["dataset_envs"]["env"] == "YAML env_kwargs"

    # A dataset missing from the local store: the YAML's kwargs, and a note saying so.
    entry = load_entry("drdt3", "AntMaze_UMaze-v4")
    resolved = zoo.resolve_envs({**entry, "dataset": "local/antmaze/missing-v0"}, "AntMaze_UMaze-v4")
    assert resolved.env_kwargs == entry["env_kwargs"] and resolved.eval_env_kwargs == entry["env_kwargs"]
    assert any("is not in the local Minari store" in note for note in resolved.notes)
    assert zoo.read_dataset_spec("local/antmaze/missing-v0") == zoo.DatasetSpec("local/antmaze/missing-v0", False)
