"""The training fast path: bf16 autocast (``precision="bf16"``) and ``compile=True``.

bf16 must stay close to fp32: one forward within a stated tolerance, and the training loss after a
few hundred steps on a small fixed dataset within a stated band of fp32's, over several seeds. Where
bf16 is not supported the model warns and trains in fp32. Both options are saved with the model.

The models train on ``$SB3_DRDT3_TEST_DEVICE`` (default ``cpu``): ``benchmarks/gpu_check.sh`` runs this
file with ``cuda`` on a GPU machine.
"""

from __future__ import annotations

import os

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces

import sb3_drdt3.drdt3 as drdt3_module
from sb3_drdt3 import DRDT3, DT, DT3
from sb3_drdt3.data import TrajectoryBuffer

OBS, ACT, EP = 5, 2, 40
DEVICE = os.environ.get("SB3_DRDT3_TEST_DEVICE", "cpu")
BF16 = drdt3_module.bf16_support(th.device(DEVICE))[0]
needs_bf16 = pytest.mark.skipif(not BF16, reason=f"this {DEVICE}/torch has no fast bf16")


class Box5Env(gym.Env):
    observation_space = spaces.Box(-np.inf, np.inf, (OBS,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (ACT,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(OBS, np.float32), {}

    def step(self, action):
        return np.zeros(OBS, np.float32), 0.0, False, True, {}


def fixed_buffer(seed: int = 0) -> TrajectoryBuffer:
    """Episodes whose action is a fixed smooth function of the state: a loss that can fall a lot."""
    g = np.random.default_rng(seed)
    w = g.normal(size=(OBS, ACT)) / np.sqrt(OBS)
    episodes = []
    for _ in range(30):
        obs = g.normal(size=(EP, OBS)).astype(np.float32)
        act = np.tanh(obs @ w).astype(np.float32)
        episodes.append(dict(observations=obs, actions=act, rewards=(1 - np.abs(act).mean(1)).astype(np.float32)))
    env = Box5Env()
    return TrajectoryBuffer.from_episodes(episodes, env.observation_space, env.action_space)


def make(cls=DRDT3, precision="fp32", seed=0, batch_size=64, **kwargs):
    return cls("MlpSeqPolicy", Box5Env(), dataset=fixed_buffer(), batch_size=batch_size, context_len=4, learning_rate=1e-3,
               warmup_steps=10, seed=seed, precision=precision, device=DEVICE,
               policy_kwargs=dict(embed_dim=32, n_heads=2, dropout=0.1), **kwargs)


@pytest.mark.parametrize("cls", [DRDT3, DT3, DT])
def test_bf16_forward_is_close_to_fp32(cls):
    """Same weights, same batch: bf16 coarse actions within 0.03 and losses within 5 % of fp32's. (bf16 autocast
    set by hand: it runs everywhere, emulated where the CPU has no bf16 kernels, with the same rounding.)"""
    model = make(cls)
    model.setup_dataset() if hasattr(model, "setup_dataset") else model._init_from_buffer(model._get_buffer())
    model.policy.set_training_mode(False)  # no dropout: the two passes see the same network
    batch = model._get_buffer().sample(256, 4, rng=np.random.default_rng(1))
    tensors = model.policy.batch_to_tensors(batch)
    noise_seed = 7
    out = {}
    for precision in ("fp32", "bf16"):
        model._amp_dtype = th.bfloat16 if precision == "bf16" else None
        th.manual_seed(noise_seed)  # the same diffusion noise and steps in both passes
        with th.no_grad():
            with model._autocast():
                coarse = model.policy.coarse_actions(*tensors)
            out[precision] = (coarse.float(), model.compute_losses(*tensors))
    assert out["bf16"][0].dtype == th.float32
    assert (out["bf16"][0] - out["fp32"][0]).abs().max() < 0.03
    for name, value in out["fp32"][1].items():
        assert out["bf16"][1][name].dtype == th.float32  # losses are fp32 whatever the precision
        assert abs(float(out["bf16"][1][name]) - float(value)) <= 0.05 * abs(float(value)) + 1e-3, name


@pytest.mark.parametrize("cls", [DT3, pytest.param(DRDT3, marks=needs_bf16)])
def test_bf16_training_loss_stays_in_the_fp32_band(cls, monkeypatch):
    """200 steps, 3 seeds each: bf16's final loss (mean of the last 50 steps) within 10 % of fp32's,
    and both fall to less than half their first-50-step loss (so the band is not vacuous). Where the CPU has no
    bf16 kernels DT3 is told it has (emulated bf16: slower, the same rounding), so the band is checked on every
    machine; DRDT3 (3x the cost emulated) where bf16 is native."""
    if not BF16:
        monkeypatch.setattr(drdt3_module, "bf16_support", lambda device: (True, ""))
    finals = {}
    for precision in ("fp32", "bf16"):
        per_seed = []
        for seed in range(3):
            model = make(cls, precision, seed, batch_size=32)
            assert model.trains_in == precision
            model.learn(1)  # loads the dataset
            losses = [float(model.train_step(model._get_buffer())["loss"]) for _ in range(200)]
            assert np.mean(losses[-50:]) < 0.5 * np.mean(losses[:50])
            per_seed.append(np.mean(losses[-50:]))
        finals[precision] = float(np.mean(per_seed))
    assert abs(finals["bf16"] - finals["fp32"]) <= 0.10 * finals["fp32"], finals


def test_emulated_bf16_on_a_gpu_counts_as_unsupported(monkeypatch):
    """Pre-Ampere GPUs (V100, T4) emulate bf16, slower than fp32: like a CPU without bf16 kernels, the model
    warns and trains in fp32 there (torch's own check counts emulation as support)."""
    monkeypatch.setattr(th.cuda, "is_bf16_supported", lambda including_emulation=True: including_emulation)
    assert drdt3_module.bf16_support(th.device("cuda")) == (False, "this GPU has no native bf16")
    monkeypatch.setattr(th.cuda, "is_bf16_supported", lambda including_emulation=True: True)
    assert drdt3_module.bf16_support(th.device("cuda"))[0]


def test_unsupported_bf16_warns_and_trains_in_fp32(monkeypatch):
    monkeypatch.setattr(drdt3_module, "bf16_support", lambda device: (False, "no AMX on this test CPU"))
    with pytest.warns(UserWarning, match="precision='bf16' is not supported here .*no AMX.*fp32") as record:
        model = make(DT3, "bf16")
        model.setup_dataset()  # (rebuilds the policy: the timestep table is sized from the data)
        model.learn(3)
    assert sum("precision='bf16'" in str(w.message) for w in record) == 1  # once, not once per rebuild
    assert model._amp_dtype is None and model.trains_in == "fp32"
    assert not th.is_autocast_enabled(th.device(DEVICE).type)
    assert np.isfinite(float(model.train_step(model._get_buffer())["loss"]))
    assert model.precision == "bf16"  # what the user asked stays the setting (another machine may have it)


def test_bad_precision_is_refused():
    with pytest.raises(ValueError, match="precision must be 'fp32' or 'bf16'"):
        make(DT3, "fp16")


def test_precision_and_compile_are_saved(tmp_path):
    model = make(DT3, "bf16", compile=False)
    model.learn(2)
    model.save(tmp_path / "m")
    loaded = DT3.load(tmp_path / "m", env=Box5Env(), dataset=fixed_buffer(), device=DEVICE)
    assert loaded.precision == "bf16" and loaded.compile is False
    assert loaded._amp_dtype == (th.bfloat16 if BF16 else None)
    assert loaded.trains_in == ("bf16" if BF16 else "fp32")
    assert make(DT3, "fp32").trains_in == "fp32"


def test_compiled_step_matches_eager_step():
    """compile=True computes the same losses as eager on the same batch (fp32, no dropout)."""
    eager, compiled = make(DT3, seed=3), make(DT3, seed=3, compile=True)
    compiled.policy.load_state_dict(eager.policy.state_dict())
    for m in (eager, compiled):
        m.policy.set_training_mode(False)
    batch = eager._get_buffer().sample(32, 4, rng=np.random.default_rng(2))
    tensors = eager.policy.batch_to_tensors(batch)
    ref = eager.compute_losses(*tensors)["loss"]
    got = compiled._loss_function()(*tensors)["loss"]
    assert compiled._loss_function() is compiled._loss_function()  # compiled once, reused
    th.testing.assert_close(got, ref, rtol=1e-4, atol=1e-5)


def test_target_rule_follows_each_dataset():
    """target_return=None: eta x the best return of whichever dataset is set up last (not the first)."""
    first, second = fixed_buffer(0), fixed_buffer(1)
    model = DT3("MlpSeqPolicy", Box5Env(), dataset=first, batch_size=16, context_len=4, seed=0,
                rtg_scale_factor=1.5, policy_kwargs=dict(embed_dim=16, n_heads=2))
    assert model.target_return is None  # nothing chosen, no data set up yet
    model.setup_dataset()
    assert model.target_return == pytest.approx(1.5 * float(np.max(first.episode_returns)), rel=1e-6)
    model.setup_dataset(second)
    assert model.target_return == pytest.approx(1.5 * float(np.max(second.episode_returns)), rel=1e-6)
    model.set_target_return(7.0)  # chosen by the user: kept whatever the data
    model.setup_dataset(first)
    assert model.target_return == 7.0
