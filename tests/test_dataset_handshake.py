"""DRDT3.setup_dataset (load, check, initialise once), the target return kept in the policy's buffer,
``refiner_type`` (and the old ``refiner`` name), and zips saved before these names still loading."""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch as th
from toys import TINY, ToyEnv, toy_episodes

from sb3_drdt3 import DRDT3, DT, DT3
from sb3_drdt3.data import DatasetError, TrajectoryBuffer
from sb3_drdt3.policies import MlpSeqPolicy


def make(cls=DRDT3, **kwargs) -> DRDT3:
    kwargs = {"dataset": toy_episodes(), "batch_size": 8, "context_len": 3, "warmup_steps": 1, "seed": 0,
              "return_scale": 10.0, "policy_kwargs": dict(TINY), **kwargs}
    return cls("MlpSeqPolicy", ToyEnv(), **kwargs)


def params(model: DRDT3) -> th.Tensor:
    return th.cat([p.detach().flatten() for p in model.policy.parameters()])


def test_setup_dataset_runs_once_and_learn_uses_it(monkeypatch):
    model = make()
    calls = []
    original = DRDT3._init_from_buffer
    monkeypatch.setattr(DRDT3, "_init_from_buffer", lambda self, buf: (calls.append(buf), original(self, buf)))
    buffer = model.setup_dataset()
    assert isinstance(buffer, TrajectoryBuffer) and model.setup_dataset() is buffer
    model.learn(2, log_interval=None)
    model.learn(2, log_interval=None, reset_num_timesteps=False)
    assert len(calls) == 1
    # the paper's rule, computed here: eta (1.0) x the best episode return
    best = max(float(np.sum(ep["rewards"])) for ep in toy_episodes())
    assert model.target_return == pytest.approx(best, rel=1e-6)
    np.testing.assert_allclose(model.policy.obs_mean.numpy(), buffer.obs_mean)


def test_lazily_loaded_data_sizes_the_timestep_table_like_data_given_up_front():
    lazy = make()  # built before the data is seen: the table is guessed (ToyEnv has no time limit: 1000)
    assert lazy.policy.max_timestep == 1000
    lazy.setup_dataset()
    given = make(policy_kwargs={**TINY, "max_timestep": 8})
    assert lazy.policy.max_timestep == 8 == given.policy.max_timestep
    assert th.equal(params(lazy), params(given))  # the same network as one built with the size known
    kept = make(policy_kwargs={**TINY, "max_timestep": 50})  # a size chosen by the user stays
    kept.setup_dataset()
    assert kept.policy.max_timestep == 50


def test_setup_dataset_with_a_new_source_checks_it():
    model = make()
    model.setup_dataset()
    other = toy_episodes(seed=1)
    assert model.setup_dataset(other).n_episodes == len(other) and model.dataset is other
    wrong = [dict(ep, actions=ep["actions"][:, :1]) for ep in toy_episodes()]
    with pytest.raises(DatasetError, match="action space"):
        model.setup_dataset(wrong)
    with pytest.raises(DatasetError, match="none was given"):
        DRDT3("MlpSeqPolicy", ToyEnv(), policy_kwargs=dict(TINY)).setup_dataset()


def test_refused_data_leaves_the_model_with_its_own():
    """setup_dataset(source) checks the new data before switching to it: after a refusal the model keeps its
    data, and a later learn trains on that (not on the refused data)."""
    model = make()
    model.setup_dataset()
    kept = model._buffer
    outside = [dict(ep, actions=ep["actions"] * 10.0) for ep in toy_episodes(seed=1)]  # ToyEnv's bounds are small
    bad = TrajectoryBuffer.from_episodes(outside)
    with pytest.raises(DatasetError, match="outside"):
        model.setup_dataset(bad)
    assert model._buffer is kept and model.dataset is not bad
    model.learn(2, log_interval=None)
    assert model._buffer is kept
    with pytest.raises(DatasetError, match="outside"):  # (as a fresh model refuses it)
        make(dataset=bad).learn(1, log_interval=None)


