"""The small pure parts of benchmarks/scores.py (normalisation, run keys, the results file, the table).

benchmarks/ is not a package: the script is imported from its path. Its long runs stay out of the suite.
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path
from unittest import mock

import numpy as np
import pytest

SCORES_PY = Path(__file__).resolve().parents[1] / "benchmarks" / "scores.py"
# D4RL's hopper reference returns (random, expert), as D4RL's infos module gives them.
HOPPER_RANDOM, HOPPER_EXPERT = -20.272305, 3234.3


def load_script(name: str):
    """benchmarks/<name>.py as a module (as ``benchmark_<name>``), leaving os.environ as it was (the scripts set
    OMP_NUM_THREADS for their own runs)."""
    spec = importlib.util.spec_from_file_location(f"benchmark_{name}", SCORES_PY.parent / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    with mock.patch.dict(os.environ):
        spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def scores():
    return load_script("scores")


def run(algo: str, seed: int, normalized_mean: float, **extra) -> dict:
    """A finished run record with the fields the table reads."""
    return dict(algo=algo, dataset="hopper-medium", seed=seed, steps=2000, batch_size=256, eval_episodes=10,
                target_return=3600.0, normalized_mean=normalized_mean, normalized_std=1.5,
                mean_return=100.0 * seed + 1000.0, train_s=60.0 * (seed + 1), **extra)


def test_normalise_is_d4rls_hopper_formula(scores):
    returns = [HOPPER_RANDOM, HOPPER_EXPERT, 1000.0]
    expected = [0.0, 100.0, 100.0 * (1000.0 - HOPPER_RANDOM) / (HOPPER_EXPERT - HOPPER_RANDOM)]
    np.testing.assert_allclose(scores.normalise(returns), expected, rtol=1e-12, atol=1e-9)
    assert scores.normalise(np.float32(1.0)).dtype == np.float64


def test_key_names_a_run_by_algorithm_data_seed_and_budget(scores):
    a = run("dt", 0, 50.0)
    assert scores.key(a) == ("dt", "hopper-medium", 0, 2000, 256, 3600.0)
    assert scores.key({**a, "eval_episodes": 5, "normalized_mean": 1.0}) == scores.key(a)  # results do not count
    for change in ({"seed": 1}, {"steps": 100}, {"batch_size": 64}, {"target_return": 1800.0}, {"algo": "dt3"}):
        assert scores.key({**a, **change}) != scores.key(a), change


def test_save_and_load_runs(scores, tmp_path):
    path = tmp_path / "scores.json"
    assert scores.load_runs(path) == []  # no file yet
    runs = [run("dt", 0, 50.0), {**run("bc", 1, 20.0), "error": "Traceback ..."}]
    scores.save_runs(path, runs)
    assert scores.load_runs(path) == runs
    scores.save_runs(path, runs[:1])  # replaced, not appended, and no temporary file left behind
    assert scores.load_runs(path) == runs[:1]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scores.json"]


def test_write_table(scores, tmp_path):
    runs = [
        run("dt", 0, 60.0), run("dt", 1, 70.0),
        run("drdt3", 0, 40.0, diagnostics={"coarse_mse": 0.25, "refined_mse": 0.125, "refined_minus_coarse_abs": 0.5},
            coarse_only_normalized_mean=45.0),
        run("bc", 0, 55.0),
        {**run("dt3", 0, 0.0), "error": "Traceback ..."},
    ]
    md = tmp_path / "scores.md"
    scores.write_table(runs, md)
    text = md.read_text()
    lines = text.splitlines()
    assert "Budget: **2000 gradient steps at batch 256**" in text and "seeds [0, 1]" in text
    assert "| algorithm | hopper-medium |" in lines
    # Two seeds: mean ± std of the seeds' means, the mean raw return and training minutes, "2 seeds".
    dt_cell = f"{np.mean([60.0, 70.0]):.1f} ± {np.std([60.0, 70.0]):.1f} (1050; 1.5 min, 2 seeds)"
    assert f"| {scores.LABELS['dt']} | {dt_cell} |" in lines
    # One seed: that run's mean ± std over its episodes.
    assert f"| {scores.LABELS['drdt3']} | 40.0 ± 1.5 (1000; 1.0 min) |" in lines
    assert f"| {scores.LABELS['bc']} | 55.0 ± 1.5 (1000; 1.0 min) |" in lines
    # The failed run is listed, not tabled.
    assert "Failed runs: dt3/hopper-medium/seed 0" in text
    assert not any(line.startswith(f"| {scores.LABELS['dt3']} |") for line in lines)
    assert "- hopper-medium: DRDT3 does NOT beat DT (40.0 vs 65.0)." in lines
    # Side by side with the paper, and the action-error table of runs with diagnostics.
    paper = scores.PAPER["dt"]["hopper-medium"]
    assert f"| {scores.LABELS['dt']} | 65.0 | {paper} |" in lines
    assert f"| {scores.LABELS['drdt3']} | hopper-medium | 0 | 40.0 | 45.0 | 0.2500 | 0.1250 | 0.5000 |" in lines
    # The score table's rows follow ALGOS' order.
    first = lines.index("| algorithm | hopper-medium |") + 2
    rows = lines[first : lines.index("", first)]
    assert [row.split(" | ")[0][2:] for row in rows] == [scores.LABELS[a] for a in ("bc", "dt", "drdt3")]
    # Nothing finished: no table, only the footer.
    scores.write_table([], md)
    assert "| algorithm |" not in md.read_text()


@pytest.fixture(scope="module")
def study():
    return load_script("study")


def study_run(algo: str, seed: int, last: float, curve: list[float]) -> dict:
    return {"algo": algo, "dataset": "hopper-medium", "seed": seed, "normalized_mean": last,
            "curve": [{"step": 2000 * (i + 1), "normalized_mean": v} for i, v in enumerate(curve)]}


def test_gap_noise_from_seeds_or_from_the_curves(study):
    """One standard error of mean(DRDT3 last) - mean(DT last): from the seeds' spread with 3 seeds, from
    the second half of each run's curve with fewer, computed here by hand."""
    three = [study_run(a, s, last, [0.0, last]) for a, lasts in (("drdt3", (40, 50, 60)), ("dt", (30, 30, 36)))
             for s, last in enumerate(lasts)]
    expected = np.sqrt(10.0**2 / 3 + np.std([30, 30, 36], ddof=1) ** 2 / 3)
    assert study.gap_noise(three, "hopper-medium", [0, 1, 2]) == pytest.approx(expected)
    # another pair (DT3 minus DT): the same runs under DT3's name give the same SE; DRDT3's are not read
    as_dt3 = [{**r, "algo": "dt3"} if r["algo"] == "drdt3" else r for r in three]
    assert study.gap_noise(as_dt3 + [study_run("drdt3", 0, 0, [0, 1000])], "hopper-medium", [0, 1, 2],
                           algos=("dt3", "dt")) == pytest.approx(expected)
    # one seed each: curves of 6 evaluations, second half = the last 3
    one = [study_run("drdt3", 0, 50, [0, 0, 0, 40, 50, 60]), study_run("dt", 0, 30, [99, 99, 99, 30, 32, 34])]
    expected = np.sqrt(np.var([40, 50, 60], ddof=1) + np.var([30, 32, 34], ddof=1))
    assert study.gap_noise(one, "hopper-medium", [0]) == pytest.approx(expected)
    # runs of other seeds are left out
    assert study.gap_noise(one + [study_run("dt", 1, 0, [0, 0, 0, 0, 500, 1000])], "hopper-medium", [0]) == pytest.approx(expected)
    # another score (here each run's best evaluation): from the seeds' spread of that score; no lower bound below 3 seeds
    best = lambda r: max(p["normalized_mean"] for p in r["curve"])  # noqa: E731
    peaked = [study_run(a, s, last, [last + 7 * s * s, last]) for a, lasts in (("drdt3", (40, 50, 60)),
              ("dt", (30, 30, 36))) for s, last in enumerate(lasts)]  # bests 40, 57, 88 and 30, 37, 64
    expected = np.sqrt(np.var([40, 57, 88], ddof=1) / 3 + np.var([30, 37, 64], ddof=1) / 3)
    assert study.gap_noise(peaked, "hopper-medium", [0, 1, 2], best) == pytest.approx(expected)
    assert np.isnan(study.gap_noise(one, "hopper-medium", [0], best))


