"""TrajectoryBuffer: derived arrays, window sampling, validation and env checks."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

from sb3_drdt3.data import DatasetError, TrajectoryBatch, TrajectoryBuffer, load_trajectories


def split_episodes(data: dict) -> list[dict]:
    """Brute-force split of flat D4RL arrays into episode dicts (independent of the library)."""
    episodes, start = [], 0
    n = len(data["rewards"])
    for t in range(n):
        if data["terminals"][t] or data["timeouts"][t] or t == n - 1:
            sl = slice(start, t + 1)
            episodes.append(
                {
                    "observations": data["observations"][sl],
                    "actions": data["actions"][sl],
                    "rewards": data["rewards"][sl],
                    # (per-step flags under D4RL's name, as an episode dict may carry them)
                    "terminals": np.asarray(data["terminals"][sl], dtype=bool),
                }
            )
            start = t + 1
    return episodes


def brute_rtg(rewards: np.ndarray) -> list[float]:
    out = []
    for t in range(len(rewards)):
        total = 0.0
        for r in rewards[t:]:
            total += float(r)
        out.append(total)
    return out


@pytest.fixture
def data(make_d4rl_arrays):
    return make_d4rl_arrays(n_episodes=60, obs_dim=4, act_dim=2, max_len=12, seed=1)


@pytest.fixture
def buffer(data):
    return load_trajectories(data, seed=0)


def test_derived_arrays_match_brute_force(data, buffer):
    episodes = split_episodes(data)
    assert buffer.n_episodes == len(episodes)
    assert buffer.n_steps == len(data["rewards"])
    assert buffer.terminations.dtype == bool
    assert buffer.terminations.any() and not buffer.terminations.all()
    assert not buffer.terminations[-1]  # trailing unfinished episode is truncated
    rtg, timesteps, starts, lengths, returns, terms = [], [], [], [], [], []
    position = 0
    for episode in episodes:
        n = len(episode["rewards"])
        rtg += brute_rtg(episode["rewards"])
        timesteps += list(range(n))
        starts.append(position)
        lengths.append(n)
        returns.append(sum(float(r) for r in episode["rewards"]))
        terms.append(bool(episode["terminals"][-1]))
        position += n
    np.testing.assert_allclose(buffer.returns_to_go, rtg, rtol=1e-5, atol=1e-4)
    np.testing.assert_array_equal(buffer.timesteps, timesteps)
    np.testing.assert_array_equal(buffer.episode_starts, starts)
    np.testing.assert_array_equal(buffer.episode_lengths, lengths)
    np.testing.assert_allclose(buffer.episode_returns, returns, rtol=1e-9)
    np.testing.assert_array_equal(buffer.terminations, terms)
    assert buffer.timesteps.dtype == np.int64 and buffer.returns_to_go.dtype == np.float32
    assert buffer.episode_returns.dtype == np.float64
    assert buffer.max_timestep == max(lengths)
    np.testing.assert_allclose(buffer.obs_mean, data["observations"].mean(0), rtol=1e-5)
    np.testing.assert_allclose(buffer.obs_std, data["observations"].std(0) + 1e-6, rtol=1e-5)
    assert (buffer.obs_dim, buffer.act_dim) == (4, 2)


def test_episode_lists_are_read_as_flat_arrays_are(data, buffer):
    """The same data as a list of episodes gives the same buffer (termination flags included, from per-step
    D4RL 'terminals'); its inferred space fits a Dict env of as many flat features, as flat arrays' does; and a
    malformed episode 0 gets the errors any other episode gets."""
    episodes = split_episodes(data)
    as_list = load_trajectories(episodes)
    np.testing.assert_array_equal(as_list.terminations, buffer.terminations)
    assert buffer.terminations.any() and not buffer.terminations.all()
    np.testing.assert_array_equal(as_list.returns_to_go, buffer.returns_to_go)
    goal_env = spaces.Dict({"observation": spaces.Box(-np.inf, np.inf, (3,)),
                            "desired_goal": spaces.Box(-np.inf, np.inf, (1,))})
    for source in (buffer, as_list):
        source.check_env(goal_env, spaces.Box(-10.0, 10.0, (2,)))
    with pytest.raises(DatasetError, match="Episode 0 is a tuple"):
        load_trajectories([tuple(episodes[0].values()), episodes[1]])
    with pytest.raises(DatasetError, match=r"Episode 0 lacks the key\(s\) \['observations'\]"):
        load_trajectories([{k: v for k, v in episodes[0].items() if k != "observations"}, episodes[1]])
    one_action = dict(episodes[0], actions=episodes[0]["actions"][:, :1])  # (act_dim 1)
    one_d = dict(episodes[1], actions=episodes[1]["actions"][:, 0])
    with pytest.raises(DatasetError, match=r"Episode 1's actions have shape .*as in episode 0.*reshape\(-1, 1\)"):
        load_trajectories([one_action, one_d])
    wider = dict(episodes[1], actions=np.concatenate([episodes[1]["actions"]] * 2, axis=1))
    with pytest.raises(DatasetError, match=r"Episode 1's actions have shape \(\d+, 4\).*\(2,\) \(as in episode 0\)\.$"):
        load_trajectories([episodes[0], wider])  # (no 1-D reshape hint for 2-D actions)


@pytest.mark.parametrize("context_len", [1, 6, 20])
def test_windows_are_real_left_padded_slices(data, buffer, context_len):
    episodes = split_episodes(data)
    batch = buffer.sample(1500, context_len, rng=np.random.default_rng(context_len))
    assert isinstance(batch, TrajectoryBatch)
    b, k = 1500, context_len
    assert batch.states.shape == (b, k, 4) and batch.states.dtype == np.float32
    assert batch.actions.shape == (b, k, 2) and batch.actions.dtype == np.float32
    assert batch.returns_to_go.shape == (b, k) and batch.returns_to_go.dtype == np.float32
    assert batch.timesteps.shape == (b, k) and batch.timesteps.dtype == np.int64
    assert batch.mask.shape == (b, k) and batch.mask.dtype == bool
    # Every observation row is unique (random floats), so a row identifies (episode, step).
    where = {
        episode["observations"][t].tobytes(): (e, t)
        for e, episode in enumerate(episodes)
        for t in range(len(episode["rewards"]))
    }
    assert len(where) == buffer.n_steps
    rtgs = [brute_rtg(episode["rewards"]) for episode in episodes]
    for i in range(b):
        n_real = int(batch.mask[i].sum())
        pad = k - n_real
        assert n_real >= 1
        assert not batch.mask[i, :pad].any() and batch.mask[i, pad:].all()
        for array in (batch.states, batch.actions, batch.returns_to_go, batch.timesteps):
            assert not np.any(array[i, :pad])
        # Find the episode and step holding the window's first real observation in the original arrays.
        e, t = where[batch.states[i, pad].tobytes()]
        episode = episodes[e]
        length = len(episode["rewards"])
        assert n_real == min(k, length - t)
        np.testing.assert_array_equal(batch.states[i, pad:], episode["observations"][t : t + n_real])
        np.testing.assert_array_equal(batch.actions[i, pad:], episode["actions"][t : t + n_real])
        np.testing.assert_array_equal(batch.timesteps[i, pad:], np.arange(t, t + n_real))
        np.testing.assert_allclose(
            batch.returns_to_go[i, pad:], rtgs[e][t : t + n_real], rtol=1e-5, atol=1e-4
        )


def wilson_hilferty_quantile(df: int, z: float) -> float:
    """Upper chi-square quantile from the Wilson-Hilferty normal approximation (accurate for df >> 10)."""
    return df * (1.0 - 2.0 / (9.0 * df) + z * math.sqrt(2.0 / (9.0 * df))) ** 3


def test_window_starts_uniform_over_steps(data, buffer):
    # Column 0 of the observations is the global step index: recover each window's start from it.
    n_samples, k = 300_000, 6
    batch = buffer.sample(n_samples, k, rng=np.random.default_rng(7))
    pad = k - batch.mask.sum(axis=1)
    starts = batch.states[np.arange(n_samples), pad, 0].astype(np.int64)
    counts = np.bincount(starts, minlength=buffer.n_steps)
    expected = n_samples / buffer.n_steps  # every step index is a valid start
    assert expected > 100  # large expected counts: the chi-square approximation holds
    statistic = float(((counts - expected) ** 2 / expected).sum())
    df = buffer.n_steps - 1
    # z = 4.75 is the one-sided 1e-6 normal quantile: a correct sampler fails with probability ~1e-6
    # (and never with this fixed seed); a biased one exceeds it by far (see the control below).
    threshold = wilson_hilferty_quantile(df, 4.75)
    assert statistic < threshold, (statistic, threshold)

    # Control: episode-uniform sampling (a common bias) must be rejected by the same test.
    gen = np.random.default_rng(7)
    episode = gen.integers(0, buffer.n_episodes, size=n_samples)
    biased = buffer.episode_starts[episode] + (
        gen.random(n_samples) * buffer.episode_lengths[episode]
    ).astype(int)
    biased_counts = np.bincount(biased, minlength=buffer.n_steps)
    assert float(((biased_counts - expected) ** 2 / expected).sum()) > threshold


@pytest.mark.parametrize("context_len", [1, 6, 20])
def test_end_aligned_windows_are_real_left_padded_slices(data, buffer, context_len):
    """align="end": the newest position holds the drawn step, the window the K steps up to it in its episode."""
    episodes = split_episodes(data)
    batch = buffer.sample(1500, context_len, rng=np.random.default_rng(context_len), align="end")
    where = {episode["observations"][t].tobytes(): (e, t)
             for e, episode in enumerate(episodes) for t in range(len(episode["rewards"]))}
    rtgs = [brute_rtg(episode["rewards"]) for episode in episodes]
    k = context_len
    for i in range(1500):
        n_real = int(batch.mask[i].sum())
        pad = k - n_real
        assert not batch.mask[i, :pad].any() and batch.mask[i, pad:].all()
        for array in (batch.states, batch.actions, batch.returns_to_go, batch.timesteps):
            assert not np.any(array[i, :pad])
        e, t = where[batch.states[i, -1].tobytes()]  # the newest step
        episode = episodes[e]
        assert n_real == min(k, t + 1)
        first = t + 1 - n_real
        np.testing.assert_array_equal(batch.states[i, pad:], episode["observations"][first : t + 1])
        np.testing.assert_array_equal(batch.actions[i, pad:], episode["actions"][first : t + 1])
        np.testing.assert_array_equal(batch.timesteps[i, pad:], np.arange(first, t + 1))
        np.testing.assert_allclose(batch.returns_to_go[i, pad:], rtgs[e][first : t + 1], rtol=1e-5, atol=1e-4)


def test_end_aligned_newest_step_uniform_over_steps(data, buffer):
    """align="end" draws every step equally often as the newest one (what DRDT3's diffusion loss trains on);
    DT's start-aligned windows fail the same test (an episode's first K-1 steps never, its last K times)."""
    n_samples, k = 300_000, 6
    expected = n_samples / buffer.n_steps
    threshold = wilson_hilferty_quantile(buffer.n_steps - 1, 4.75)  # (as in the start test above)

    def statistic(align: str) -> float:
        batch = buffer.sample(n_samples, k, rng=np.random.default_rng(7), align=align)
        counts = np.bincount(batch.states[:, -1, 0].astype(np.int64), minlength=buffer.n_steps)  # column 0: step
        return float(((counts - expected) ** 2 / expected).sum())

    assert statistic("end") < threshold
    assert statistic("start") > threshold


def test_seeding(data):
    a = load_trajectories(data, seed=3)
    b = load_trajectories(data, seed=3)
    first = a.sample(64, 6)
    np.testing.assert_array_equal(first.states, b.sample(64, 6).states)
    a.seed(3)
    np.testing.assert_array_equal(first.states, a.sample(64, 6).states)
    np.testing.assert_array_equal(
        a.sample(64, 6, rng=np.random.default_rng(0)).states,
        b.sample(64, 6, rng=np.random.default_rng(0)).states,
    )


def test_sample_argument_errors(buffer):
    with pytest.raises(DatasetError, match="align must be 'start' or 'end'"):
        buffer.sample(4, 3, align="middle")
    for bad in (0, -1, 2.5, True):
        with pytest.raises(DatasetError, match="context_len must be a positive int"):
            buffer.sample(4, bad)
        with pytest.raises(DatasetError, match="batch_size must be a positive int"):
            buffer.sample(bad, 4)


def test_from_episodes_accepts_t_plus_one_observations(rng):
    episodes = []
    for length in (3, 5, 1):
        episodes.append(
            {
                "observations": rng.normal(size=(length + 1, 3)),
                "actions": rng.uniform(-1, 1, size=(length, 2)),
                "rewards": rng.normal(size=length),
                "terminations": np.array([False] * (length - 1) + [True]),
            }
        )
    episodes[1]["terminations"] = np.zeros(5, bool)
    buffer = TrajectoryBuffer.from_episodes(episodes)
    assert buffer.n_steps == 9
    np.testing.assert_array_equal(buffer.terminations, [True, False, True])
    np.testing.assert_array_equal(
        buffer.observations[3:8], episodes[1]["observations"][:5].astype(np.float32)
    )
    np.testing.assert_array_equal(
        buffer.action_low, np.min([e["actions"].min(0) for e in episodes], 0).astype(np.float32)
    )

    episodes[0]["terminations"] = np.array([True, False, False])
    with pytest.raises(DatasetError, match="before its last step"):
        TrajectoryBuffer.from_episodes(episodes)
    episodes[0]["terminations"] = np.zeros(3, bool)
    # A truncation (or timeout) before the last step would merge two episodes: returns-to-go across the cut.
    for key in ("truncations", "timeouts"):
        episodes[0][key] = np.array([False, True, False])
        with pytest.raises(DatasetError, match=f"Episode 0 has {key}=True at step 1, before its last step"):
            TrajectoryBuffer.from_episodes(episodes)
        episodes[0][key] = np.array([False, False, True])  # (at the last step: fine)
        assert TrajectoryBuffer.from_episodes(episodes).n_episodes == 3
        del episodes[0][key]
    episodes[2]["observations"] = rng.normal(size=(4, 3))
    with pytest.raises(DatasetError, match="Length mismatch in episode 2"):
        TrajectoryBuffer.from_episodes(episodes)
    with pytest.raises(DatasetError, match="empty"):
        TrajectoryBuffer.from_episodes([])


def _one_episode(**overrides) -> dict:
    return {"observations": np.zeros((4, 2), np.float32), "actions": np.zeros((3, 1), np.float32),
            "rewards": np.ones(3), **overrides}


@pytest.mark.parametrize("overrides, match", [
    ({"actions": np.array([[0], [2], [1]])}, "look like discrete action ids"),  # (no env: the space is inferred)
    ({"terminations": np.array([0.0, 0.0, 0.5])}, "must hold booleans"),  # (used to become True)
    ({"terminations": np.array([0.0, 0.0, np.nan])}, "must hold booleans"),
    ({"observations": np.zeros((4, 0), np.float32)}, "obs_dim >= 1"),
    ({"actions": np.zeros((3, 0), np.float32)}, "act_dim >= 1"),
])
def test_episodes_that_cannot_be_trained_on_are_refused(overrides, match):
    with pytest.raises(DatasetError, match=match):
        TrajectoryBuffer.from_episodes([_one_episode(**overrides)])


def test_sample_refuses_an_int_for_rng():
    buffer = TrajectoryBuffer.from_episodes([_one_episode()])
    with pytest.raises(DatasetError, match="np.random.Generator"):
        buffer.sample(2, 2, rng=0)


def test_an_episodes_returns_to_go_do_not_depend_on_earlier_episodes():
    """A huge reward in one episode leaves the next episode's returns-to-go exact (differences of one
    cumulative sum over the dataset gave [0, 0, 0] here)."""
    episodes = [{"observations": np.zeros((n + 1, 2), np.float32), "actions": np.zeros((n, 1), np.float32),
                 "rewards": np.asarray(r, np.float64), "terminations": np.eye(n, dtype=bool)[-1]}
                for n, r in ((1, [1e17]), (3, [0.1, 0.2, 0.3]))]
    buffer = TrajectoryBuffer.from_episodes(episodes)
    np.testing.assert_allclose(buffer.returns_to_go, [1e17, *brute_rtg([0.1, 0.2, 0.3])], rtol=1e-6)


def test_normalized_score_and_repr(data):
    buffer = load_trajectories(data, ref_min_score=-10.0, ref_max_score=30.0)
    np.testing.assert_allclose(buffer.normalized_score([-10.0, 30.0, 10.0]), [0.0, 100.0, 50.0])
    text = repr(buffer)
    assert "TrajectoryBuffer(" in text and f"n_episodes={buffer.n_episodes}" in text
    with pytest.raises(DatasetError, match="no reference scores"):
        load_trajectories(data).normalized_score(1.0)


@pytest.mark.parametrize("low, high", [(5.0, 5.0), (float("nan"), 100.0), (0.0, float("inf"))])
def test_reference_scores_that_cannot_normalise_are_refused(data, low, high):
    """(5, 5) used to give -inf, (nan, 100) nan and (0, inf) 0.0, as scores"""
    with pytest.raises(DatasetError, match="must be finite and differ"):
        load_trajectories(data, ref_min_score=low, ref_max_score=high)
    buffer = TrajectoryBuffer.from_episodes(
        [{"observations": np.zeros((3, 2), np.float32), "actions": np.zeros((2, 1), np.float32),
          "rewards": np.ones(2)}], ref_min_score=low, ref_max_score=high)  # (metadata of a dataset built elsewhere)
    with pytest.raises(DatasetError, match="cannot normalise a return"):
        buffer.normalized_score(1.0)
    with pytest.raises(DatasetError, match="pass both or neither"):
        load_trajectories(data, ref_min_score=0.0)  # (a lone score)


def test_make_env_without_spec(buffer):
    with pytest.raises(DatasetError, match="pass env= explicitly"):
        buffer.make_env()


# ---------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("key", ["observations", "actions", "rewards"])
@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_values(data, key, value):
    data = {k: v.copy() for k, v in data.items()}
    if key == "rewards":
        data[key][[17, 40]] = value
    else:
        data[key][[17, 40], 1] = value
    with pytest.raises(DatasetError, match=rf"{key} contain 2 NaN/inf value\(s\).*first at step 17"):
        load_trajectories(data)


@pytest.mark.parametrize("key", ["observations", "actions", "rewards"])
def test_finite_float64_values_beyond_float32_range(data, key):
    """1e39 is finite in float64 but inf in the float32 arrays the buffer keeps: an error, not NaN losses later."""
    data = {k: np.asarray(v, dtype=np.float64).copy() if k == key else v for k, v in data.items()}
    if key == "rewards":
        data[key][23] = 1e39
    else:
        data[key][23, 0] = -1e39
    with pytest.raises(DatasetError, match=rf"{key} have 1 value\(s\) beyond float32's range.*first at step 23"):
        load_trajectories(data)
    # One such value beside NaNs elsewhere: the message counts the value beyond range, not the NaNs.
    data[key][5 if key == "rewards" else (5, 1)] = np.nan
    with pytest.raises(DatasetError, match=rf"{key} have 1 value\(s\) beyond float32's range.*first at step 23"):
        load_trajectories(data)
    data[key][5 if key == "rewards" else (5, 1)] = 0.0
    # Rewards each within range whose episode sum is not: the returns-to-go overflow.
    if key == "rewards":
        data["rewards"][23] = 0.0
        ends = np.asarray(data["terminals"], bool) | np.asarray(data["timeouts"], bool)
        t = int(np.flatnonzero(~ends)[0])  # steps t and t + 1 are in one episode
        data["rewards"][[t, t + 1]] = 3e38
        with pytest.raises(DatasetError, match="returns-to-go overflow float32"):
            load_trajectories(data)


def test_observations_beyond_float32_range_in_episodes_and_dicts(rng):
    """The episode-list and Dict-observation paths flatten to float32 first: they check the range before."""
    episodes = [
        dict(observations=rng.normal(size=(5, 3)), actions=rng.uniform(-1, 1, (4, 1)), rewards=np.ones(4))
        for _ in range(3)
    ]
    episodes[2]["observations"][3, 1] = 2e39
    with pytest.raises(DatasetError, match=r"observations of episode 2 have 1 value\(s\) beyond float32's range.*step 3"):
        TrajectoryBuffer.from_episodes(episodes)
    flat = dict(observations={"a": rng.normal(size=(6, 2)), "b": rng.normal(size=(6, 1))},
                actions=rng.uniform(-1, 1, (6, 1)), rewards=np.ones(6), terminals=np.eye(6, dtype=bool)[-1],
                timeouts=np.zeros(6, bool))
    flat["observations"]["b"][4, 0] = -1e39
    with pytest.raises(DatasetError, match=r"observations\['b'\] have 1 value\(s\) beyond float32's range.*step 4"):
        load_trajectories(flat)


def test_empty(data):
    empty = {k: v[:0] for k, v in data.items()}
    with pytest.raises(DatasetError, match="empty"):
        load_trajectories(empty)
    with pytest.raises(DatasetError, match="empty"):
        load_trajectories([])


def test_length_mismatch(data):
    bad = dict(data, actions=data["actions"][:-1])
    with pytest.raises(DatasetError, match="Length mismatch"):
        load_trajectories(bad)


def test_discrete_action_space(data):
    with pytest.raises(DatasetError, match="DRDT3 needs a continuous Box action space"):
        TrajectoryBuffer(
            data["observations"],
            data["actions"][:, :1],
            data["rewards"],
            np.array([len(data["rewards"])]),
            np.array([False]),
            action_space=spaces.Discrete(3),
        )
    with pytest.raises(DatasetError, match="DRDT3 needs a continuous Box action space"):
        load_trajectories(data, env=gym.make("CartPole-v1"))


def test_check_env_mismatches(rng):
    obs_space = spaces.Box(-np.inf, np.inf, (3,), np.float32)
    act_space = spaces.Box(-2.0, 2.0, (1,), np.float32)
    n = 10
    buffer = TrajectoryBuffer(
        rng.normal(size=(n, 3)),
        rng.uniform(-2, 2, size=(n, 1)),
        rng.normal(size=n),
        np.array([4, 6]),
        np.array([True, False]),
        observation_space=obs_space,
        action_space=act_space,
        dataset_id="toy",
    )
    buffer.check_env(obs_space, act_space)  # matching spaces pass
    wrong_obs = spaces.Box(-np.inf, np.inf, (4,), np.float32)
    with pytest.raises(DatasetError, match=r"observation space Box.*\(3,\).*environment has Box.*\(4,\)"):
        buffer.check_env(wrong_obs, act_space)
    with pytest.raises(DatasetError, match=r"bounds differ.*make_env"):
        buffer.check_env(obs_space, spaces.Box(-1.0, 1.0, (1,), np.float32))
    with pytest.raises(DatasetError, match="shapes differ"):
        buffer.check_env(obs_space, spaces.Box(-2.0, 2.0, (2,), np.float32))
    with pytest.raises(DatasetError, match="DRDT3 needs a continuous Box action space"):
        buffer.check_env(obs_space, spaces.Discrete(2))
    dict_space = spaces.Dict({"observation": obs_space})
    with pytest.raises(DatasetError, match="Dict keys differ"):
        buffer.check_env(dict_space, act_space)
    # Against a real env (Pendulum: obs (3,), actions [-2, 2]) and a wrong one.
    buffer.check_env(gym.make("Pendulum-v1").observation_space, gym.make("Pendulum-v1").action_space)
    with pytest.raises(DatasetError, match=r"observation space Box\(.*\(3,\).* but the environment has Box\(.*\(2,\)"):
        env = gym.make("MountainCarContinuous-v0")
        buffer.check_env(env.observation_space, env.action_space)


def test_check_env_dict_keys(rng):
    space = spaces.Dict(
        {"observation": spaces.Box(-np.inf, np.inf, (3,)), "desired_goal": spaces.Box(-np.inf, np.inf, (2,))}
    )
    buffer = TrajectoryBuffer(
        rng.normal(size=(5, 5)),
        rng.uniform(-1, 1, size=(5, 1)),
        rng.normal(size=5),
        np.array([5]),
        np.array([False]),
        observation_space=space,
        action_space=spaces.Box(-1.0, 1.0, (1,)),
    )
    other = spaces.Dict(
        {"observation": spaces.Box(-np.inf, np.inf, (3,)), "achieved_goal": spaces.Box(-np.inf, np.inf, (2,))}
    )
    with pytest.raises(DatasetError, match="Dict keys differ"):
        buffer.check_env(other, spaces.Box(-1.0, 1.0, (1,)))
    buffer.check_env(space, spaces.Box(-1.0, 1.0, (1,)))


def test_inferred_action_space_checked_against_env_bounds(data):
    buffer = load_trajectories(data)  # actions in [-1, 1], action space inferred from the data
    buffer.check_env(spaces.Box(-np.inf, np.inf, (4,)), spaces.Box(-1.0, 1.0, (2,)))
    with pytest.raises(DatasetError, match="inferred from the data"):
        buffer.check_env(spaces.Box(-np.inf, np.inf, (4,)), spaces.Box(-0.5, 0.5, (2,)))


class _BoxEnv(gym.Env):
    """Spaces only: what load_trajectories reads of an env."""

    def __init__(self, obs_dim: int, low: float, high: float, act_dim: int) -> None:
        self.observation_space = spaces.Box(-np.inf, np.inf, (obs_dim,))
        self.action_space = spaces.Box(low, high, (act_dim,))


@pytest.mark.parametrize("as_episodes", [False, True])
def test_env_given_refuses_actions_outside_its_bounds(data, as_episodes):
    """Sources without spaces take the env's; data outside its bounds is refused as without an env
    (inferred space, then check_env) and as training refuses it, not loaded with a warning."""
    source = split_episodes(data) if as_episodes else data
    load_trajectories(source, _BoxEnv(4, -1.0, 1.0, 2))  # actions in [-1, 1]: loads
    with pytest.raises(DatasetError, match="inferred from the data"):
        load_trajectories(source).check_env(spaces.Box(-np.inf, np.inf, (4,)), spaces.Box(-0.5, 0.5, (2,)))
    excess = float(np.max(np.abs(data["actions"]))) - 0.5
    with pytest.raises(DatasetError, match=f"lie up to {excess:.4g} outside the action space bounds"), \
            pytest.warns(UserWarning, match="outside the action space bounds"):
        load_trajectories(source, _BoxEnv(4, -0.5, 0.5, 2))
