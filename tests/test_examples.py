"""The quickstart and every example run end to end at a tiny budget on locally built data."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import gymnasium as gym
import minari
import numpy as np
import pytest

from sb3_drdt3.data import collect_dataset, load_trajectories

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def load_example(name: str):
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_quickstart_dataset_has_mixed_quality(minari_tmp):
    from sb3_drdt3.quickstart import (
        QUICKSTART_DATASET,
        build_quickstart_dataset,
        inverted_pendulum_controller,
    )

    build_quickstart_dataset(episodes_per_level=3)
    buffer = load_trajectories(QUICKSTART_DATASET)
    assert buffer.n_episodes == 12  # whole episodes only
    returns = buffer.episode_returns
    # The lowest-noise quarter balances much longer than the uniform-random quarter.
    assert returns[:3].mean() > returns[-3:].mean() + 100
    assert buffer.ref_max_score == 1000.0
    assert buffer.ref_min_score == pytest.approx(returns[-3:].mean())
    # The first quarter's actions are the controller's plus noise of std 0.5 (before clipping).
    start, length = buffer.episode_starts[0], buffer.episode_lengths[0]
    obs, actions = buffer.observations[start : start + length], buffer.actions[start : start + length]
    residual = actions[:, 0] - np.stack([inverted_pendulum_controller(o) for o in obs])[:, 0]
    inside = np.abs(actions[:, 0]) < 3.0
    assert abs(residual[inside].std() - 0.5) < 0.1 and abs(residual[inside].mean()) < 0.1


def test_quickstart_runs_and_writes_its_outputs(minari_tmp, tmp_path, capsys):
    from sb3_drdt3.quickstart import run_quickstart

    rows = run_quickstart(
        steps=20, output=str(tmp_path / "qs"), eval_episodes=1, progress_bar=False, curve_points=2,
        curve_episodes=1,
    )
    assert set(rows) == {"behaviour data", "DT", "DRDT3"}
    for name in ("dt_model.zip", "drdt3_model.zip", "curves.csv", "curves.png"):
        assert (tmp_path / "qs" / name).exists(), name
    out = capsys.readouterr().out
    assert "behaviour data" in out and "DRDT3" in out and "normalised" in out
    lines = (tmp_path / "qs" / "curves.csv").read_text().splitlines()
    assert lines[0] == "algo,step,eval_return,loss" and len(lines) == 1 + 2 * 2


def test_train_hopper_medium_example(minari_tmp, tmp_path):
    collect_dataset("Hopper-v5", None, "test/hopper/random-v0", 300, seed=0)
    mean = load_example("train_hopper_medium").main(
        ["--dataset", "test/hopper/random-v0", "--steps", "10", "--batch-size", "16", "--eval-episodes", "1",
         "--logdir", str(tmp_path / "runs"), "--save", str(tmp_path / "m")]
    )
    assert np.isfinite(mean)
    assert (tmp_path / "m.zip").exists() and (tmp_path / "runs" / "eval" / "evaluations.npz").exists()
    assert any((tmp_path / "runs").glob("DRDT3_*"))  # TensorBoard run folder


def test_custom_env_dataset_example(minari_tmp):
    mean = load_example("custom_env_dataset").main(
        ["--behaviour-steps", "200", "--dataset-steps", "400", "--steps", "10"]
    )
    assert np.isfinite(mean)
    assert load_trajectories("custom/pendulum/sac-v0").n_steps == 400


def test_evaluate_target_returns_example(minari_tmp, tmp_path):
    results = load_example("evaluate_target_returns").main(
        ["--steps", "10", "--episodes", "1", "--targets", "10", "500", "--plot", str(tmp_path / "t.png")]
    )
    assert [r.target_return for r in results] == [10, 500]
    assert (tmp_path / "t.png").exists()
    from sb3_drdt3.quickstart import EXAMPLES_DATASET

    assert set(minari.list_local_datasets()) == {EXAMPLES_DATASET}


def test_evaluate_target_returns_example_loads_a_dt_file_as_a_dt(tmp_path):
    """--model with a DT zip: loaded by the class that saved it (no class warning), and evaluated."""
    import warnings

    from toys import ToyEnv, toy_episodes

    from sb3_drdt3 import DT

    dt = DT("MlpSeqPolicy", ToyEnv(), dataset=toy_episodes(), batch_size=8, context_len=3, seed=0,
            policy_kwargs={"embed_dim": 16, "n_heads": 1})
    dt.learn(2, log_interval=None)
    dt.save(tmp_path / "dt")
    if "ToyEnvForExamples-v0" not in gym.registry:
        gym.register("ToyEnvForExamples-v0", entry_point=ToyEnv)
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message=".*loaded here as a")
        results = load_example("evaluate_target_returns").main(
            ["--model", str(tmp_path / "dt.zip"), "--env", "ToyEnvForExamples-v0", "--episodes", "1", "--targets", "5",
             "--plot", str(tmp_path / "t.png")])
    assert [r.target_return for r in results] == [5]


def test_ablations_example(minari_tmp):
    from sb3_drdt3.quickstart import EXAMPLES_DATASET, QUICKSTART_DATASET

    scores = load_example("ablations").main(["--steps", "5", "--episodes", "1"])
    assert set(scores) == {"DT", "DT3", "DRDT3"} and all(np.isfinite(list(scores.values())))
    # the examples' smaller build never replaces the quickstart's dataset
    assert set(minari.list_local_datasets()) == {EXAMPLES_DATASET}
    assert EXAMPLES_DATASET != QUICKSTART_DATASET


def test_quickstart_build_leaves_no_part_datasets_after_an_interrupt(minari_tmp, monkeypatch):
    import sb3_drdt3.data
    from sb3_drdt3.quickstart import build_quickstart_dataset

    def interrupted(*args, **kwargs):
        assert len(minari.list_local_datasets()) == 4  # the four noise levels' parts exist at this point
        raise KeyboardInterrupt

    monkeypatch.setattr(sb3_drdt3.data, "concatenate_datasets", interrupted)
    with pytest.raises(KeyboardInterrupt):
        build_quickstart_dataset(episodes_per_level=1)
    assert minari.list_local_datasets() == {}


def test_quickstart_on_a_dataset_it_cannot_get_says_so(minari_tmp, tmp_path, monkeypatch):
    from sb3_drdt3.data import DatasetError
    from sb3_drdt3.quickstart import run_quickstart

    def offline(*args, **kwargs):
        raise ConnectionError("no route to host")

    monkeypatch.setattr(minari, "load_dataset", offline)
    with pytest.raises(DatasetError, match=r"'none/such/data-v0' is not in the local Minari store .* \(ConnectionError: no route to host\)"):
        run_quickstart(dataset="none/such/data-v0", output=str(tmp_path / "qs"), steps=5)
    assert not (tmp_path / "qs").exists()