def test_second_half_trend_is_the_slope_of_the_later_evaluations(study):
    """A curve that falls, then rises by 3 points per 2000 steps over its second half (evaluations 6-10,
    steps 12000-20000): slope 15 per 10k steps, whatever came before; the fit ratio compares the coarse MSE
    at the last evaluation with the one at the start of that half."""
    run = study_run("dt", 0, 0, [90, 80, 70, 60, 50, 10, 13, 16, 19, 22])  # steps 2000..20000
    for point, mse in zip(run["curve"], [0.9, 0.8, 0.7, 0.6, 0.5, 0.08, 0.07, 0.06, 0.05, 0.02]):
        point["coarse_mse"] = mse
    slope, fit = study.second_half_trend(run)
    assert slope == pytest.approx(15.0)
    assert fit == pytest.approx(0.02 / 0.08)
    del run["curve"][5]["coarse_mse"]
    assert study.second_half_trend(run)[1] is None


def test_ingredient_ladder_steps_from_dt_to_drdt3_over_shared_seeds(study):
    """Rungs DT -> DT3 -> DRDT3 coarse-only -> DRDT3 -> DRDT3 stochastic over the seeds all three have (DT's
    seed 4, and seed 3, where DRDT3 lacks the coarse-only score, are left out); steps and their SEs worked
    out by hand: unpaired across algorithms, paired over seeds between DRDT3's ways of acting."""
    def run(algo, seed, last, mse, **extra):
        r = study_run(algo, seed, last, [0.0, last])
        r["curve"][-1]["coarse_mse"] = mse
        return {**r, **extra}

    runs = [run("dt", s, v, 0.03) for s, v in enumerate((40, 50, 60, 99, 99))]
    runs += [run("dt3", s, v, 0.04) for s, v in enumerate((30, 36, 30, 99))]
    runs += [run("drdt3", s, v, 0.05, coarse_only_normalized_mean=c, stochastic_normalized_mean=t)
             for s, (v, c, t) in enumerate(((20, 24, 30), (26, 27, 29), (23, 27, 40)))]
    runs.append(run("drdt3", 3, 0, 0.05, stochastic_normalized_mean=0.0))  # no coarse-only score
    for r in runs:
        if r["algo"] == "drdt3":
            r["curve"][-1]["refined_mse"] = 0.06
    seeds, rows = study.ingredient_ladder(runs, "hopper-medium")
    assert seeds == [0, 1, 2]
    assert [row["mean"] for row in rows] == pytest.approx([50, 32, 26, 23, 33])
    assert rows[0]["step"] is None
    assert [row["step"] for row in rows[1:]] == pytest.approx([-18, -6, -3, 10])
    # sample variances: DT3 (30, 36, 30) 12, DT (40, 50, 60) 100, coarse-only (24, 27, 27) 3; paired differences
    # refined - coarse-only (-4, -1, -4): std sqrt(3); stochastic - refined (10, 3, 17): std 7
    assert [row["se"] for row in rows[1:]] == pytest.approx(
        [np.sqrt(112 / 3), np.sqrt(15 / 3), np.sqrt(3) / np.sqrt(3), 7 / np.sqrt(3)])
    assert [row["mse"] for row in rows] == pytest.approx([0.03, 0.04, 0.05, 0.06, None])
    # fewer than 3 shared seeds: steps but no standard error; no DT3 at all: no seeds
    seeds, rows = study.ingredient_ladder([r for r in runs if r["seed"] in (0, 1)], "hopper-medium")
    assert seeds == [0, 1] and np.isnan(rows[1]["se"]) and rows[1]["step"] == pytest.approx(-12)
    assert study.ingredient_ladder([r for r in runs if r["algo"] != "dt3"], "hopper-medium")[0] == []