def test_flat_arrays_for_a_dict_observation_env():
    """Flat D4RL-style arrays fit a Dict-observation env whose observations flatten to as many numbers (as
    load_trajectories(data, env) reads them): the model trains on them and acts on the env's Dict observations
    as a model given the same data as episodes of Dicts does."""
    from toys import ToyDictEnv

    episodes = toy_episodes(dict_obs=True)
    keys = ["observation", "desired_goal"]  # (the documented flattening order: sb3_drdt3.data.spaces)
    flat = {
        "observations": np.concatenate([np.concatenate([ep["observations"][k] for k in keys], axis=-1)[:-1]
                                        for ep in episodes]),
        "actions": np.concatenate([ep["actions"] for ep in episodes]),
        "rewards": np.concatenate([ep["rewards"] for ep in episodes]),
        "terminals": np.concatenate([np.eye(len(ep["rewards"]), dtype=bool)[-1] for ep in episodes]),
        "timeouts": np.concatenate([np.zeros(len(ep["rewards"]), bool) for ep in episodes]),
    }
    model = DRDT3("MlpSeqPolicy", ToyDictEnv(), dataset=flat, batch_size=8, context_len=3, warmup_steps=1, seed=0,
                  return_scale=10.0, policy_kwargs=dict(TINY))
    buffer = model.setup_dataset()
    assert buffer.n_steps == len(flat["rewards"])
    as_dicts = DRDT3("MlpSeqPolicy", ToyDictEnv(), dataset=episodes, batch_size=8, context_len=3, warmup_steps=1,
                     seed=0, return_scale=10.0, policy_kwargs=dict(TINY))
    for m in (model, as_dicts):
        m.learn(2, log_interval=None)
    np.testing.assert_allclose(model.policy.obs_mean.numpy(), as_dicts.policy.obs_mean.numpy(), rtol=1e-6)
    obs = ToyDictEnv().reset(seed=0)[0]
    np.testing.assert_allclose(model.predict(obs, deterministic=True)[0], as_dicts.predict(obs, deterministic=True)[0],
                               rtol=1e-5, atol=1e-6)


def test_untrained_weights_on_a_model_that_has_seen_data_take_the_data_again():
    """Restoring a model's initial weights (taken before its data was seen: no statistics, no target) after a
    learn, as one does to restart training: the model takes the data's statistics and target again, as a fresh
    model does, instead of training on unnormalised observations from a zero target."""
    model = make(policy_kwargs={**TINY, "max_timestep": 8})
    initial = {k: ({n: t.clone() for n, t in v.items()} if k == "policy" else v)
               for k, v in model.get_parameters().items()}
    model.learn(2, log_interval=None)
    best = max(float(np.sum(ep["rewards"])) for ep in toy_episodes())
    model.set_parameters(initial)
    model.learn(2, log_interval=None)
    assert bool(model.policy.stats_initialized)
    # (the data's own mean over every step's observation, the final next-observation aside)
    data_mean = np.concatenate([ep["observations"][:-1] for ep in toy_episodes()]).mean(axis=0)
    np.testing.assert_allclose(model.policy.obs_mean.numpy(), data_mean, rtol=1e-5, atol=1e-6)
    assert model.target_return == pytest.approx(best, rel=1e-6)
    assert float(model.policy.target_return) == pytest.approx(best, rel=1e-6)


def test_initial_weights_taken_before_the_data_resized_the_table_restore_after_learn():
    """A model given its dataset lazily has a guessed timestep table (1000 rows) until its data is seen, which
    resizes it (8 rows). Its initial weights, restored after a learn, bring their own size: the model is the
    initial one again (every tensor equal), with the data's statistics, and trains on. Trained weights of
    another size are refused with the sizes and the fix, the model unchanged."""
    model = make()
    assert model.policy.max_timestep == 1000
    start = model.get_parameters()
    initial = {n: t.clone() for n, t in start["policy"].items()}
    model.learn(2, log_interval=None)
    assert model.policy.max_timestep == 8
    model.set_parameters({**start, "policy": initial})
    restored = model.policy.state_dict()
    assert restored["dt3.embed_timestep.weight"].shape[0] == 1000
    for name, tensor in initial.items():
        if name not in ("stats_initialized", "obs_mean", "obs_std", "target_return"):
            assert th.equal(restored[name], tensor), name
    data_mean = np.concatenate([ep["observations"][:-1] for ep in toy_episodes()]).mean(axis=0)
    np.testing.assert_allclose(model.policy.obs_mean.numpy(), data_mean, rtol=1e-5, atol=1e-6)
    model.learn(2, log_interval=None)
    assert np.isfinite(model.predict(ToyEnv().reset(seed=0)[0], deterministic=True)[0]).all()
    other = make(policy_kwargs={**TINY, "max_timestep": 50})
    other.learn(1, log_interval=None)
    trained = make()
    trained.learn(1, log_interval=None)
    before = {n: t.clone() for n, t in trained.policy.state_dict().items()}
    with pytest.raises(ValueError, match=r"50 rows but this model's has 8 .*max_timestep=50"):
        trained.set_parameters(other.get_parameters())
    assert all(th.equal(before[n], t) for n, t in trained.policy.state_dict().items())


