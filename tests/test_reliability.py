"""Reliability of predict: bad values, wrong lengths, foreign states, and a seeded fuzz of every input.

Every probe must end in finite actions inside the action bounds, or in a ValueError/TypeError raised
by this package's own code (never a NaN, never a raw numpy/torch traceback), and a failing call must
leave the caller's ``state`` untouched and usable.
"""

from __future__ import annotations

import os
import traceback
from pathlib import Path

import numpy as np
import pytest
from toys import HIGH, LOW, tiny_model

import sb3_drdt3
from sb3_drdt3 import DRDT3
from sb3_drdt3.policies import SeqContext
from sb3_drdt3.wrappers import tag_observation

PACKAGE_DIR = str(Path(sb3_drdt3.__file__).resolve().parent)


@pytest.fixture(scope="module")
def model() -> DRDT3:
    return tiny_model()


@pytest.fixture(scope="module")
def dict_model() -> DRDT3:
    return tiny_model(dict_obs=True)


def copy_state(state: SeqContext) -> SeqContext:
    return SeqContext(*(np.array(a, copy=True) for a in state))


def assert_same_state(a: SeqContext, b: SeqContext) -> None:
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)


def assert_good_actions(actions: np.ndarray, n_envs: int | None) -> None:
    shape = (2,) if n_envs is None else (n_envs, 2)
    assert actions.shape == shape
    assert np.all(np.isfinite(actions))
    assert np.all(actions >= LOW) and np.all(actions <= HIGH)


def raised_here(error: BaseException) -> bool:
    """Whether the exception was raised by this package's own code (not deep in numpy or torch)."""
    return str(Path(traceback.extract_tb(error.__traceback__)[-1].filename).resolve()).startswith(PACKAGE_DIR)


def start(model: DRDT3, n_envs: int = 2) -> tuple[np.ndarray, SeqContext]:
    obs = np.random.default_rng(1).uniform(-1, 1, (n_envs, 3)).astype(np.float32)
    return model.predict(obs, None, np.ones(n_envs, bool), deterministic=True, rewards=np.zeros(n_envs))


# ---------------------------------------------------------------------------- non-finite values
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf, 1e39])
def test_non_finite_observation_raises_naming_the_env_and_never_enters_the_context(model, bad):
    _, state = start(model, n_envs=3)
    before = copy_state(state)
    obs = np.zeros((3, 3))  # float64: 1e39 is finite here but overflows float32
    obs[1, 2] = bad
    with pytest.raises(ValueError, match=r"Non-finite observation \(env 1: (NaN|inf) at flat feature\(s\) \[2\]") as info:
        model.predict(obs, state, np.zeros(3, bool), rewards=np.ones(3))
    assert raised_here(info.value)
    assert_same_state(state, before)
    # The episode goes on with the untouched state: the next 17 actions are all finite and in bounds
    # (before the fix, one NaN observation made every later action of the episode NaN).
    rng = np.random.default_rng(0)
    for _ in range(17):
        actions, state = model.predict(rng.uniform(-1, 1, (3, 3)), state, np.zeros(3, bool), rewards=np.ones(3))
        assert_good_actions(actions, 3)
        assert all(np.all(np.isfinite(a)) for a in state)


def test_huge_observation_gives_finite_actions_or_a_clear_error(model):
    _, state = start(model, n_envs=2)
    for value in (1e6, 1e20, 1e25, 1e30, 3e38):
        before = copy_state(state)
        obs = np.zeros((2, 3), np.float32)
        obs[0, 0] = value
        try:
            actions, new_state = model.predict(obs, state, np.zeros(2, bool), rewards=np.zeros(2))
        except ValueError as error:
            assert raised_here(error) and "env 0" in str(error) and "overflows" in str(error)
            assert_same_state(state, before)
        else:
            assert_good_actions(actions, 2)
            assert all(np.all(np.isfinite(a)) for a in new_state)
    # 1e25 (the probe) overflows this network: an error, and no NaN in any context.
    obs = np.array([[1e25, 0, 0]], np.float32)
    with pytest.raises(ValueError, match="env 0: .normalised observation. up to"):
        model.predict(obs, None, np.ones(1, bool), rewards=np.zeros(1))