@pytest.fixture(scope="module")
def common():
    import sys

    sys.path.insert(0, str(SCORES_PY.parent))
    try:
        module = load_script("common")
    finally:
        sys.path.remove(str(SCORES_PY.parent))
    return module


def test_conditioning_diagnostic_is_zero_for_a_model_blind_to_the_return(common):
    """With the return-to-go embedding's weight zeroed the network cannot see the asked return: the RTG
    effect is exactly 0 while the state still moves the action; with the weight back it is not 0."""
    import torch as th
    from toys import tiny_model

    model = tiny_model()
    seeing = common.conditioning_diagnostics(model, shift=5.0, n=256)
    assert seeing["rtg_effect"] > 0 and seeing["state_effect"] > 0
    with th.no_grad():
        model.policy.dt3.embed_return.weight.zero_()
    blind = common.conditioning_diagnostics(model, shift=5.0, n=256)
    assert blind["rtg_effect"] == 0.0 and blind["rtg_effect_ratio"] == 0.0
    assert blind["state_effect"] == pytest.approx(seeing["state_effect"], rel=0.5)


def test_rtg_information_probe_sees_a_quadratic_dependence_and_not_noise():
    """held_out_r2 of the quadratic probe: ~1 for an action that is a quadratic function of the inputs, ~0 for
    an action independent of them, and adding an informative column raises it (the 'RTG adds' column)."""
    module = load_script("rtg_information")
    rng = np.random.default_rng(0)
    n = 4000
    s, g = rng.normal(size=(n, 3)), rng.normal(size=(n, 1))
    train, test = np.arange(3000), np.arange(3000, n)
    a = np.stack([s[:, 0] * s[:, 1] - s[:, 2], 0.5 * g[:, 0] ** 2 + s[:, 0]], axis=1)
    assert module.held_out_r2(module.quadratic(s, g), a, train, test) > 0.999
    assert abs(module.held_out_r2(module.quadratic(s, g), rng.normal(size=(n, 2)), train, test)) < 0.02
    assert module.held_out_r2(module.quadratic(s, g), a, train, test) > module.held_out_r2(module.quadratic(s), a, train, test) + 0.1  # (g^2 is 1/7 of the variance)


def test_return_spread_reads_the_typical_episode_not_the_mean():
    """A dataset where most episodes fall early and a few run to the end: the median is the falls' level, the
    mean sits between the modes, and 'full' counts the episodes at or above FULL_SCORE (checked by hand)."""
    module = load_script("rtg_information")
    scores = np.array([35.0] * 7 + [40.0] + [100.0, 110.0])  # 7 falls, one a bit later, 2 full episodes
    spread = module.return_spread(scores)
    assert spread["median"] == 35.0 and spread["best"] == 110.0
    assert spread["mean"] == pytest.approx((7 * 35 + 40 + 100 + 110) / 10)
    assert spread["full"] == pytest.approx(2 / 10)
    assert spread["p10"] == 35.0
    assert spread["p90"] == pytest.approx(101.0)  # linear interpolation: position 0.9 * 9 = 8.1 of the sorted scores
    assert module.return_spread(np.array([module.FULL_SCORE]))["full"] == 1.0  # the threshold itself counts


def test_gpu_speed_table_gives_the_speed_up_over_fp32_eager_of_the_same_model_and_batch():
    module = load_script("gpu_speed")

    def cell(model, batch, precision, compile, walls):
        return {"model": model, "batch": batch, "precision": precision, "compile": compile, "warmup_s": 1.0,
                "trains_in": "fp32" if model == "DRDT3" else precision,
                "wall_s": walls, "cpu_s": [w / 2 for w in walls], "peak_mib": 10.0}

    result = {"device_name": "test GPU", "torch": "x", "python": "y", "iters": 5, "rounds_done": 2, "cells": {
        "DT@256/fp32/eager": cell("DT", 256, "fp32", False, [0.030, 0.020]),
        "DT@256/bf16/compiled": cell("DT", 256, "bf16", True, [0.004, 0.005]),
        "DRDT3@256/fp32/eager": cell("DRDT3", 256, "fp32", False, [0.100, 0.100]),
    }}
    rows = [line.split(" | ") for line in module.to_markdown(result).splitlines() if line.startswith(("| DT ", "| DRDT3 "))]
    by_key = {(r[0].strip("| "), r[2], r[3]): r for r in rows}
    compiled = by_key[("DT", "bf16 (bf16)", "True")]
    assert compiled[4] == "4.00" and compiled[5] == "2.00"  # best round's ms, and that round's host CPU ms
    assert compiled[6] == f"{0.020 / 0.004:.2f}x"  # DT's fp32 eager best over this best, not DRDT3's
    assert by_key[("DRDT3", "fp32 (fp32)", "False")][6] == "1.00x"


