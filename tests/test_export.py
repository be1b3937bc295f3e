"""ONNX export (:mod:`sb3_drdt3.export`) against the torch model it was exported from.

The independent reference is always the torch model: ``model.predict(deterministic=True)`` over whole
MuJoCo episodes (InvertedPendulum-v5, whose action bounds of +-3 make the action scaling visible,
and an AntMaze-shaped Dict wrapper of Hopper-v5), and ``policy.act`` with the sampler's own draws
for the stochastic graph. Models are tiny and trained a few dozen steps on a dataset built here.
Three graphs are exported (about 10 s each): DRDT3 deterministic, DRDT3 saved + loaded + stochastic,
and DT (no refiner) with Dict observations.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import gymnasium as gym
import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_drdt3 import DRDT3, DT
from sb3_drdt3.data import flatten_observation
from sb3_drdt3.export import (
    INPUT_NAMES,
    METADATA_KEY,
    OUTPUT_NAMES,
    OnnxSeqPolicy,
    export_onnx,
    read_metadata,
)

th.set_num_threads(1)
ATOL = 1e-5
TINY = dict(embed_dim=16, n_heads=2, dropout=0.1)  # dropout > 0: the export must be in eval mode
TRAIN = dict(batch_size=16, context_len=4, warmup_steps=1, learning_rate=1e-3, seed=0, return_scale=10.0)
GOAL = np.array([1.0, -0.5])


class GoalDict(gym.ObservationWrapper):
    """AntMaze-shaped observations: ``observation``, ``achieved_goal`` (the first two coordinates)
    and ``desired_goal`` (fixed), declared in an order unlike the flattening order."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        box = env.observation_space
        goal = spaces.Box(-np.inf, np.inf, (2,), np.float64)
        self.observation_space = spaces.Dict(
            {"achieved_goal": goal, "observation": box, "desired_goal": goal}
        )

    def observation(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        return {"observation": obs, "achieved_goal": obs[:2].copy(), "desired_goal": GOAL.copy()}


def pendulum() -> gym.Env:
    return gym.make("InvertedPendulum-v5")


def hopper_goal() -> gym.Env:
    return GoalDict(gym.make("Hopper-v5"))


def random_episodes(make_env, n_episodes: int, max_len: int, seed: int = 0) -> list[dict]:
    """Uniform-random-action episodes (terminated or truncated at ``max_len``); Dict observations are
    stored as dicts of arrays."""
    env = make_env()
    rng = np.random.default_rng(seed)
    low, high = env.action_space.low, env.action_space.high
    episodes = []
    for i in range(n_episodes):
        obs, _ = env.reset(seed=seed + i)
        observations, actions, rewards, terminated = [obs], [], [], False
        for _ in range(max_len):
            action = rng.uniform(low, high).astype(np.float32)
            obs, reward, terminated, truncated, _ = env.step(action)
            observations.append(obs)
            actions.append(action)
            rewards.append(reward)
            if terminated or truncated:
                break
        n = len(actions)
        if isinstance(observations[0], dict):
            stacked = {key: np.array([o[key] for o in observations]) for key in observations[0]}
        else:
            stacked = np.array(observations)
        last = np.eye(n, dtype=bool)[-1]
        episodes.append(
            dict(observations=stacked, actions=np.array(actions), rewards=np.array(rewards),
                 terminations=last & terminated, truncations=last & (not terminated))
        )
    env.close()
    return episodes


@pytest.fixture(scope="module")
def drdt3() -> DRDT3:
    model = DRDT3("MlpSeqPolicy", pendulum(), dataset=random_episodes(pendulum, 10, 30), n_diffusion_steps=3,
                  policy_kwargs=TINY, **TRAIN)
    model.learn(30)
    return model


@pytest.fixture(scope="module")
def drdt3_onnx(drdt3: DRDT3, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return export_onnx(drdt3, tmp_path_factory.mktemp("onnx") / "drdt3.onnx")


@pytest.fixture(scope="module")
def stochastic_onnx(drdt3: DRDT3, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The stochastic graph of ``drdt3`` saved and loaded again."""
    folder = tmp_path_factory.mktemp("stochastic")
    drdt3.save(folder / "model.zip")
    loaded = DRDT3.load(folder / "model.zip", device="cpu")
    return export_onnx(loaded, folder / "stochastic.onnx", deterministic=False)


@pytest.fixture(scope="module")
def dt_dict() -> DT:
    model = DT("MultiInputSeqPolicy", hopper_goal(), dataset=random_episodes(hopper_goal, 10, 25), policy_kwargs=TINY,
               **TRAIN)
    model.learn(30)
    return model


def assert_same_context(onnx_state, torch_state) -> None:
    for name, a, b in zip(("states", "actions", "returns_to_go", "timesteps", "lengths"), onnx_state, torch_state):
        assert a.dtype == b.dtype and a.shape == b.shape, name
        np.testing.assert_allclose(a, b, rtol=0, atol=ATOL if name == "actions" else 0, err_msg=name)


def run_vec_episodes(model, policy: OnnxSeqPolicy, make_env, n_envs: int, n_ends: int, max_steps: int = 300) -> int:
    """Step ``n_envs`` envs (with the model's reward feedback) with the torch model's actions until
    ``n_ends`` episodes ended, checking the ONNX policy's actions and context at every step.
    Returns the number of steps at which some but not all envs started an episode."""
    venv = model.wrap_env(DummyVecEnv([make_env] * n_envs))
    venv.seed(3)
    obs = venv.reset()
    start = np.ones(n_envs, dtype=bool)
    torch_state = onnx_state = None
    ends = mixed = 0
    for _ in range(max_steps):
        expected, torch_state = model.predict(obs, torch_state, start, deterministic=True)
        got, onnx_state = policy.predict(obs, onnx_state, start, deterministic=True)  # rewards from the tags
        assert got.shape == expected.shape == (n_envs, *model.action_space.shape) and got.dtype == np.float32
        np.testing.assert_allclose(got, expected, rtol=0, atol=ATOL)
        assert_same_context(onnx_state, torch_state)
        obs, _, start, _ = venv.step(expected)
        ends += int(start.sum())
        mixed += int(start.any() and not start.all())
        if ends >= n_ends:
            break
    assert ends >= n_ends, f"only {ends} episodes ended in {max_steps} steps"
    venv.close()
    return mixed


# ---------------------------------------------------------------------- whole episodes
def test_one_env_episodes_match_torch_predict(drdt3: DRDT3, drdt3_onnx: Path) -> None:
    """A hand-written loop on one unbatched gym env, rewards passed by hand (the README's loop)."""
    policy = OnnxSeqPolicy(drdt3_onnx, num_threads=1)
    env = pendulum()
    obs, _ = env.reset(seed=5)
    torch_state = onnx_state = None
    start, reward, ends, steps = True, 0.0, 0, 0
    longest = 0
    while ends < 3 and steps < 400:
        expected, torch_state = drdt3.predict(obs, torch_state, np.array([start]), True, rewards=np.array([reward]))
        got, onnx_state = policy.predict(obs, onnx_state, np.array([start]), deterministic=True,
                                         rewards=np.array([reward]))
        assert got.shape == expected.shape == (1,)
        np.testing.assert_allclose(got, expected, rtol=0, atol=ATOL)
        assert_same_context(onnx_state, torch_state)
        longest = max(longest, int(onnx_state.timesteps[0, -1]))
        obs, reward, terminated, truncated, _ = env.step(expected)
        steps += 1
        start = terminated or truncated
        if start:
            ends += 1
            obs, _ = env.reset()
    assert ends == 3
    assert longest >= drdt3.context_len  # the window rolled over


def test_four_env_episodes_match_torch_predict(drdt3: DRDT3, drdt3_onnx: Path) -> None:
    """A VecEnv with reward feedback (rewards read from the tagged observations), episode starts mid-batch."""
    mixed = run_vec_episodes(drdt3, OnnxSeqPolicy(drdt3_onnx, num_threads=1), pendulum, n_envs=4, n_ends=8)
    assert mixed >= 2


def test_evaluate_policy_runs_the_onnx_policy(drdt3: DRDT3, drdt3_onnx: Path) -> None:
    """SB3's evaluate_policy drives OnnxSeqPolicy like the model (rewards from the tagged observations)."""
    results = []
    for policy in (drdt3, OnnxSeqPolicy(drdt3_onnx, num_threads=1)):
        venv = drdt3.wrap_env(DummyVecEnv([lambda: Monitor(pendulum())] * 2))
        venv.seed(11)
        results.append(evaluate_policy(policy, venv, n_eval_episodes=6, return_episode_rewards=True))
    assert results[0] == results[1] and len(results[0][0]) == 6


def test_dict_observations_match_torch_predict(dt_dict: DT, tmp_path: Path) -> None:
    """DT (GPT blocks, no sampler) on AntMaze-shaped Dict observations."""
    path = export_onnx(dt_dict, tmp_path / "dt.onnx")
    policy = OnnxSeqPolicy(path, num_threads=1)
    assert policy.metadata["dict_key_order"] == [["observation"], ["desired_goal"], ["achieved_goal"]]
    assert policy.metadata["refiner"] is None and policy.metadata["sequence_model"] == "gpt"
    assert policy.observation_space == dt_dict.observation_space
    # the runtime's own flattening (no sb3_drdt3.data) against the package's
    venv = DummyVecEnv([hopper_goal] * 3)
    obs = venv.reset()
    flat, batched = policy.flatten_observation(obs)
    assert batched
    np.testing.assert_array_equal(flat, flatten_observation(obs, dt_dict.observation_space))
    np.testing.assert_array_equal(flat[:, -4:], np.concatenate([np.tile(GOAL, (3, 1)), obs["achieved_goal"]], 1).astype(np.float32))
    mixed = run_vec_episodes(dt_dict, policy, hopper_goal, n_envs=4, n_ends=6)
    assert mixed >= 1
    with pytest.raises(ValueError, match=r"missing \['desired_goal'\]"):
        policy.predict({k: v for k, v in obs.items() if k != "desired_goal"}, deterministic=True)
    with pytest.raises(ValueError, match="Dict"):
        policy.predict(obs["observation"], deterministic=True)


# ---------------------------------------------------------------------- graph and metadata
def test_graph_inputs_outputs_and_metadata(drdt3: DRDT3, drdt3_onnx: Path) -> None:
    proto = onnx.load(drdt3_onnx)
    onnx.checker.check_model(proto)
    k, obs_dim, act_dim = drdt3.context_len, 4, 1

    def dims(value_info) -> list:
        return [d.dim_param or d.dim_value for d in value_info.type.tensor_type.shape.dim]

    inputs = {i.name: i for i in proto.graph.input}
    assert list(inputs) == list(INPUT_NAMES)  # deterministic: no noise input
    assert [o.name for o in proto.graph.output] == list(OUTPUT_NAMES)
    batch = dims(inputs["states"])[0]
    assert isinstance(batch, str) and batch  # a symbolic (dynamic) batch axis shared by all
    assert dims(inputs["states"]) == [batch, k, obs_dim]
    assert dims(inputs["actions"]) == [batch, k, act_dim]
    assert dims(inputs["returns_to_go"]) == dims(inputs["timesteps"]) == dims(inputs["mask"]) == [batch, k]
    elem = {name: inputs[name].type.tensor_type.elem_type for name in INPUT_NAMES}
    assert elem == {"states": onnx.TensorProto.FLOAT, "actions": onnx.TensorProto.FLOAT,
                    "returns_to_go": onnx.TensorProto.FLOAT, "timesteps": onnx.TensorProto.INT64,
                    "mask": onnx.TensorProto.BOOL}
    assert all(dims(o) == [batch, act_dim] for o in proto.graph.output)

    meta = json.loads({p.key: p.value for p in proto.metadata_props}[METADATA_KEY])
    assert meta == read_metadata(drdt3_onnx)
    assert meta["algorithm"] == "DRDT3" and meta["context_len"] == k
    assert meta["target_return"] == float(np.float32(drdt3.target_return)) != 0
    assert meta["return_scale"] == 10.0 and meta["max_timestep"] == drdt3.policy.max_timestep
    assert meta["refiner"] == "diffusion" and meta["n_diffusion_steps"] == 3 and not meta["stochastic_graph"]
    assert meta["dict_key_order"] is None and meta["observation_leaves"] == [{"key": [], "shape": [4]}]
    assert meta["observation_space"]["low"] == ["-inf"] * 4  # JSON-safe infinities
    policy = OnnxSeqPolicy(drdt3_onnx)
    assert policy.observation_space == drdt3.observation_space and policy.action_space == drdt3.action_space
    np.testing.assert_array_equal(policy.action_high, [3.0])


def random_windows(model, batch: int, seed: int) -> dict[str, np.ndarray]:
    """Context windows in the model's input ranges, left-padded to random lengths (one row full)."""
    rng = np.random.default_rng(seed)
    k, obs_dim, act_dim = model.context_len, model.policy.obs_dim, model.policy.act_dim
    lengths = rng.integers(1, k + 1, batch)
    lengths[0] = k
    return {
        "states": rng.normal(0, 0.3, (batch, k, obs_dim)).astype(np.float32),
        "actions": rng.uniform(-1, 1, (batch, k, act_dim)).astype(np.float32),
        "returns_to_go": rng.uniform(0, float(model.target_return), (batch, k)).astype(np.float32),
        "timesteps": rng.integers(0, 60, (batch, k)).astype(np.int64),
        "mask": np.arange(k)[None, :] >= (k - lengths)[:, None],
    }


def test_saved_loaded_model_exports_the_same_graph_and_stochastic_noise_input(
    drdt3: DRDT3, drdt3_onnx: Path, stochastic_onnx: Path
) -> None:
    """save -> load -> export (stochastic): with zero noise the outputs are the original model's
    deterministic graph's; with the draws the torch sampler makes under a seed, they are its actions."""
    path = stochastic_onnx
    stochastic = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    deterministic = ort.InferenceSession(str(drdt3_onnx), providers=["CPUExecutionProvider"])
    assert [i.name for i in stochastic.get_inputs()] == [*INPUT_NAMES, "noise"]
    n, batch = 3, 6
    windows = random_windows(drdt3, batch, seed=1)
    zero = stochastic.run(None, {**windows, "noise": np.zeros((n, batch, 1), np.float32)})
    for a, b in zip(zero, deterministic.run(None, windows)):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-6)

    policy = drdt3.policy
    policy.set_training_mode(False)
    tensors = [th.as_tensor(windows[name]) for name in INPUT_NAMES]
    th.manual_seed(7)
    with th.no_grad():
        expected = policy.act(*tensors, deterministic=False).numpy()
    th.manual_seed(7)
    noise = th.randn((n, batch, 1)).numpy()  # the sampler's one draw of shape (N, B, A)
    action, scaled = stochastic.run(None, {**windows, "noise": noise})
    np.testing.assert_allclose(scaled, expected, rtol=0, atol=ATOL)
    np.testing.assert_allclose(action, np.clip(3.0 * expected, -3, 3), rtol=0, atol=3 * ATOL)
    assert np.abs(scaled - zero[1]).max() > 1e-2  # the noise matters

    onnx_policy = OnnxSeqPolicy(path, num_threads=1, seed=0)
    obs = np.random.default_rng(0).normal(0, 0.1, (batch, 4))
    first, _ = onnx_policy.predict(obs, None, np.ones(batch, bool), deterministic=True)
    np.testing.assert_allclose(first, drdt3.predict(obs, None, np.ones(batch, bool), deterministic=True)[0], atol=ATOL)
    draws = [onnx_policy.predict(obs, None, None, deterministic=False)[0] for _ in range(2)]
    assert np.abs(draws[0] - draws[1]).max() > 1e-3 and np.all(np.abs(np.array(draws)) <= 3.0)
    again = OnnxSeqPolicy(path, num_threads=1, seed=0).predict(obs, None, None, deterministic=False)[0]
    np.testing.assert_array_equal(again, draws[0])  # seeded


def test_predict_defaults_to_the_graphs_own_mode(drdt3: DRDT3, drdt3_onnx: Path, stochastic_onnx: Path) -> None:
    """A plain ``predict(obs)`` acts deterministically with a deterministic graph and stochastically
    with a stochastic one; an explicit ``deterministic=True`` on a stochastic graph is the mean path."""
    obs = np.random.default_rng(2).normal(0, 0.1, (3, 4))
    expected = drdt3.predict(obs, None, np.ones(3, bool), deterministic=True)[0]
    got, state = OnnxSeqPolicy(drdt3_onnx, num_threads=1).predict(obs)
    np.testing.assert_allclose(got, expected, rtol=0, atol=ATOL)
    assert state.lengths.tolist() == [1, 1, 1]

    default = OnnxSeqPolicy(stochastic_onnx, num_threads=1, seed=5).predict(obs)[0]
    explicit = OnnxSeqPolicy(stochastic_onnx, num_threads=1, seed=5).predict(obs, deterministic=False)[0]
    np.testing.assert_array_equal(default, explicit)  # the same seeded draws
    assert np.abs(default - expected).max() > 1e-3
    mean_path = OnnxSeqPolicy(stochastic_onnx, num_threads=1, seed=5).predict(obs, deterministic=True)[0]
    np.testing.assert_allclose(mean_path, expected, rtol=0, atol=ATOL)


# ---------------------------------------------------------------------- torch-free runtime
def test_runtime_imports_neither_torch_nor_sb3(drdt3: DRDT3, drdt3_onnx: Path, tmp_path: Path) -> None:
    env = pendulum()
    obs, _ = env.reset(seed=0)
    observations, rewards = [], [0.0]
    for _ in range(12):
        observations.append(obs)
        obs, reward, *_ = env.step(env.action_space.sample())
        rewards.append(reward)
    np.savez(tmp_path / "inputs.npz", obs=np.array(observations), rewards=np.array(rewards[:-1]))
    script = textwrap.dedent(
        f"""
        import sys
        import numpy as np
        from sb3_drdt3.export import OnnxSeqPolicy
        policy = OnnxSeqPolicy({str(drdt3_onnx)!r}, num_threads=1)
        data = np.load({str(tmp_path / "inputs.npz")!r})
        state, actions = None, []
        for t, obs in enumerate(data["obs"]):
            action, state = policy.predict(obs, state, np.array([t == 0]), deterministic=True,
                                           rewards=data["rewards"][t : t + 1])
            actions.append(action)
        np.save({str(tmp_path / "actions.npy")!r}, np.array(actions))
        heavy = sorted(m for m in sys.modules if m.split(".")[0] in ("torch", "stable_baselines3", "gymnasium"))
        print("HEAVY", heavy)
        """
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "HEAVY []" in result.stdout, result.stdout
    state, expected = None, []
    for t, o in enumerate(observations):
        action, state = drdt3.predict(o, state, np.array([t == 0]), deterministic=True, rewards=np.array([rewards[t]]))
        expected.append(action)
    np.testing.assert_allclose(np.load(tmp_path / "actions.npy"), np.array(expected), rtol=0, atol=ATOL)

    # The README's copy-alone mode: _runtime.py and context.py in one folder, sb3_drdt3 not importable.
    import shutil

    import sb3_drdt3.context
    import sb3_drdt3.export._runtime

    alone = tmp_path / "alone"
    alone.mkdir()
    for module in (sb3_drdt3.export._runtime, sb3_drdt3.context):
        shutil.copy(module.__file__, alone)
    script = script.replace("import sys\n", f"import sys\nsys.modules['sb3_drdt3'] = None\nsys.path.insert(0, {str(alone)!r})\n", 1)
    script = script.replace("from sb3_drdt3.export import OnnxSeqPolicy", "from _runtime import OnnxSeqPolicy")
    script = script.replace("actions.npy", "actions_alone.npy")
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "HEAVY []" in result.stdout, result.stdout
    np.testing.assert_allclose(np.load(tmp_path / "actions_alone.npy"), np.array(expected), rtol=0, atol=ATOL)


# ---------------------------------------------------------------------- errors
def test_export_errors(drdt3: DRDT3, drdt3_onnx: Path, monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    untrained = DRDT3("MlpSeqPolicy", pendulum(), policy_kwargs=TINY, **TRAIN)
    with pytest.raises(ValueError, match="statistics.*never initialised"):
        export_onnx(untrained, tmp_path / "x.onnx")
    with pytest.raises(TypeError, match="DRDT3 / DT3 / DT"):
        export_onnx(th.nn.Linear(2, 2), tmp_path / "x.onnx")
    # statistics but no target return: it exports (the runtime can set one) but says its episodes start at 0
    untrained.policy.set_statistics(np.zeros(4), np.ones(4))  # (InvertedPendulum: 4-D observations)
    assert untrained.target_return is None
    with pytest.warns(UserWarning, match="no target return"):
        export_onnx(untrained, tmp_path / "no_target.onnx", check=False)
    assert OnnxSeqPolicy(tmp_path / "no_target.onnx").metadata["target_return"] == 0.0
    # the post-export check: a graph that does not act like the torch policy is refused and removed
    from sb3_drdt3.export._export import ActingStep, _check_graph

    class Shifted(ActingStep):
        def forward(self, *inputs):
            action, scaled = super().forward(*inputs)
            return action, scaled + 1e-3

    drdt3.policy.set_training_mode(False)
    copied = tmp_path / "copy.onnx"
    copied.write_bytes(drdt3_onnx.read_bytes())
    _check_graph(copied, ActingStep(drdt3.policy), drdt3.policy, stochastic=False)  # passes
    with pytest.raises(RuntimeError, match="'scaled_action' differs from the torch policy"):
        _check_graph(copied, Shifted(drdt3.policy), drdt3.policy, stochastic=False)
    assert not copied.exists()
    for package in ("onnx", "onnxscript"):
        with monkeypatch.context() as patch:
            patch.setitem(sys.modules, package, None)  # as if not installed
            with pytest.raises(ImportError, match=r"pip install sb3_drdt3\[export\]"):
                export_onnx(drdt3, tmp_path / "x.onnx")
    assert not (tmp_path / "x.onnx").exists()


def test_runtime_errors(drdt3_onnx: Path, monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    policy = OnnxSeqPolicy(drdt3_onnx)
    obs = np.zeros((2, 4))
    with pytest.raises(ValueError, match=r"shape \(2, 5\).*expects \(4,\)"):
        policy.predict(np.zeros((2, 5)), deterministic=True)
    _, state = policy.predict(obs, None, None, deterministic=True)
    with pytest.raises(ValueError, match="holds 2 envs but the observation has 3"):
        policy.predict(np.zeros((3, 4)), state, deterministic=True, rewards=np.zeros(3))
    with pytest.raises(ValueError, match=r"state.states has shape \(2, 4, 3\) but this model keeps \(2, 4, 4\)"):
        policy.predict(obs, (np.zeros((2, 4, 3), np.float32), *state[1:]), deterministic=True, rewards=np.zeros(2))
    with pytest.raises(TypeError, match="state is a str, not a DRDT3 context"):
        policy.predict(obs, "state", deterministic=True)
    with pytest.raises(RuntimeError, match="rewards="):
        policy.predict(obs, state, np.zeros(2, bool), deterministic=True)
    with pytest.raises(ValueError, match=r"deterministic graph.*deterministic=False"):
        policy.predict(obs, deterministic=False)
    with pytest.raises(ValueError, match=r"tuple `\(obs, info\)`"):
        policy.predict((obs[0], {}), deterministic=True)
    with pytest.raises(ValueError, match="non-finite"):
        policy.predict(np.full((2, 4), np.nan), deterministic=True)
    with pytest.raises(ValueError, match="Non-finite reward"):
        policy.predict(obs, state, np.zeros(2, bool), deterministic=True, rewards=np.array([1.0, np.inf]))
    # the torch policy's checks, shared (sb3_drdt3.context): nothing is coerced silently
    with pytest.raises(ValueError, match="leaves float32's range"):
        policy.predict(obs, state, np.zeros(2, bool), deterministic=True, rewards=np.array([1.0, 1e39]))
    with pytest.raises(ValueError, match=r"episode_start must hold booleans \(or 0/1\)"):
        policy.predict(obs, state, np.array([2, 0.5]), deterministic=True, rewards=np.zeros(2))
    with pytest.raises(TypeError, match="has dtype complex128"):
        policy.predict(obs.astype(complex), deterministic=True)
    with pytest.raises(ValueError, match=r"state.lengths must lie in \[0, 4\]"):
        policy.predict(obs, (*state[:4], np.array([9, -3])), deterministic=True, rewards=np.zeros(2))
    with pytest.raises(ValueError, match="must be integer arrays"):
        policy.predict(obs, (*state[:3], state[3].astype(float) + 0.7, state[4]), deterministic=True, rewards=np.zeros(2))
    with pytest.raises(ValueError, match="non-finite values"):
        policy.predict(obs, (np.full_like(state[0], np.nan), *state[1:]), deterministic=True, rewards=np.zeros(2))
    # an observation that overflows once normalised: refused, as in torch, and the state stays usable
    with pytest.raises(ValueError, match=r"action is not finite for envs \[0\]"):
        policy.predict(np.array([[3e38] * 4, [0.0] * 4]), state, np.zeros(2, bool), deterministic=True, rewards=np.zeros(2))
    action, _ = policy.predict(obs, state, np.zeros(2, bool), deterministic=True, rewards=np.zeros(2))
    assert np.isfinite(action).all()
    with pytest.raises(FileNotFoundError):
        OnnxSeqPolicy(tmp_path / "missing.onnx")
    node = onnx.helper.make_node("Identity", ["x"], ["y"])
    value = onnx.helper.make_tensor_value_info
    graph = onnx.helper.make_graph([node], "g", [value("x", onnx.TensorProto.FLOAT, [1])],
                                   [value("y", onnx.TensorProto.FLOAT, [1])])
    # (an explicit opset: onnx's newest default can be one onnxruntime does not load yet, e.g. 29 in onnx 1.24)
    model = onnx.helper.make_model(graph, opset_imports=[onnx.helper.make_opsetid("", 17)])
    onnx.save(model, tmp_path / "other.onnx")
    with pytest.raises(ValueError, match="not written by sb3_drdt3.export.export_onnx"):
        OnnxSeqPolicy(tmp_path / "other.onnx")
    monkeypatch.setitem(sys.modules, "onnxruntime", None)
    with pytest.raises(ImportError, match=r"pip install sb3_drdt3\[export\]"):
        OnnxSeqPolicy(drdt3_onnx)