@pytest.mark.parametrize("bad", [np.nan, np.inf, 1e39])
def test_non_finite_reward_raises_naming_the_env(model, bad):
    _, state = start(model, n_envs=3)
    before = copy_state(state)
    rewards = np.array([0.0, 0.0, bad])
    with pytest.raises(ValueError, match="env 2") as info:
        model.predict(np.zeros((3, 3), np.float32), state, np.zeros(3, bool), rewards=rewards)
    assert raised_here(info.value)
    assert_same_state(state, before)
    # A row that starts an episode ignores its reward (the last one of the previous episode).
    actions, new_state = model.predict(
        np.zeros((3, 3), np.float32), state, np.array([False, False, True]), rewards=np.array([1.0, 2.0, np.nan])
    )
    assert_good_actions(actions, 3)
    assert new_state.returns_to_go[2, -1] == pytest.approx(float(model.policy.target_return))
    np.testing.assert_allclose(new_state.returns_to_go[:2, -1], state.returns_to_go[:2, -1] - [1.0, 2.0], rtol=1e-6)


# ---------------------------------------------------------------------------- lengths, states, keys
def test_single_reward_or_flag_for_several_envs_is_refused(model):
    _, state = start(model, n_envs=3)
    obs = np.zeros((3, 3), np.float32)
    with pytest.raises(ValueError, match=r"rewards has 1 value\(s\) .* for 3 env\(s\).*shape \(3,\)"):
        model.predict(obs, state, np.zeros(3, bool), rewards=np.array([5.0]))
    with pytest.raises(ValueError, match=r"episode_start has 1 value\(s\) .* for 3 env\(s\)"):
        model.predict(obs, state, np.array([False]), rewards=np.zeros(3))
    with pytest.raises(ValueError, match="booleans"):
        model.predict(obs, state, np.array([0.0, 0.5, 1.0]), rewards=np.zeros(3))
    # Through the reward tag too (VecRewardFeedback's observations).
    with pytest.raises(ValueError, match=r"rewards has 2 value\(s\)"):
        model.predict(tag_observation(obs, np.zeros(2)), state, np.zeros(3, bool))