def test_final_eval_gap_over_the_seeds_both_have(study):
    """The 100-episode gap: over the seeds where both algorithms have a final evaluation (DRDT3's seed 0
    without one, DT's seed 3 and DRDT3's seed 4 without a partner are left out); its SE from the seeds'
    spread, and the evaluation's part from the runs' own standard errors, worked out by hand."""
    def run(algo, seed, score, se):
        r = study_run(algo, seed, 0.0, [0.0])
        if score is not None:
            r["final_eval"] = {"normalized_mean": score, "normalized_se": se}
        return r

    runs = [run("dt", s, v, 2.0) for s, v in enumerate((40, 50, 60, 99))]
    runs += [run("drdt3", 0, None, None)] + [run("drdt3", s, v, 1.0) for s, v in ((1, 30), (2, 45))]
    runs.append(run("drdt3", 4, 70, 1.0))
    g = study.final_eval_gap(runs, "hopper-medium", ("drdt3", "dt"))
    assert g["seeds"] == [1, 2] and g["gap"] == pytest.approx((30 + 45) / 2 - (50 + 60) / 2)
    assert g["se"] == pytest.approx(np.sqrt(np.var([30, 45], ddof=1) / 2 + np.var([50, 60], ddof=1) / 2))
    assert g["eval_se"] == pytest.approx(np.sqrt(2 * 1.0**2 + 2 * 2.0**2) / 2)
    runs += [run("drdt3", 0, 35, 3.0)]
    g = study.final_eval_gap(runs, "hopper-medium", ("drdt3", "dt"))
    assert g["seeds"] == [0, 1, 2] and g["gap"] == pytest.approx(np.mean([35, 30, 45]) - 50)
    assert g["se"] == pytest.approx(np.sqrt(np.var([35, 30, 45], ddof=1) / 3 + np.var([40, 50, 60], ddof=1) / 3))
    assert g["eval_se"] == pytest.approx(np.sqrt(3.0**2 + 2 * 1.0**2 + 3 * 2.0**2) / 3)
    assert np.isnan(study.final_eval_gap([r for r in runs if r["seed"] == 0], "hopper-medium", ("drdt3", "dt"))["se"])
    assert study.final_eval_gap(runs, "hopper-medium-replay", ("drdt3", "dt"))["seeds"] == []


def test_final_eval_normalised_mean_and_its_standard_error(study):
    returns = [100.0, 1000.0, 2000.0, 3000.0]
    final = study.normalise_final_eval({"returns": returns, "stochastic_returns": [3000.0, 3000.0]})
    d4rl = lambda r: 100.0 * (r - HOPPER_RANDOM) / (HOPPER_EXPERT - HOPPER_RANDOM)  # noqa: E731
    expected = [d4rl(r) for r in returns]
    assert final["normalized_mean"] == pytest.approx(np.mean(expected))
    assert final["normalized_se"] == pytest.approx(np.std(expected, ddof=1) / 2)
    assert final["stochastic_normalized_mean"] == pytest.approx(d4rl(3000.0))


def test_final_evaluation_asks_for_100_fresh_episodes_at_the_runs_target(study):
    """100 episodes on reset seeds from 20000 (not the curve's 10000) at the run's own target; the stochastic
    sampler and the refiner bypassed too (the same episodes), only where the model has a refiner, which is put
    back afterwards."""
    calls = []

    def fake_evaluate(model, spec, target, deterministic=True):
        refined = model.policy.refiner is not None
        calls.append((spec["eval_episodes"], spec["eval_seed"], target, deterministic, refined))
        return [1000.0 if refined else 2000.0] * spec["eval_episodes"]

    spec = {"eval_episodes": 10, "eval_seed": 10_000, "target_return": 3611.0}
    with mock.patch.object(study, "_evaluate", fake_evaluate):
        for refiner in (None, object()):
            model = mock.Mock()
            model.policy.refiner = refiner
            out = study.final_evaluation(model, spec)
            assert out["episodes"] == 100 and len(out["returns"]) == 100
            assert ("stochastic_returns" in out) is ("coarse_only_returns" in out) is (refiner is not None)
            assert model.policy.refiner is refiner
    assert out["coarse_only_returns"] == [2000.0] * 100 and out["returns"] == [1000.0] * 100
    assert calls == [(100, 20_000, 3611.0, True, False), (100, 20_000, 3611.0, True, True),
                     (100, 20_000, 3611.0, False, True), (100, 20_000, 3611.0, True, False)]
    assert spec["eval_episodes"] == 10  # the run's own spec is left as it was
    final = study.normalise_final_eval(out)
    d4rl = lambda r: 100.0 * (r - HOPPER_RANDOM) / (HOPPER_EXPERT - HOPPER_RANDOM)  # noqa: E731
    assert final["coarse_only_normalized_mean"] == pytest.approx(d4rl(2000.0))
    assert final["normalized_mean"] == pytest.approx(d4rl(1000.0))


