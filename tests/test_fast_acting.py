"""The eager acting fast path (sb3_drdt3/fast_acting.py) computes what ``SeqPolicy.act`` computes.

References: ``policy.act`` (the module path) in float32, and the same module path in float64 to
tell float32 rounding apart from a wrong formula: the fast path must be as close to the float64
result as the module path itself is (it reorders some sums, so bit equality is not expected).
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch as th
from gymnasium import spaces

import sb3_drdt3.policies as policies_module
from sb3_drdt3.fast_acting import fast_actor
from sb3_drdt3.policies import SeqPolicy

OBS, ACT = spaces.Box(-np.inf, np.inf, (11,), np.float64), spaces.Box(-1.0, 2.0, (3,), np.float32)

CONFIGS = {
    "DRDT3": {},
    "DT3": {"refiner_type": None},
    "DT": {"refiner_type": None, "sequence_model": "gpt"},
    "DT+refiner": {"sequence_model": "gpt"},
    "coarse_state": {"refiner_condition": "coarse_state"},
    "coarse_hidden": {"refiner_condition": "coarse_hidden"},
    "2 heads, 2 layers": {"n_heads": 2, "n_layers": 2},
    "wx inner": {"ttt_inner": "wx"},
    "block MLP, 2 layers": {"block_mlp": True, "n_layers": 2},
    "plain MLP, 2 refiner blocks": {"refiner_kwargs": {"mlp": "plain", "n_blocks": 2}},
    "no clipping": {"refiner_kwargs": {"clip_denoised": False}},
    "odd freq_dim": {"refiner_kwargs": {"freq_dim": 15}},  # (the step embedding's zero column)
}


def make_policy(seed: int = 0, **kwargs) -> SeqPolicy:
    """A small policy with every parameter moved off its init (the refiner's zero-init layers included)."""
    th.manual_seed(seed)
    policy = SeqPolicy(OBS, ACT, lambda _: 1e-3, embed_dim=32, **kwargs)
    with th.no_grad():
        for p in policy.parameters():
            p.add_(0.05 * th.randn_like(p))
    rng = np.random.default_rng(seed)
    policy.set_statistics(rng.normal(size=11).astype(np.float32), rng.uniform(0.5, 2.0, 11).astype(np.float32))
    policy.set_target_return(3.0)
    return policy.eval()


def random_context(policy: SeqPolicy, n_envs: int, seed: int = 1):
    """A context with left padding of every length (row 0 full), big timesteps (clamped) and padding garbage."""
    rng = np.random.default_rng(seed)
    k = policy.context_len
    lengths = rng.integers(1, k + 1, n_envs)
    lengths[0] = k
    return policies_module.SeqContext(
        states=rng.normal(0, 2, (n_envs, k, policy.obs_dim)).astype(np.float32),
        actions=rng.uniform(-1, 1, (n_envs, k, policy.act_dim)).astype(np.float32),
        returns_to_go=rng.normal(0, 1000, (n_envs, k)).astype(np.float32),
        timesteps=rng.integers(0, 1200, (n_envs, k)),
        lengths=lengths,
    )


def module_act(policy: SeqPolicy, context, deterministic: bool, seed: int, dtype=th.float32) -> th.Tensor:
    """``policy.act`` on ``context`` (inputs cast to ``dtype``), the noise drawn after ``manual_seed(seed)``."""
    k = policy.context_len
    mask = th.as_tensor(np.arange(k)[None, :] >= (k - context.lengths)[:, None])
    floats = [th.as_tensor(x).to(dtype) for x in context[:3]]
    th.manual_seed(seed)
    with th.inference_mode():
        return policy.act(*floats, th.as_tensor(context.timesteps), mask, deterministic=deterministic).double()


@pytest.mark.parametrize("name", list(CONFIGS))
def test_fast_path_matches_act(name):
    policy = make_policy(**CONFIGS[name])
    policy64 = copy.deepcopy(policy).double()
    for n_envs in (1, 16):
        context = random_context(policy, n_envs)
        for deterministic in (True, False):
            th.manual_seed(7)
            with th.inference_mode():
                actor = fast_actor(policy)
                assert actor is not None
                fast = actor(context, deterministic).double()
            ref = module_act(policy, context, deterministic, seed=7)
            # (the stochastic float64 chain draws its noise in float64: compare it deterministic only)
            assert fast.shape == (n_envs, policy.act_dim)
            # float32 against float32: both round (the perturbed weights reach ~1e-5 apart, the
            # coarse_state config 1.05e-5); the float64 check below is the strict one
            np.testing.assert_allclose(fast, ref, rtol=0, atol=5e-5)
            if deterministic:
                exact = module_act(policy64, context, True, seed=7, dtype=th.float64)
                own_error = float((ref - exact).abs().max())
                # (float32 rounding in another operation order: 1.8e-6 on a Zen 2 CPU's AVX2 kernels, session 16,
                # against act's own 2.7e-7 there; a wrong operation is off by far more than 1e-5)
                assert float((fast - exact).abs().max()) <= 2 * own_error + 4e-6, (name, n_envs)


def test_stochastic_draws_follow_the_seed():
    """Same seed, same noise: the fast sampler draws ``randn((N, B, A))`` once, as ``refiner.sample``."""
    policy = make_policy()
    context = random_context(policy, 4)
    with th.inference_mode():
        draws = []
        for _ in range(2):
            th.manual_seed(3)
            draws.append(fast_actor(policy)(context, False))
        th.manual_seed(4)
        other = fast_actor(policy)(context, False)
    th.testing.assert_close(draws[0], draws[1], rtol=0, atol=0)
    assert not th.equal(draws[0], other)


def test_predict_rollout_matches_module_path(monkeypatch):
    """A rolling 16-env rollout with episode starts and rewards: at every step, predict gives the same
    actions and context as with the fast path switched off, from the same state."""
    policy = make_policy()
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(12, 16, 11)).astype(np.float32)
    rewards = rng.normal(size=(12, 16)).astype(np.float32)
    starts = rng.random((12, 16)) < 0.1
    starts[0] = True
    fast_actor_on = policies_module.fast_actor
    state = None
    for t in range(len(obs)):
        monkeypatch.setattr(policies_module, "fast_actor", lambda policy: None)
        ref_actions, ref_state = policy.predict(obs[t], state, starts[t], deterministic=True, rewards=rewards[t])
        monkeypatch.setattr(policies_module, "fast_actor", fast_actor_on)
        actions, state = policy.predict(obs[t], state, starts[t], deterministic=True, rewards=rewards[t])
        # (float32 rounding of this strongly perturbed policy reaches ~1e-5; the float64 comparison of
        # test_fast_path_matches_act is the exact check)
        np.testing.assert_allclose(actions, ref_actions, rtol=0, atol=5e-5)
        for fast, ref in zip(state, ref_state):
            np.testing.assert_allclose(fast, ref, rtol=0, atol=5e-5)


