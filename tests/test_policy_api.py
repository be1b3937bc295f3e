"""SeqPolicy's own API: the safe policy-file load, SB3's ``_predict`` contract and the window mask."""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from sb3_drdt3.policies import SeqPolicy
from sb3_drdt3.serialization import UnsafeModelError


def make_policy(seed: int = 0, **kwargs) -> SeqPolicy:
    th.manual_seed(seed)
    env = gym.make("Pendulum-v1")  # 3-D observation, action in [-2, 2]
    policy = SeqPolicy(env.observation_space, env.action_space, lambda _: 1e-3, context_len=3, embed_dim=16,
                       max_timestep=20, n_diffusion_steps=2, **kwargs)
    policy.set_statistics(np.array([0.5, -0.5, 1.0]), np.array([2.0, 1.0, 3.0]))
    policy.set_target_return(-50.0)
    return policy


@pytest.mark.parametrize("kwargs", [{}, {"block_mlp": True, "refiner_condition": "coarse_state"}])
def test_policy_file_round_trip(tmp_path: Path, kwargs) -> None:
    """The architecture options come back with the file (a lost one would build other modules than the
    saved weights fit, and fail the state-dict check)."""
    policy = make_policy(**kwargs)
    policy.save(tmp_path / "policy.pth")
    loaded = SeqPolicy.load(tmp_path / "policy.pth", device="cpu")
    assert type(loaded) is SeqPolicy and loaded.context_len == 3 and loaded.max_timestep == 20
    assert all(getattr(loaded, key) == value for key, value in kwargs.items())
    assert loaded.state_dict().keys() == policy.state_dict().keys()
    for key, value in policy.state_dict().items():
        assert th.equal(loaded.state_dict()[key], value), key
    obs = np.array([[0.1, 0.2, 0.3], [1.0, -1.0, 0.5]], dtype=np.float32)
    expected, _ = policy.predict(obs, deterministic=True)
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], expected)


def test_policy_file_keeps_the_optimizer(tmp_path: Path) -> None:
    """As SB3's ActorCriticPolicy: the optimizer class and its settings come back with the file, so a loaded
    policy trains as the saved one did (before, it came back as AdamW with no weight decay)."""
    policy = make_policy(optimizer_class=th.optim.Adam, optimizer_kwargs=dict(weight_decay=0.03, betas=(0.8, 0.9)))
    policy.save(tmp_path / "policy.pth")
    loaded = SeqPolicy.load(tmp_path / "policy.pth", device="cpu")
    assert type(loaded.optimizer) is th.optim.Adam
    assert [g["weight_decay"] for g in loaded.optimizer.param_groups] == [0.03, 0.0]  # (Linear weights only)
    assert loaded.optimizer.param_groups[0]["betas"] == (0.8, 0.9)


class MyAdamW(th.optim.AdamW):
    """A user's optimizer class: allowed by the safe load once its module is imported (as a user's policy)."""


def test_policy_file_with_a_users_optimizer_loads(tmp_path: Path) -> None:
    policy = make_policy(optimizer_class=MyAdamW)
    policy.save(tmp_path / "policy.pth")
    assert type(SeqPolicy.load(tmp_path / "policy.pth", device="cpu").optimizer) is MyAdamW
    assert type(SeqPolicy.load(tmp_path / "policy.pth", device="cpu", trusted=True).optimizer) is MyAdamW