def test_refiner_bypassed_puts_the_refiner_back_after_an_error(study):
    model = mock.Mock()
    model.policy.refiner = refiner = object()
    with pytest.raises(RuntimeError), study.refiner_bypassed(model):
        assert model.policy.refiner is None
        raise RuntimeError("an evaluation failed")
    assert model.policy.refiner is refiner


@pytest.fixture(scope="module")
def loss_balance():
    return load_script("loss_balance")


@pytest.mark.parametrize("loss,reduction", [("l1", "sum"), ("l1", "mean"), ("l2", "mean")])
def test_loss_balance_splits_the_training_loss_gradient_into_its_two_terms(loss_balance, loss, reduction):
    """benchmarks/loss_balance.py: the diffusion gradient plus the DT3 term's (in the form the model trains with) is
    the gradient of DRDT3's own training loss on the sequence model (DT3), batch by batch: same windows, same
    diffusion noise, dropout off (the model has dropout, so a training-mode pass would differ)."""
    import torch as th
    from toys import tiny_model

    model = tiny_model(dt3_loss=loss, dt3_loss_reduction=reduction, dt3_loss_coef=0.3, precision="fp32",
                       policy_kwargs=dict(dropout=0.1))
    form = next(f for f, v in loss_balance.FORMS.items() if v == (loss, reduction))
    split = loss_balance.balance(model, n_batches=2, batch_size=8, seed=5)
    assert model.policy.training  # (its mode is restored)

    policy = model.policy
    params = list(policy.dt3.parameters())  # the sequence model: what both losses reach
    buffer, rng, total = model.setup_dataset(), np.random.default_rng(5), []
    policy.set_training_mode(False)
    for i in range(2):
        tensors = policy.batch_to_tensors(buffer.sample(8, model.context_len, rng=rng))
        th.manual_seed(5 + i)
        grads = th.autograd.grad(model.compute_losses(*tensors)["loss"], params, allow_unused=True)
        total.append(th.cat([(g if g is not None else th.zeros_like(p)).reshape(-1) for g, p in zip(grads, params)]))
    th.testing.assert_close(split["diffusion"] + split[form], th.stack(total), rtol=1e-4, atol=1e-7)
    assert split["diffusion"].norm() > 0 and split[form].norm() > 0


def test_loss_balance_expected_gradient_removes_the_batch_noise(loss_balance):
    """|E g| from noisy draws g_i = mu + noise: the plain norm of the mean keeps trace(Cov)/n, the estimate does not."""
    import torch as th

    gen = th.Generator().manual_seed(0)
    mu_a, mu_b = th.zeros(400), th.zeros(400)
    mu_a[0], mu_b[0], mu_b[1] = 1.0, 2.0, 2.0  # |mu_a| 1, |mu_b| 2.83, cosine 0.707
    a = mu_a + 3.0 * th.randn(4000, 400, generator=gen)  # noise trace 3600 per draw: 9x the signal / n = 4000
    b = mu_b + 0.1 * th.randn(4000, 400, generator=gen)
    out = loss_balance.compare(a, b)
    assert out["expected"] == pytest.approx(1.0 / 8**0.5, rel=0.1)
    assert out["cosine"] == pytest.approx(0.5**0.5, abs=0.1)
    assert float(a.mean(0).norm() / b.mean(0).norm()) > 1.3 * out["expected"]  # what the naive norm would say
    assert out["per_step"] == pytest.approx((1 + 3600) ** 0.5 / (8 + 4) ** 0.5, rel=0.02)


def test_score_gap_is_over_the_seeds_both_algorithms_have(study):
    """variant - DT of the last, best and mean-of-last-3 scores, from the seeds both ran only (here 1 and 2)."""
    def rec(algo, seed, curve):
        r = study_run(algo, seed, curve[-1], curve)
        r["best_normalized_mean"] = max(curve)
        return r

    runs = [rec("x", 0, [99.0, 99.0, 99.0, 99.0]), rec("x", 1, [10.0, 50.0, 20.0, 30.0]),
            rec("x", 2, [0.0, 40.0, 40.0, 10.0]), rec("dt", 1, [5.0, 5.0, 5.0, 5.0]), rec("dt", 2, [1.0, 30.0, 2.0, 3.0])]
    gap = study.score_gap(runs, "hopper-medium", ("x", "dt"))
    assert gap["seeds"] == [1, 2]
    assert gap["last"] == pytest.approx((30 + 10) / 2 - (5 + 3) / 2)
    assert gap["best"] == pytest.approx((50 + 40) / 2 - (5 + 30) / 2)
    assert gap["tail"] == pytest.approx((100 / 3 + 90 / 3) / 2 - (15 / 3 + 35 / 3) / 2)
    assert np.isfinite(gap["last_se"]) and not np.isfinite(gap["best_se"])  # (2 seeds: the last has a lower bound only)
    assert study.score_gap(runs, "hopper-medium-replay", ("x", "dt"))["seeds"] == []