def test_prepared_weights_follow_updates():
    """In-place parameter updates (an optimizer step) and new statistics are picked up."""
    policy = make_policy()
    context = random_context(policy, 3)
    with th.inference_mode():
        before = fast_actor(policy)(context, True)
    with th.no_grad():
        for p in policy.parameters():
            p.add_(0.05 * th.randn_like(p))
    policy.set_statistics(np.zeros(11, np.float32), np.ones(11, np.float32))
    with th.inference_mode():
        after = fast_actor(policy)(context, True).double()
    assert not th.allclose(before.double(), after)
    np.testing.assert_allclose(after, module_act(policy, context, True, seed=0), rtol=0, atol=1e-5)


@pytest.mark.parametrize("fused", [True, False, "deep copy"])
def test_prepared_weights_follow_the_policys_own_optimizer(fused):
    """Steps of the policy's own optimizer between two acting calls are picked up, the default fused
    AdamW included (its CPU step updates the parameters in place without moving their version counters,
    so the actor's own check cannot see it), also in a deep copy of the policy (torch's optimizer comes
    back from a copy without its hooks). Reference: the module path on the trained weights."""
    policy = make_policy()
    if fused == "deep copy":
        policy = copy.deepcopy(policy)  # (the default optimizer: fused)
    else:
        policy.optimizer = th.optim.AdamW(policy.parameters(), lr=1e-2, fused=fused)
        policy.optimizer.register_step_post_hook(policy._weights_stepped)
    for group in policy.optimizer.param_groups:
        group["lr"] = 1e-2
    context = random_context(policy, 3)
    with th.inference_mode():
        before = fast_actor(policy)(context, True).double()
    policy.train()
    for _ in range(3):
        policy.optimizer.zero_grad()
        sum(p.square().sum() for p in policy.parameters()).backward()  # moves every parameter
        policy.optimizer.step()
    policy.eval()
    with th.inference_mode():
        after = fast_actor(policy)(context, True).double()
    reference = module_act(policy, context, True, seed=0)
    assert not th.allclose(before, reference)
    np.testing.assert_allclose(after, reference, rtol=0, atol=1e-5)