class _RunsCode:
    """An object whose unpickling would run a shell command."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_policy_file_asking_for_code_is_refused(tmp_path: Path) -> None:
    policy = make_policy()
    marker = tmp_path / "ran"
    crafted = tmp_path / "crafted.pth"
    data = policy._get_constructor_parameters()
    data["refiner_kwargs"] = {"hidden_dim": _RunsCode(marker)}
    th.save({"state_dict": policy.state_dict(), "data": data}, crafted)
    # the file is a valid torch file: SB3's own (unsafe) load would run the command
    with pytest.raises(UnsafeModelError, match="(posix|os)[.]system"):
        SeqPolicy.load(crafted, device="cpu")
    assert not marker.exists()


def test_policy_file_getattr_is_limited_to_the_dummy_schedule(tmp_path: Path) -> None:
    policy = make_policy()
    crafted = tmp_path / "crafted.pth"
    data = policy._get_constructor_parameters()

    class Sneaky:
        def __reduce__(self):
            return (getattr, (SeqPolicy, "__init__"))

    data["refiner_kwargs"] = {"x": Sneaky()}
    th.save({"state_dict": policy.state_dict(), "data": data}, crafted, pickle_protocol=pickle.DEFAULT_PROTOCOL)
    with pytest.raises(UnsafeModelError, match="getattr"):
        SeqPolicy.load(crafted, device="cpu")


def test_sb3_predict_hook_returns_scaled_actions_that_sb3_unscales() -> None:
    policy = make_policy()
    obs = np.array([[0.1, 0.2, 0.3], [1.0, -1.0, 0.5]], dtype=np.float32)
    scaled = policy._predict(th.as_tensor(obs), deterministic=True).cpu().numpy()
    assert scaled.shape == (2, 1) and np.all(np.abs(scaled) <= 1.0)
    # The bounds are [-2, 2]: SB3's unscale_action is 2 * scaled; predict's first step is the same action.
    actions, _ = policy.predict(obs, deterministic=True)
    np.testing.assert_allclose(actions, 2.0 * scaled, rtol=1e-6)
    np.testing.assert_allclose(policy.unscale_action(scaled), 2.0 * scaled, rtol=1e-6)


def test_window_mask_marks_the_last_lengths_slots() -> None:
    policy = make_policy()  # K = 3
    expected = np.array([[False, False, False], [False, False, True], [False, True, True], [True, True, True]])
    np.testing.assert_array_equal(policy._window_mask(np.array([0, 1, 2, 3])), expected)


def test_predict_without_the_state_mid_episode_warns_once() -> None:
    """``action, _ = model.predict(obs)`` in a loop (SB3's feed-forward habit) restarts the context at
    every step: the second such call in a row mid-episode (non-zero previous rewards, no episode start) warns,
    once (one alone is a loop resetting the state at an episode's end); passing the state back, as
    evaluate_policy does, or asking for episode starts never warns."""
    import warnings

    obs_space, act_space = gym.spaces.Box(-1.0, 1.0, (3,), np.float32), gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    obs = np.zeros((2, 3), np.float32)

    def warnings_of(loop: str) -> int:
        policy = SeqPolicy(obs_space, act_space, lambda _: 1e-3, embed_dim=16)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            _, state = policy.predict(obs, None, None, rewards=np.zeros(2))  # after reset: zero rewards
            for t in range(4):
                if loop == "state passed back":
                    _, state = policy.predict(obs, state, np.zeros(2, bool), rewards=np.ones(2))
                elif loop == "state reset at an episode's end":  # (the reset step's tag: the last reward)
                    _, state = policy.predict(obs, None if t == 1 else state, rewards=np.ones(2))
                elif loop == "no state":
                    policy.predict(obs, rewards=np.ones(2))
                else:  # every step asked to start an episode (its rewards are ignored)
                    policy.predict(obs, None, np.ones(2, bool), rewards=np.ones(2))
        found = [w for w in caught if "state=None" in str(w.message)]
        assert all(w.filename == __file__ for w in found)  # (it names the caller's line)
        return len(found)

    assert warnings_of("state passed back") == 0
    assert warnings_of("state reset at an episode's end") == 0
    assert warnings_of("every step a start") == 0
    assert warnings_of("no state") == 1


def test_advance_context_takes_0_1_flags_as_booleans_and_refuses_other_values() -> None:
    """The public context step (torch policy and ONNX runtime alike): an int 0/1 episode_start resets only
    its own row, as the bool flags do (numpy would index rows 1 and 0 with an int array)."""
    policy = make_policy()  # K = 3, target return -50
    context = policy.initial_context(2)
    for t in range(3):  # two rows three steps into their episodes
        context = policy.advance_context(context, np.full((2, 3), float(t)), np.array([t == 0] * 2), np.ones(2))
    by_bool = policy.advance_context(context, np.full((2, 3), 9.0), np.array([True, False]), np.array([1.0, 2.0]))
    by_int = policy.advance_context(context, np.full((2, 3), 9.0), np.array([1, 0]), np.array([1.0, 2.0]))
    for a, b in zip(by_bool, by_int):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(by_int.lengths, [1, 3])  # row 0 restarts, row 1 keeps its 3 steps
    np.testing.assert_array_equal(by_int.returns_to_go, [[0, 0, -50], [-51, -52, -54]])
    np.testing.assert_array_equal(by_int.states[1, :, 0], [1, 2, 9])
    with pytest.raises(ValueError, match=r"booleans \(or 0/1\)"):
        policy.advance_context(context, np.zeros((2, 3)), np.array([2, 0]), np.ones(2))