def test_refiner_pairs_are_paired_over_runs_per_dataset_and_together(study):
    """bypassed - refined and stochastic - refined, paired per run (the same final model), worked out by hand;
    a run without the bypassed score is left out; the t critical value is Student's at n - 1 df."""
    def rec(ds, det, bypass, stoch, mse=(0.1, 0.1)):
        return {"dataset": ds, "normalized_mean": det, "coarse_only_normalized_mean": bypass,
                "stochastic_normalized_mean": stoch, "curve": [{"coarse_mse": mse[0], "refined_mse": mse[1]}]}

    runs = [rec("hopper-medium", 10.0, 14.0, 9.0, (0.1, 0.11)), rec("hopper-medium", 20.0, 22.0, 25.0, (0.2, 0.2)),
            rec("hopper-medium", 30.0, 36.0, 31.0, (0.1, 0.12)), rec("hopper-medium-replay", 5.0, 0.0, 5.0),
            rec("hopper-medium-replay", 7.0, 1.0, 8.0), {"dataset": "hopper-medium", "normalized_mean": 99.0}]
    rows = {row["group"]: row for row in study.refiner_pairs(runs)}
    assert list(rows) == ["hopper-medium", "hopper-medium-replay", "all"]
    hm = rows["hopper-medium"]
    assert hm["n"] == 3 and hm["refined"] == pytest.approx(20.0) and hm["bypassed"] == pytest.approx(24.0)
    assert hm["bypassed_minus_refined"] == pytest.approx(4.0)  # differences 4, 2, 6
    assert hm["bypassed_se"] == pytest.approx(2.0 / np.sqrt(3))  # their sample std is 2
    assert hm["stochastic_minus_refined"] == pytest.approx(5.0 / 3)  # -1, 5, 1
    assert hm["mse_refined_vs_coarse"] == pytest.approx((0.1 + 0.0 + 0.2) / 3)
    assert hm["t95"] == pytest.approx(4.30)
    assert rows["hopper-medium-replay"]["bypassed_minus_refined"] == pytest.approx(-5.5)
    assert rows["all"]["n"] == 5 and rows["all"]["bypassed_minus_refined"] == pytest.approx((12 - 11) / 5)
    assert study.refiner_pairs(runs[:3])[-1]["group"] == "hopper-medium"  # one dataset: no "all" row
    assert study.refiner_pairs([runs[-1]]) == []
    assert study.t95(19) == pytest.approx(2.13) and study.t95(1) == pytest.approx(12.71)  # 19 rounds down to 15 df


def test_ddim_chain_and_one_shot_estimate_follow_the_ddim_formulas():
    """benchmarks/refiner_samplers.py: ddim_chain against the eta = 0 DDIM update written out here in float64 (the VP
    schedule recomputed from its formula; a^0 clipped to [-1, 1] and eps re-derived from the clipped a^0), for a
    random noise predictor large enough that many a^0 are clipped; the one-shot a^0 at the first step from a^N = 0
    likewise. With the exact noise predictor of a point mass at a0, the chain lands on a0 from any start."""
    import torch as th

    from sb3_drdt3.nn import DiffusionRefiner

    samplers = load_script("refiner_samplers")
    N, A, C, B = 5, 3, 4, 64
    refiner = DiffusionRefiner(A, n_steps=N, cond_dim=C)
    th.manual_seed(0)
    net = th.nn.Sequential(th.nn.Linear(A + 1 + C, 32), th.nn.Tanh(), th.nn.Linear(32, A))
    with th.no_grad():
        net[2].weight.mul_(6.0)

    class RandomEps(th.nn.Module):
        def forward(self, a, i, cond):
            return net(th.cat((a, i[:, None].float() / N, cond), dim=-1))

    refiner.model = RandomEps()
    cond, start = th.randn(B, C), th.randn(B, A)
    i = np.arange(1, N + 1)
    abar = np.cumprod(np.exp(-0.1 / N - 0.5 * (10.0 - 0.1) * (2 * i - 1) / N**2))  # alpha_i = 1 - beta_i
    a, clipped = start.double().numpy(), 0
    with th.no_grad():
        for idx in reversed(range(N)):
            eps = refiner.model(th.as_tensor(a, dtype=th.float32), th.full((B,), idx + 1), cond).double().numpy()
            a0 = (a - np.sqrt(1 - abar[idx]) * eps) / np.sqrt(abar[idx])
            clipped += int((np.abs(a0) > 1).sum())
            a0 = np.clip(a0, -1, 1)
            eps = (a - np.sqrt(abar[idx]) * a0) / np.sqrt(1 - abar[idx])
            prev = abar[idx - 1] if idx else 1.0
            a = np.sqrt(prev) * a0 + np.sqrt(1 - prev) * eps
        assert clipped > B  # (the clipping branch is exercised)
        np.testing.assert_allclose(samplers.ddim_chain(refiner, cond, start).numpy(), np.clip(a, -1, 1), atol=1e-4)
        eps_first = refiner.model(th.zeros(B, A), th.full((B,), N), cond).double().numpy()
        np.testing.assert_allclose(samplers.one_shot_x0(refiner, cond).numpy(),
                                   np.clip(-np.sqrt(1 / abar[-1] - 1) * eps_first, -1, 1), atol=1e-5)

        a_point = th.tensor([[0.3, -0.7, 0.9], [-0.2, 0.0, 0.5]])

        class Oracle(th.nn.Module):
            def forward(self, a, i, cond):
                ab = refiner.alphas_cumprod[i - 1, None]
                return (a - ab.sqrt() * a_point) / (1 - ab).sqrt()

        refiner.model = Oracle()
        for begin in (th.zeros_like(a_point), th.full_like(a_point, 2.5)):
            th.testing.assert_close(samplers.ddim_chain(refiner, cond[:2], begin), a_point, rtol=0, atol=1e-5)