def test_the_default_optimizer_is_fused_and_hooked():
    """The policy's default optimizer is the fused AdamW whose steps the test above must survive."""
    policy = make_policy()
    assert policy.optimizer.defaults["fused"] is True
    with th.inference_mode():
        fast_actor(policy)(random_context(policy, 2), True)
    policy.optimizer.step()  # (no gradients: nothing moves, but the step hook runs)
    from sb3_drdt3.fast_acting import _ACTORS

    assert policy not in _ACTORS


def test_prepared_weights_follow_replaced_tensors():
    """Parameters replaced by other tensors (``load_state_dict(assign=True)``: nothing is updated in
    place, so no version counter moves) are picked up too, as is a replaced submodule."""
    policy, other = make_policy(seed=0), make_policy(seed=1)
    context = random_context(policy, 3)
    with th.inference_mode():
        before = fast_actor(policy)(context, True)
    policy.load_state_dict({k: v.clone() for k, v in other.state_dict().items()}, assign=True)
    with th.inference_mode():
        after = fast_actor(policy)(context, True).double()
    assert not th.allclose(before.double(), after)
    np.testing.assert_allclose(after, module_act(policy, context, True, seed=0), rtol=0, atol=1e-5)
    policy.refiner = copy.deepcopy(make_policy(seed=2).refiner)
    with th.inference_mode():
        swapped = fast_actor(policy)(context, True).double()
    np.testing.assert_allclose(swapped, module_act(policy, context, True, seed=0), rtol=0, atol=1e-5)


@pytest.mark.parametrize(
    "kwargs",
    [{"sequence_model": "attention_mamba"}, {"ttt_mini_batch_size": 4},
     {"refiner_kwargs": {"conditioning": "in_context"}}],
)
def test_other_architectures_use_the_module_path(kwargs):
    assert fast_actor(make_policy(**kwargs)) is None


def test_training_mode_and_compiled_policy_use_the_module_path():
    policy = make_policy()
    assert fast_actor(policy) is not None
    policy.train()
    assert fast_actor(policy) is None
    policy.eval()
    policy.compile()  # (lazy: nothing is compiled until the policy is called)
    assert fast_actor(policy) is None


@pytest.mark.parametrize("fast", [True, False])
def test_predict_acts_on_one_thread_for_few_envs(monkeypatch, fast):
    """With 2 torch threads, acting for up to SINGLE_THREAD_ACTING_ENVS envs runs on one thread (fast path and
    module path alike), more envs keep both threads, and the caller's thread count is restored even when
    acting raises."""
    seen: list[int] = []
    policy = make_policy()
    if fast:
        real_fast_actor = policies_module.fast_actor

        def spy_fast_actor(p):
            actor = real_fast_actor(p)
            return lambda *a: (seen.append(th.get_num_threads()), actor(*a))[1]

        monkeypatch.setattr(policies_module, "fast_actor", spy_fast_actor)
    else:
        monkeypatch.setattr(policies_module, "fast_actor", lambda p: None)
        real_act = SeqPolicy.act
        monkeypatch.setattr(SeqPolicy, "act", lambda self, *a, **k: (seen.append(th.get_num_threads()), real_act(self, *a, **k))[1])
    threads = th.get_num_threads()
    limit = policies_module.SINGLE_THREAD_ACTING_ENVS
    try:
        th.set_num_threads(2)
        rng = np.random.default_rng(0)
        for n_envs in (1, limit, limit + 1):
            obs = rng.normal(size=(n_envs, 11)).astype(np.float32)
            policy.predict(obs, None, np.ones(n_envs, bool), deterministic=True, rewards=np.zeros(n_envs, np.float32))
            assert th.get_num_threads() == 2
        assert seen == [1, 1, 2]
        # another thread acts with what it has: set_num_threads is process-wide, so only the main thread changes it
        import threading

        worker = threading.Thread(target=lambda: policy.predict(obs[:1], None, np.ones(1, bool), deterministic=True,
                                                                rewards=np.zeros(1, np.float32)))
        worker.start()
        worker.join()
        assert seen[-1] == 2 and th.get_num_threads() == 2

        def boom(*args, **kwargs):
            raise RuntimeError("acting failed")

        monkeypatch.setattr(policies_module, "fast_actor", lambda p: boom)
        with pytest.raises(RuntimeError, match="acting failed"):
            policy.predict(obs[:1], None, np.ones(1, bool), deterministic=True, rewards=np.zeros(1, np.float32))
        assert th.get_num_threads() == 2
    finally:
        th.set_num_threads(threads)