def test_target_return_lives_in_the_policy_buffer():
    model = make()
    assert model.target_return is None  # not chosen, no dataset yet
    model.set_target_return(-3.5)
    assert model.target_return == -3.5 and float(model.policy.target_return) == -3.5
    model.setup_dataset()
    assert model.target_return == -3.5  # a chosen target is not replaced by the rule
    model.target_return = 7.0
    assert float(model.policy.target_return) == 7.0
    model.target_return = None  # back to the rule, at once since the data is set up
    best = max(float(np.sum(ep["rewards"])) for ep in toy_episodes())
    assert model.target_return == pytest.approx(best, rel=1e-6)
    assert make(target_return=12.0).target_return == 12.0


def test_target_return_survives_save_and_load(tmp_path: Path):
    model = make(target_return=4.25)
    model.learn(2, log_interval=None)
    model.save(tmp_path / "m.zip")
    data = json.loads(zipfile.ZipFile(tmp_path / "m.zip").read("data"))
    assert "target_return" not in data  # one home: the policy's weights
    loaded = DRDT3.load(tmp_path / "m.zip", env=ToyEnv())
    assert loaded.target_return == 4.25
    assert DRDT3.load(tmp_path / "m.zip", env=ToyEnv(), target_return=-1.0).target_return == -1.0
    untrained = make()
    untrained.save(tmp_path / "u.zip")
    again = DRDT3.load(tmp_path / "u.zip", env=ToyEnv(), dataset=toy_episodes())
    assert again.target_return is None
    again.setup_dataset()
    assert again.target_return == pytest.approx(max(float(np.sum(ep["rewards"])) for ep in toy_episodes()), rel=1e-6)


def test_load_with_target_none_applies_the_rule_at_once(tmp_path: Path):
    """load(target_return=None) replaces the saved target by the rule before any learn/setup_dataset,
    so predict acts with the rule's target; without a dataset it says what to pass."""
    model = make(target_return=4.25)
    model.learn(2, log_interval=None)
    model.save(tmp_path / "m.zip")
    best = max(float(np.sum(ep["rewards"])) for ep in toy_episodes())
    loaded = DRDT3.load(tmp_path / "m.zip", env=ToyEnv(), dataset=toy_episodes(), target_return=None)
    assert loaded.target_return == pytest.approx(best, rel=1e-6)
    assert float(loaded.policy.target_return) == pytest.approx(best, rel=1e-6)  # what predict starts from
    with pytest.raises(DatasetError, match="target_return=None .* pass dataset="):
        DRDT3.load(tmp_path / "m.zip", env=ToyEnv(), target_return=None)


def _rewrite_zip(path: Path, out: Path, edit) -> None:
    """Write ``path`` to ``out`` with its ``data`` member changed in place by ``edit(data)``."""
    with zipfile.ZipFile(path) as src:
        members = {name: src.read(name) for name in src.namelist()}
    data = json.loads(members["data"])
    edit(data)
    members["data"] = json.dumps(data).encode()
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as dst:
        for name, content in members.items():
            dst.writestr(name, content)
    out.write_bytes(buf.getvalue())


def _as_old_zip(path: Path, out: Path, target_return: float | None) -> None:
    """Rewrite a zip's data as models saved before setup_dataset / refiner_type wrote it."""

    def edit(data: dict) -> None:
        data["refiner"] = data.pop("refiner_type")
        data.pop("_target_return_rule")
        data["target_return"] = target_return

    _rewrite_zip(path, out, edit)