def test_refiner_headroom_windows_come_from_two_disjoint_halves_of_the_episodes():
    """benchmarks/refiner_samplers.py --headroom: the probes fit on one half of the episodes and are scored on the
    other; every window's states (newest and older) belong to an episode of its own half, found here by looking
    each state up in the raw episodes."""
    from toys import tiny_model, toy_episodes

    samplers = load_script("refiner_samplers")
    model = tiny_model()
    episode_of = {obs.tobytes(): i for i, ep in enumerate(toy_episodes()) for obs in ep["observations"][:-1]}
    halves = []
    for states, _, _, _, mask in samplers.split_windows(model, 200, 100, seed=3):
        assert states.shape[0] in (200, 100)
        halves.append({episode_of[s.numpy().tobytes()] for s in states[mask]})
        windows = [{episode_of[s.numpy().tobytes()] for s in w[m]} for w, m in zip(states, mask)]
        assert all(len(w) == 1 for w in windows)  # (one episode per window)
    assert halves[0] and halves[1] and not halves[0] & halves[1]
    assert len(halves[0] | halves[1]) > len(toy_episodes()) // 2


def test_refiner_headroom_probe_fits_a_nonlinear_function():
    """The MLP probe recovers y = x^2 (what a linear fit cannot: its MSE would be Var(x^2) = 4/45 on U(-1, 1))."""
    import torch as th

    samplers = load_script("refiner_samplers")
    g = th.Generator().manual_seed(0)
    x = th.rand(4000, 1, generator=g) * 2 - 1
    net = samplers.fit_probe(x, x.square(), steps=1500, seed=0)
    with th.no_grad():
        assert float((net(x) - x.square()).square().mean()) < 0.05 * 4 / 45


def test_final_eval_table_rows_for_the_bypass_cover_only_the_runs_that_have_it(study):
    """The fresh-episode table's "refiner bypassed" row averages the runs that recorded it (session 20 on), not
    the refined scores of those that did not."""
    def run(seed, refined, bypassed=None):
        final = {"normalized_mean": refined, "normalized_se": 1.0, "stochastic_normalized_mean": refined + 1}
        if bypassed is not None:
            final["coarse_only_normalized_mean"] = bypassed
        return {"algo": "drdt3", "dataset": "hopper-medium", "seed": seed, "eval_seed": 10_000,
                "curve": [{"returns": [1000.0, 2000.0]}], "final_eval": final}

    lines = study._final_eval_section([run(0, 40.0), run(1, 50.0, 70.0), run(2, 60.0, 90.0)], ["hopper-medium"],
                                      ["drdt3"])
    rows = {line.split(" | ")[0]: line for line in lines if line.startswith("| DRDT3")}
    assert "50.0 ± 8.2 (3 seeds)" in rows["| DRDT3 (paper recipe)"]
    assert "80.0 ± 10.0 (2 seeds)" in rows["| DRDT3 (paper recipe), refiner bypassed"]
    assert "51.0 ± 8.2 (3 seeds)" in rows["| DRDT3 (paper recipe), stochastic sampler"]


def test_backfill_adds_the_bypass_to_earlier_final_evaluations_on_the_same_episodes(study, tmp_path):
    """A DRDT3 run evaluated before session 20 gains ``coarse_only_returns`` alone (its refined returns kept), on
    its own episodes; a DT run and a run that has it are not loaded; a run without a final evaluation gets all."""
    # (an earlier evaluation of other episodes than today's FINAL_EPISODES / FINAL_SEED: the bypass follows it)
    final = lambda: {"episodes": 50, "eval_seed": 30_000, "returns": [1000.0] * 50}  # noqa: E731
    base = {"dataset": "hopper-medium", "target_return": 3611.0, "normalized_mean": 30.0, "eval_episodes": 10,
            "eval_seed": 10_000}
    runs = [{**base, "algo": "drdt3", "seed": 0, "final_eval": final()},
            {**base, "algo": "dt", "seed": 1, "final_eval": final()},
            {**base, "algo": "drdt3", "seed": 2, "final_eval": {**final(), "coarse_only_returns": [5.0] * 100}},
            {**base, "algo": "drdt3", "seed": 3},
            {**base, "algo": "drdt3", "seed": 5, "final_eval": final()}]
    loaded, calls, saved = [], [], []

    def fake_model(rec, grid):
        loaded.append(rec["seed"])
        model = mock.Mock()
        model.policy.refiner = None if rec["seed"] == 5 else object()  # (seed 5: a DRDT3 built without one)
        return model

    def fake_evaluate(model, spec, target, deterministic=True):
        calls.append((spec["eval_episodes"], spec["eval_seed"], deterministic, model.policy.refiner is None))
        return [2000.0 if model.policy.refiner is None else 1500.0] * spec["eval_episodes"]

    with mock.patch.object(study, "load_runs", lambda path: runs), \
            mock.patch.object(study, "_final_model", fake_model), \
            mock.patch.object(study, "_evaluate", fake_evaluate), \
            mock.patch.object(study, "append_run", lambda path, rec: saved.append(rec)):
        study.backfill_final_eval(tmp_path / "scores.json", "main")
    assert loaded == [0, 3, 5] and [r["seed"] for r in saved] == [0, 3]
    assert calls[0] == (50, 30_000, True, True) and len(calls) == 4  # (then seed 3's three evaluations)
    assert saved[0]["final_eval"]["returns"] == [1000.0] * 50
    assert saved[0]["final_eval"]["coarse_only_returns"] == [2000.0] * 50
    assert "coarse_only_normalized_mean" in saved[0]["final_eval"]
    assert {"returns", "stochastic_returns", "coarse_only_returns"} <= saved[1]["final_eval"].keys()
    assert runs[2]["final_eval"]["coarse_only_returns"] == [5.0] * 100