def test_a_state_from_another_model_is_refused(model):
    _, state = start(model, n_envs=2)
    obs = np.zeros((2, 3), np.float32)
    other_k = tiny_model(context_len=5)
    _, state_k5 = start(other_k, n_envs=2)
    with pytest.raises(ValueError, match=r"state.states has shape \(2, 5, 3\) but this model keeps \(2, 3, 3\)"):
        model.predict(obs, state_k5, np.zeros(2, bool), rewards=np.zeros(2))
    wide = SeqContext(np.zeros((2, 3, 7), np.float32), *state[1:])
    with pytest.raises(ValueError, match="obs_dim=3"):
        model.predict(obs, wide, np.zeros(2, bool), rewards=np.zeros(2))
    lstm_like = (np.zeros((1, 2, 64)), np.zeros((1, 2, 64)))  # RecurrentPPO-style hidden state
    with pytest.raises(TypeError, match="not a DRDT3 context"):
        model.predict(obs, lstm_like, np.zeros(2, bool), rewards=np.zeros(2))
    with pytest.raises(TypeError, match="not a DRDT3 context"):
        model.predict(obs, {"h": 0}, np.zeros(2, bool), rewards=np.zeros(2))
    with pytest.raises(ValueError, match="holds 2 envs but the observation has 3"):
        model.predict(np.zeros((3, 3), np.float32), state, np.zeros(3, bool), rewards=np.zeros(3))
    nan_state = copy_state(state)
    nan_state.states[0, -1, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        model.predict(obs, nan_state, np.zeros(2, bool), rewards=np.zeros(2))


def test_dict_observation_with_a_missing_key_says_what_to_pass(dict_model):
    obs = {"observation": np.zeros((2, 2), np.float32)}
    with pytest.raises(ValueError, match=r"lacks key\(s\) \['desired_goal'\].*'desired_goal': \(1,\)") as info:
        dict_model.predict(obs, None, np.ones(2, bool), rewards=np.zeros(2))
    assert raised_here(info.value)
    with pytest.raises(TypeError, match="dict of arrays"):
        dict_model.predict(np.zeros((2, 3), np.float32), None, np.ones(2, bool), rewards=np.zeros(2))
    good = {"observation": np.zeros((2, 2), np.float32), "desired_goal": np.zeros((2, 1), np.float32)}
    actions, _ = dict_model.predict(good, None, np.ones(2, bool), rewards=np.zeros(2))
    assert_good_actions(actions, 2)
    good["desired_goal"][1, 0] = np.nan
    with pytest.raises(ValueError, match=r"env 1: NaN at flat feature\(s\) \[2\]"):
        dict_model.predict(good, None, np.ones(2, bool), rewards=np.zeros(2))


# ---------------------------------------------------------------------------- the fuzz
N_FUZZ = 1000
FUZZ_SEED = 20250601


BAD = 0.12  # probability that one input of a probe is corrupted (so about half the probes are clean)
SPECIAL_VALUES = [np.nan, np.inf, -np.inf, 1e25, 1e39, -1e300, 5e-324, 1e6, -0.0]


def _fuzz_values(gen: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    values = gen.uniform(-1, 1, shape) * 10.0 ** gen.integers(-3, 4)
    if values.size and gen.random() < BAD:
        values.flat[gen.integers(values.size)] = SPECIAL_VALUES[gen.integers(len(SPECIAL_VALUES))]
    return values


def _fuzz_array(gen: np.random.Generator, n_envs: int, dim: int, batched: bool) -> object:
    """An observation-like input: mostly well-shaped, sometimes with a bad shape, type, dtype or value."""
    shape: tuple[int, ...] = (n_envs, dim) if batched else (dim,)
    if gen.random() < BAD:
        shape = [(0, dim), (n_envs, dim + 1), (n_envs, 1, dim), (), (dim, n_envs + 1)][gen.integers(5)]
    values = _fuzz_values(gen, shape)
    with np.errstate(invalid="ignore", over="ignore"):
        if gen.random() < BAD:
            return [values.tolist(), [[1.0, 2.0], [3.0]], None, "0.1 0.2 0.3", values.astype(np.complex64),
                    values.astype(object)][gen.integers(6)]
        return values.astype([np.float32, np.float64, np.float16, np.int64, np.bool_][gen.integers(5)])


def _fuzz_rewards(gen: np.random.Generator, n_envs: int) -> object:
    if gen.random() < BAD:
        return [None, np.zeros(n_envs + 1), np.zeros(n_envs - 1), np.array(["a"] * n_envs), [1.0] * n_envs,
                np.ones(n_envs, dtype=np.int32), np.float64(1.0)][gen.integers(7)]
    return _fuzz_values(gen, (n_envs,))


def _fuzz_episode_start(gen: np.random.Generator, n_envs: int) -> object:
    if gen.random() < BAD:
        return [np.ones(n_envs + 1, bool), np.ones(max(n_envs - 1, 1), bool), np.full(n_envs, 0.5),
                np.full(n_envs, np.nan), "yes"][gen.integers(5)]
    return [None, gen.random(n_envs) < 0.2, np.ones(n_envs, bool), gen.integers(0, 2, n_envs).astype(float),
            [bool(b) for b in gen.random(n_envs) < 0.5]][gen.integers(5)]


def _fuzz_state(gen: np.random.Generator, state: SeqContext | None, foreign: SeqContext) -> object:
    if state is None or gen.random() < 0.05:
        return None
    if gen.random() < BAD:
        bad = copy_state(state)
        bad.states.flat[gen.integers(bad.states.size)] = np.nan
        return [foreign, tuple(state[:2]), bad, SeqContext(*(a.astype(np.float64) for a in state)), {"h": 1},
                SeqContext(*state[:4], np.full_like(state.lengths, 99))][gen.integers(6)]
    return state


def run_fuzz(model: DRDT3, foreign: SeqContext, n_probes: int, seed: int) -> dict[str, int]:
    """Random predict calls; returns how many ended in actions and in each kind of error."""
    gen = np.random.default_rng(seed)
    counts: dict[str, int] = {"actions": 0}
    states: dict[int, SeqContext | None] = {}
    for _ in range(n_probes):
        n_envs = int(gen.integers(1, 5))
        batched = n_envs > 1 or bool(gen.integers(2))
        obs = _fuzz_array(gen, n_envs, 3, batched)
        rewards = _fuzz_rewards(gen, n_envs)
        episode_start = _fuzz_episode_start(gen, n_envs)
        state = _fuzz_state(gen, states.get(n_envs), foreign)
        kept = copy_state(state) if isinstance(state, SeqContext) else None
        try:
            actions, new_state = model.predict(obs, state, episode_start, deterministic=bool(gen.integers(2)),
                                               rewards=rewards)
        except (ValueError, TypeError) as error:
            assert raised_here(error), f"raised outside sb3_drdt3: {error!r}"
            assert len(str(error)) > 30, error
            counts[type(error).__name__] = counts.get(type(error).__name__, 0) + 1
            if kept is not None:
                assert_same_state(state, kept)  # a failing call changes nothing
        except RuntimeError as error:  # the documented "no rewards" error
            assert raised_here(error) and "wrap_env" in str(error), error
            counts["RuntimeError"] = counts.get("RuntimeError", 0) + 1
        else:
            assert_good_actions(np.asarray(actions), n_envs if batched else None)
            assert all(np.all(np.isfinite(a)) for a in new_state[:3])
            states[n_envs] = new_state
            counts["actions"] += 1
    return counts


@pytest.mark.filterwarnings("ignore:predict\\(\\) got state=None")  # (the fuzz drops the state on purpose)
def test_fuzz_predict_gives_finite_in_bound_actions_or_clear_errors(model, capsys):
    foreign = start(tiny_model(context_len=2), n_envs=2)[1]
    counts = run_fuzz(model, foreign, N_FUZZ, FUZZ_SEED)
    with capsys.disabled():
        print(f"\npredict fuzz: {N_FUZZ} probes (seed {FUZZ_SEED}): {counts}")
    assert sum(counts.values()) == N_FUZZ
    # The generator reaches both outcomes often (a fuzz that only ever errs would prove nothing).
    assert counts["actions"] > N_FUZZ // 10 and counts.get("ValueError", 0) > N_FUZZ // 10
    assert counts.get("TypeError", 0) > 20


def test_fuzz_predict_dict_observations(dict_model):
    gen = np.random.default_rng(7)
    outcomes = {"actions": 0, "errors": 0}
    for _ in range(200):
        n_envs = int(gen.integers(1, 4))
        obs = {"observation": _fuzz_array(gen, n_envs, 2, True), "desired_goal": _fuzz_array(gen, n_envs, 1, True)}
        if gen.integers(6) == 0:
            obs.pop("desired_goal")
        if gen.integers(8) == 0:
            obs["extra"] = np.zeros((n_envs, 1))
        try:
            actions, _ = dict_model.predict(obs, None, np.ones(n_envs, bool), rewards=_fuzz_values(gen, (n_envs,)))
        except (ValueError, TypeError) as error:
            assert raised_here(error), f"raised outside sb3_drdt3: {error!r}"
            outcomes["errors"] += 1
        else:
            assert_good_actions(actions, n_envs)
            outcomes["actions"] += 1
    assert outcomes["actions"] > 10 and outcomes["errors"] > 10


N_LONG = 600


def test_a_long_episode_keeps_memory_flat(model):
    """Many predict calls in one episode: the context stays K steps and the process does not grow."""

    def rss_mb() -> float:
        with open("/proc/self/statm") as file:
            return int(file.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20

    if not os.path.exists("/proc/self/statm"):
        pytest.skip("needs /proc")
    rng = np.random.default_rng(0)
    obs = rng.uniform(-1, 1, (N_LONG, 1, 3)).astype(np.float32)
    actions, state = model.predict(obs[0], None, np.ones(1, bool), rewards=np.zeros(1))
    for t in range(1, 100):
        actions, state = model.predict(obs[t], state, np.zeros(1, bool), rewards=np.ones(1))
    before = rss_mb()
    for t in range(100, N_LONG):
        actions, state = model.predict(obs[t], state, np.zeros(1, bool), rewards=np.ones(1))
    assert rss_mb() - before < 4.0
    assert state.states.shape == (1, 3, 3) and state.timesteps[0, -1] == N_LONG - 1
    assert_good_actions(actions, 1)