def test_zips_saved_before_the_renames_still_load(tmp_path: Path):
    model = make(DT3, target_return=2.5)
    model.learn(2, log_interval=None)
    model.save(tmp_path / "new.zip")
    _as_old_zip(tmp_path / "new.zip", tmp_path / "old.zip", 2.5)
    old = DT3.load(tmp_path / "old.zip", env=ToyEnv())
    assert old.refiner_type is None and old.policy.refiner is None and old.target_return == 2.5
    assert "refiner" not in old.__dict__ and "target_return" not in old.__dict__
    obs = ToyEnv().reset(seed=0)[0]
    np.testing.assert_array_equal(old.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    old.save(tmp_path / "resaved.zip")
    assert "refiner" not in json.loads(zipfile.ZipFile(tmp_path / "resaved.zip").read("data"))
    _as_old_zip(tmp_path / "new.zip", tmp_path / "old_none.zip", None)
    assert DT3.load(tmp_path / "old_none.zip", env=ToyEnv()).target_return is None


def _strip_zip(path: Path, out: Path, entries: tuple[str, ...] = (), policy_kwargs: tuple[str, ...] = ()) -> None:
    """Write ``path`` to ``out`` without the ``data`` entries ``entries`` and the ``policy_kwargs`` keys
    ``policy_kwargs``: a zip saved before those existed (or were recorded)."""

    def edit(data: dict) -> None:
        for name in entries:
            data.pop(name)
        for name in policy_kwargs:
            data["policy_kwargs"].pop(name)

    _rewrite_zip(path, out, edit)


def test_new_zips_record_the_head_count(tmp_path: Path):
    """A later change of the default head count cannot change a saved network: every zip says its count,
    outside the user's policy_kwargs (which load(policy_kwargs=...) must still match)."""
    model = make(DT, policy_kwargs={"embed_dim": 16, "dropout": 0.0})  # n_heads left to the default
    model.save(tmp_path / "m.zip")
    data = json.loads(zipfile.ZipFile(tmp_path / "m.zip").read("data"))
    assert data["_policy_defaults"] == {"n_heads": model.policy.n_heads} and model.policy.n_heads == 4
    assert "n_heads" not in data["policy_kwargs"]
    assert DT.load(tmp_path / "m.zip", env=ToyEnv(), policy_kwargs=model.policy_kwargs).policy.n_heads == 4


class TwoHeadPolicy(MlpSeqPolicy):
    """A user's policy that fixes the head count itself (its __init__ does not take n_heads)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, n_heads=2, **kwargs)


def test_a_policy_that_sets_its_own_head_count_rebuilds_and_loads(tmp_path: Path):
    model = DRDT3(TwoHeadPolicy, ToyEnv(), dataset=toy_episodes(), batch_size=8, context_len=3, warmup_steps=1,
                  seed=0, return_scale=10.0, policy_kwargs={"embed_dim": 16, "dropout": 0.0})
    model.learn(2, log_interval=None)  # (the first learn rebuilds the policy at the data's timestep table)
    model.save(tmp_path / "m.zip")
    loaded = DRDT3.load(tmp_path / "m.zip", env=ToyEnv())
    assert loaded.policy.n_heads == 2 and type(loaded.policy) is TwoHeadPolicy


@pytest.mark.parametrize("cls", [DRDT3, DT])
def test_zips_from_before_the_head_count_and_reduction_load_as_trained(tmp_path: Path, cls):
    """0.1 zips: one head by default (not today's 4) and the DT3 loss' mean over action dimensions (not the
    sum): both restored, so the loaded model acts and trains as the saved one. DT's GPT weights fit any
    head count, so a wrong count would load silently and act differently."""
    model = make(cls, policy_kwargs={"embed_dim": 16, "n_heads": 1, "dropout": 0.0}, dt3_loss_reduction="mean")
    model.learn(3, log_interval=None)
    model.save(tmp_path / "new.zip")
    _strip_zip(tmp_path / "new.zip", tmp_path / "old.zip", policy_kwargs=("n_heads",),
               entries=("dt3_loss_reduction", "_policy_defaults", "_target_return_applied", "window_sampling"))
    for trusted in (False, True):
        old = cls.load(tmp_path / "old.zip", env=ToyEnv(), dataset=toy_episodes(), trusted=trusted)
        assert old.policy.n_heads == 1 and old.dt3_loss_reduction == "mean" and old.window_sampling == "start"
        obs = ToyEnv().reset(seed=0)[0]
        np.testing.assert_allclose(old.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0],
                                   atol=1e-6)
        batch = model.policy.batch_to_tensors(model._buffer.sample(8, 3, rng=np.random.default_rng(1)))
        expected = model.compute_losses(*batch)["dt3_loss"].item()
        assert old.compute_losses(*batch)["dt3_loss"].item() == pytest.approx(expected, rel=1e-5)


def test_zip_without_a_head_count_takes_it_from_the_ttt_state(tmp_path: Path):
    """A zip of the era after the default became 4 but before zips recorded it: TTT's state says the count
    (2 here, where the era alone would say 4); a load kwarg or the user's policy_kwargs replacement wins."""
    model = make(DT3, policy_kwargs={"embed_dim": 16, "n_heads": 2, "dropout": 0.0})
    model.learn(2, log_interval=None)
    model.save(tmp_path / "new.zip")
    _strip_zip(tmp_path / "new.zip", tmp_path / "old.zip", policy_kwargs=("n_heads",), entries=("_policy_defaults",))
    old = DT3.load(tmp_path / "old.zip", env=ToyEnv())
    assert old.policy.n_heads == 2 and old.dt3_loss_reduction == "sum"
    obs = ToyEnv().reset(seed=0)[0]
    np.testing.assert_array_equal(old.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    assert DT3.load(tmp_path / "old.zip", env=ToyEnv(), dt3_loss_reduction="mean").dt3_loss_reduction == "mean"


def test_set_parameters_brings_the_target_return(tmp_path: Path):
    """Weights moved into a fresh model (``set_parameters``) bring the target the trained model acts on:
    ``target_return`` reports it, ``evaluate`` runs and a later ``learn`` keeps it (SB3 users copy weights
    this way). From a zip they also bring whether it was chosen or the paper's rule's (which then applies to
    the new model's data), and a source without a target leaves none."""
    trained = make(target_return=12.5)
    trained.learn(2, log_interval=None)
    trained.save(tmp_path / "m.zip")
    for source in (trained.get_parameters(), tmp_path / "m.zip"):
        fresh = make()
        fresh.set_parameters(source)
        assert fresh.target_return == pytest.approx(12.5)
        fresh.learn(1, log_interval=None)
        assert fresh.target_return == pytest.approx(12.5)
        assert float(fresh.policy.target_return) == pytest.approx(12.5)
    best = max(float(np.sum(ep["rewards"])) for ep in toy_episodes())
    by_rule = make()  # the paper's rule (target_return=None)
    by_rule.learn(2, log_interval=None)
    by_rule.save(tmp_path / "rule.zip")
    half = [{**ep, "rewards": ep["rewards"] / 2} for ep in toy_episodes()]
    fresh = make(dataset=half)
    fresh.set_parameters(tmp_path / "rule.zip")
    fresh.learn(1, log_interval=None)
    assert fresh.target_return == pytest.approx(best / 2, rel=1e-6)  # the rule, on this model's data
    cleared = make(target_return=3.0)
    cleared.target_return = None  # no target (before any data)
    cleared.save(tmp_path / "none.zip")
    for source in (cleared.get_parameters(), tmp_path / "none.zip"):
        fresh = make()
        fresh.set_parameters(source)
        assert fresh.target_return is None
        fresh.setup_dataset()
        assert fresh.target_return == pytest.approx(best, rel=1e-6)


def test_window_sampling_option(tmp_path: Path):
    """window_sampling="end" reaches the training windows (the same draws as align="end") and the zip; a
    wrong value is refused with the choices."""
    model = make(window_sampling="end")
    model.setup_dataset()
    drawn = []
    original = model._buffer.sample
    model._buffer.sample = lambda *a, **k: drawn.append(k.get("align")) or original(*a, **k)
    model.learn(2, log_interval=None)
    assert drawn == ["end", "end"]
    model.save(tmp_path / "m.zip")
    assert DRDT3.load(tmp_path / "m.zip", env=ToyEnv()).window_sampling == "end"
    with pytest.raises(ValueError, match="window_sampling must be 'start'.* or 'end'"):
        make(window_sampling="middle")


def test_target_return_none_leaves_no_stale_target():
    """Setting ``target_return = None`` before the data is set up: ``predict`` no longer starts from the old
    target (the property says None, and the buffer agrees), and the data's rule applies once it is set up."""
    model = make(target_return=7.0)
    model.target_return = None
    assert model.target_return is None and float(model.policy.target_return) == 0.0
    model.setup_dataset()
    best = max(float(np.sum(ep["rewards"])) for ep in toy_episodes())
    assert model.target_return == pytest.approx(best, rel=1e-6)


def test_refiner_type_and_its_old_name():
    assert make(refiner_type=None).policy.refiner is None
    model = make(refiner=None)  # the old argument name (rl-zoo YAML key)
    assert model.refiner_type is None and model.policy.refiner is None
    with pytest.deprecated_call():
        assert model.refiner is None
    assert make().refiner_type == "diffusion" and make().policy.refiner is not None
    with pytest.raises(ValueError, match="refiner_type must be 'diffusion' or None"):
        make(refiner_type="gaussian")