def test_a_curve_point_records_the_refiner_bypassed_on_the_same_episodes(study):
    """Each checkpoint of a DRDT3 run acts twice on the curve's episodes (refined, then the coarse action alone);
    a model without a refiner once. The refiner is back in place for the diagnostics and the training after."""
    calls, seen = [], []

    def fake_evaluate(model, spec, target, deterministic=True):
        calls.append((spec["eval_episodes"], spec["eval_seed"], target, deterministic, model.policy.refiner is None))
        return [1000.0 if model.policy.refiner is not None else 2000.0] * spec["eval_episodes"]

    def fake_diagnostics(model):
        seen.append(model.policy.refiner)
        return {"coarse_mse": 0.1}

    spec = {"eval_episodes": 10, "eval_seed": 10_000, "target_return": 3611.0}
    d4rl = lambda r: 100.0 * (r - HOPPER_RANDOM) / (HOPPER_EXPERT - HOPPER_RANDOM)  # noqa: E731
    with mock.patch.object(study, "_evaluate", fake_evaluate), \
            mock.patch.object(study, "window_diagnostics", fake_diagnostics):
        for refiner in (None, object()):
            model = mock.Mock()
            model.policy.refiner = refiner
            point = study.curve_point(model, spec, 2000)
            assert point["step"] == 2000 and point["coarse_mse"] == 0.1 and model.policy.refiner is refiner
            assert point["normalized_mean"] == pytest.approx(d4rl(1000.0 if refiner is not None else 2000.0))
            assert ("coarse_only_returns" in point) is (refiner is not None)
    assert point["coarse_only_returns"] == [2000.0] * 10
    assert point["coarse_only_normalized_mean"] == pytest.approx(d4rl(2000.0))
    assert seen == [None, refiner]
    assert calls == [(10, 10_000, 3611.0, True, True), (10, 10_000, 3611.0, True, False),
                     (10, 10_000, 3611.0, True, True)]  # (last: acting without a refiner)


def test_bypass_gaps_pair_the_coarse_head_with_dt_over_the_seeds_both_have(study):
    """The coarse head's score minus DT's (and the refined one's over the same runs) at the last checkpoint and on
    fresh episodes, each over the seeds where both numbers exist; checked against means written out by hand."""
    def dt(seed, last, fresh=None):
        return {"algo": "dt", "dataset": "hmr", "seed": seed, "normalized_mean": last,
                "curve": [{"normalized_mean": last + d} for d in (-6, 3, 0)],
                **({"final_eval": {"normalized_mean": fresh}} if fresh is not None else {})}

    def ours(seed, last, bypassed, fresh=None, fresh_bypassed=None, curve_bypassed=None):
        final = {} if fresh is None else {"final_eval": {"normalized_mean": fresh,
                                                         **({"coarse_only_normalized_mean": fresh_bypassed}
                                                            if fresh_bypassed is not None else {})}}
        curve = [{"normalized_mean": last + d} for d in (-3, 0, 0)]
        for point, b in zip(curve, curve_bypassed or []):
            if b is not None:
                point["coarse_only_normalized_mean"] = b
        return {"algo": "drdt3_end", "dataset": "hmr", "seed": seed, "normalized_mean": last, "curve": curve,
                **({"coarse_only_normalized_mean": bypassed} if bypassed is not None else {}), **final}

    runs = [dt(0, 20, 22), dt(1, 30, 31), dt(2, 40, 44), dt(4, 99),
            ours(0, 25, 41, 26, curve_bypassed=[None, 40, 41]), ours(1, 35, None, 30, 45, curve_bypassed=[30, 36, 39]),
            ours(2, 30, 60, 33, 52, curve_bypassed=[50, 55, 60]), ours(3, 70, 80, 70, 80, curve_bypassed=[1, 2, 3])]
    g = study.bypass_gaps(runs, "hmr", "drdt3_end")
    assert g["last"]["seeds"] == [0, 2] and g["last"]["gap"] == pytest.approx((41 + 60) / 2 - (20 + 40) / 2)
    assert g["last"]["se"] == pytest.approx(np.sqrt(np.var([41, 60], ddof=1) / 2 + np.var([20, 40], ddof=1) / 2))
    assert g["last_refined"]["seeds"] == [0, 2] and g["last_refined"]["gap"] == pytest.approx((25 + 30) / 2 - 30)
    assert g["fresh"]["seeds"] == [1, 2] and g["fresh"]["gap"] == pytest.approx((45 + 52) / 2 - (31 + 44) / 2)
    assert g["fresh_refined"]["gap"] == pytest.approx((30 + 33) / 2 - (31 + 44) / 2)
    # the mean of the last 3 only where all three checkpoints have the bypass (seed 0's first lacks it)
    dt_tail = {s: last + (-6 + 3 + 0) / 3 for s, last in ((1, 30), (2, 40))}
    assert g["tail"]["seeds"] == [1, 2]
    assert g["tail"]["gap"] == pytest.approx((np.mean([30, 36, 39]) + np.mean([50, 55, 60])) / 2 - np.mean(
        list(dt_tail.values())))
    assert g["tail_refined"]["gap"] == pytest.approx((35 - 1 + 30 - 1) / 2 - np.mean(list(dt_tail.values())))
    one = study.bypass_gaps([r for r in runs if r["seed"] != 2], "hmr", "drdt3_end")
    assert one["last"]["seeds"] == [0] and np.isnan(one["last"]["se"])
    assert study.bypass_gaps(runs, "hmr", "dt3")["last"]["seeds"] == []
