"""The score study: learning curves of DT, DT3, DRDT3 (and variants), BC and d3rlpy peers on Hopper.

Every run of a grid gets the SAME budget (``steps`` gradient steps at batch ``batch_size``), data,
evaluation (``eval_episodes`` episodes on Hopper-v5 every ``eval_every`` steps, episode ``i`` reset
with seed ``eval_seed + i``) and target-return rule: return-conditioned methods start from
``eta x`` the dataset's best episode return (the paper's rule), the same ``eta`` for all. Seed-0
runs of return-conditioned methods also evaluate their final model at every ``ETA_GRID`` target
(the target-return sweep: returned vs asked).

Runs are resumable: ours save a checkpoint (model, optimizer, RNG) after every evaluation in
``--runs-dir`` (default ``benchmarks/runs/study``; gitignored), in ``<grid>/<run>/``, and continue from it
(bit-exact) when the study is started again with the same ``--runs-dir``; BC and the d3rlpy peers are short and rerun from scratch. Every finished
run is appended to ``results/scores.json`` at once (with ``"study": <grid>``), and the grid's
tables (``results/study_<grid>.md``) and plots (``results/study_<grid>_*.png``) are rewritten;
``--commit`` also commits them, so a study longer than one session loses nothing.

Grids (``--grid``):

- ``heads``: DT3 with 1/2/4/8 attention (and TTT) heads, 5000 steps, seeds 0-1, hopper-medium;
- ``main``: the 20,000-step study of DT, DT3, DRDT3, the options, BC, d3rlpy DT and IQL on
  hopper-medium / -medium-replay / -medium-expert, in priority order (seed 0 first).

Usage (from a snapshot of the code, so that edits made while a study runs never reach it: the
worktree's code is imported, results go to the main checkout's ``--out``)::

    git worktree add ../study_wt HEAD && cd ../study_wt
    PYTHONPATH=$PWD OMP_NUM_THREADS=1 nohup python benchmarks/study.py --grid heads --jobs 2 --commit \
        --out /path/to/main/benchmarks/results/scores.json --runs-dir /path/to/main/benchmarks/runs/study \
        > /tmp/study_heads.log 2>&1 &

or directly in the checkout::

    OMP_NUM_THREADS=1 nohup python benchmarks/study.py --grid main --jobs 2 --commit > benchmarks/results/study_main.log 2>&1 &
    python benchmarks/study.py --grid main --table-only
    python benchmarks/study.py --grid main --backfill-conditioning --runs-dir ...  # diagnostic of older runs
"""

from __future__ import annotations

import argparse
import fcntl
import json
import os
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT))

from common import (  # noqa: E402
    DATASETS,
    NORMALIZATION,
    RESULTS,
    commit_id,
    conditioning_diagnostics,
    finished_runs,
    load_runs,
    make_eval_env,
    normalise,
    recorded_run,
    refiner_bypassed,
    save_runs,
    window_diagnostics,
)
from d3rlpy_peer import run_d3rlpy  # noqa: E402

# Checkpoints of unfinished runs (a run resumes from its last one). --runs-dir moves them out of the
# snapshot worktree, so a later session's fresh worktree resumes them; the spawned workers read it from
# the environment.
RUNS = Path(os.environ.get("SB3_DRDT3_STUDY_RUNS", ROOT / "runs" / "study"))
ETA_GRID = (0.5, 0.75, 1.0, 1.25, 1.5)
ETA = 1.0  # the target-return rule of every curve: ETA x the best dataset return
# The final model's own evaluation: 10x the curve's episodes on fresh reset seeds (none of the curve's), so the
# last checkpoint's score carries about a third (1 / sqrt(10)) of the 10-episode evaluation's error.
FINAL_EPISODES, FINAL_SEED = 100, 20_000
EVAL_ENVS = 10  # the most envs one evaluation steps at once (episodes are spread over them)

# name -> (class, algorithm kwargs, policy kwargs). Library defaults unless a variant says otherwise.
VARIANTS: dict[str, tuple[str, dict, dict]] = {
    "dt": ("DT", {}, {}),
    "dt3": ("DT3", {}, {}),
    "drdt3": ("DRDT3", {}, {}),
    "drdt3_stopgrad": ("DRDT3", {"refiner_stop_gradient": True}, {}),
    "drdt3_state": ("DRDT3", {}, {"refiner_condition": "coarse_state"}),
    "drdt3_hidden": ("DRDT3", {}, {"refiner_condition": "coarse_hidden"}),
    "drdt3_fp32": ("DRDT3", {"precision": "fp32"}, {}),
    # DT3 trained with DT's loss (MSE, mean over action dimensions): DT vs this isolates the block
    "dt3_l2": ("DT3", {"dt3_loss": "l2", "dt3_loss_reduction": "mean"}, {}),
    # the Attention-TTT block with GPT-2's MLP appended (beyond the paper, whose block has no feed-forward)
    "dt3_mlp": ("DT3", {}, {"block_mlp": True}),
    "drdt3_mlp": ("DRDT3", {}, {"block_mlp": True}),
    # both fixes the diagnostics point to: the block + MLP, and the DT3 term as DT's MSE (dt3_l2's loss)
    "drdt3_mlp_l2": ("DRDT3", {"dt3_loss": "l2", "dt3_loss_reduction": "mean"}, {"block_mlp": True}),
    # the same with a stop-gradient between the losses. Per training step, the diffusion loss's gradient on the
    # sequence model is 1.6-2.3x the paper's zeta-weighted summed L1 term's but 6.5-10.7x a zeta-weighted mean-reduced
    # MSE's (expected gradients: 0.6-1.2x and 1.4-4.7x, cosines +0.3 to +0.9; results/loss_balance.md, 12 trained
    # models), so in drdt3_mlp_l2 the diffusion loss dominates what the coarse head gets. Here DT3 trains on its own
    # loss only, as dt3_l2 does, and the refiner on top of it
    "drdt3_mlp_l2_sg": ("DRDT3", {"dt3_loss": "l2", "dt3_loss_reduction": "mean", "refiner_stop_gradient": True},
                        {"block_mlp": True}),
    # drdt3_mlp_l2_sg's sequence model trained alone (DT3, block + MLP, DT's MSE)
    "dt3_mlp_l2": ("DT3", {"dt3_loss": "l2", "dt3_loss_reduction": "mean"}, {"block_mlp": True}),
    # the paper's recipe with end-aligned windows: every step equally often the diffusion loss's target (DT's
    # start-aligned windows never make an episode's first K-1 steps one and its last K times as often)
    "drdt3_end": ("DRDT3", {"window_sampling": "end"}, {}),
    # the same ingredient given to DT (whose loss covers every window position, not only the newest): is the gain
    # DRDT3's, or the windows'?
    "dt_end": ("DT", {"window_sampling": "end"}, {}),
    # and to DT3 (DRDT3's sequence model alone): is the end-aligned DRDT3's coarse head, which acts better than
    # its refiner on medium-replay, DT3 with these windows, or DT3 trained beside the diffusion loss?
    "dt3_end": ("DT3", {"window_sampling": "end"}, {}),
    # the two best measured DRDT3 settings on medium-replay together (end-aligned windows +8.4 over DT at 4 seeds,
    # the refiner that sees the state +5.7 at 3): do their gains add?
    "drdt3_end_state": ("DRDT3", {"window_sampling": "end"}, {"refiner_condition": "coarse_state"}),
    **{f"dt3_h{h}": ("DT3", {}, {"n_heads": h}) for h in (1, 2, 4, 8)},
    "dt3_h4_fp32": ("DT3", {"precision": "fp32"}, {"n_heads": 4}),
}
PEERS = ("d3rlpy_dt", "d3rlpy_iql")
RETURN_CONDITIONED = (*VARIANTS, "d3rlpy_dt")
LABELS = {
    "dt": "DT", "dt3": "DT3", "drdt3": "DRDT3 (paper recipe)", "drdt3_stopgrad": "DRDT3, stop-gradient",
    "drdt3_state": "DRDT3, refiner sees the state", "drdt3_hidden": "DRDT3, refiner sees DT3's hidden state",
    "drdt3_fp32": "DRDT3 in fp32", "dt3_l2": "DT3 with DT's loss (MSE)",
    "dt3_mlp": "DT3, block + MLP", "drdt3_mlp": "DRDT3, block + MLP",
    "drdt3_mlp_l2": "DRDT3, block + MLP, DT3 term MSE",
    "drdt3_mlp_l2_sg": "DRDT3, block + MLP, DT3 term MSE, stop-gradient", "dt3_mlp_l2": "DT3, block + MLP, MSE",
    "bc": "BC (MLP)", "d3rlpy_dt": "DT (d3rlpy 2.8.1)", "d3rlpy_iql": "IQL (d3rlpy 2.8.1)",
    **{f"dt3_h{h}": f"DT3, {h} head{'s' if h > 1 else ''}" for h in (1, 2, 4, 8)},
    "dt3_h4_fp32": "DT3, 4 heads, fp32 (the bf16 run's twin)",
    "drdt3_end": "DRDT3, end-aligned windows",
    "dt_end": "DT, end-aligned windows",
    "dt3_end": "DT3, end-aligned windows",
    "drdt3_end_state": "DRDT3, end-aligned windows, refiner sees the state",
}

_HM, _HMR, _HME = "hopper-medium", "hopper-medium-replay", "hopper-medium-expert"
GRIDS: dict[str, dict] = {
    # a minute-long check of the whole pipeline (use with --eval-episodes 2 --out /tmp/smoke.json)
    "smoke": dict(steps=40, eval_every=20, runs=[(a, _HM, 0) for a in ("drdt3", "drdt3_state", "bc")]),
    "heads": dict(steps=5000, eval_every=2500, runs=[
        (algo, _HM, seed) for seed in (0, 1) for algo in ("dt3_h1", "dt3_h2", "dt3_h4", "dt3_h8")]),
    # the same-seed fp32 twin of the heads grid's bf16 dt3_h4 run (same budget, data, seed, evaluation)
    "precision": dict(steps=5000, eval_every=2500, runs=[("dt3_h4_fp32", _HM, 0)]),
    "main": dict(steps=20_000, eval_every=2000, runs=[
        # priority order: seed 0 on hopper-medium (the models, the options that may explain the gap, the
        # cheap baselines); then the goal's clauses in turn: DRDT3 vs DT at 3 seeds on medium and
        # medium-replay, DRDT3 vs DT on medium-expert, DT3 vs DT at 3 seeds; then the cheap baselines on
        # the other datasets, BC at 3 seeds (the seeds 0-2 on medium and medium-replay for DT, DT3,
        # DRDT3, BC and the best variant), d3rlpy's DT, DT3's loss ablation and the variants' seeds
        *[(a, _HM, 0) for a in ("dt", "drdt3", "dt3", "drdt3_stopgrad", "drdt3_state", "bc", "d3rlpy_iql")],
        *[(a, _HMR, 0) for a in ("dt", "drdt3")],
        *[(a, ds, s) for s in (1, 2) for ds in (_HM, _HMR) for a in ("dt", "drdt3")],
        *[(a, _HME, 0) for a in ("dt", "drdt3")],
        ("dt3", _HMR, 0),
        *[(a, ds, s) for s in (1, 2) for ds in (_HM, _HMR) for a in ("dt3",)],
        *[(a, ds, 0) for ds in (_HMR, _HME) for a in ("bc", "d3rlpy_iql")],
        *[("bc", ds, s) for s in (1, 2) for ds in (_HM, _HMR)],
        ("dt3", _HME, 0),
        *[(a, ds, 0) for ds in (_HM, _HMR, _HME) for a in ("d3rlpy_dt",)],
        # the "best variant from step 2" at 3 seeds: by the goal's measure (seed 0 on medium, last
        # checkpoint and mean of the last 3) the refiner that sees the state
        *[("drdt3_state", _HM, s) for s in (1, 2)],
        *[("drdt3_state", _HMR, s) for s in (0, 1)],
        ("dt3_l2", _HM, 0),
        # does the missing feed-forward explain the block's worse fit (dt3_l2: 70 % of DT3's)? The block + MLP
        *[(a, _HM, 0) for a in ("drdt3_mlp", "dt3_mlp")],
        # is the paper's L1 loss why DT3 ignores the asked return on medium-expert (dt3_l2 follows it on medium)?
        ("dt3_l2", _HME, 0),
        ("drdt3_state", _HMR, 2),
        # dt3_l2 on medium-expert scores level with DT (the L1 loss is what breaks DT3 there, seed 0) and the block +
        # MLP fits hopper-medium 12-13 % better than the paper's block (seed 0): both fixes together first, then the
        # issue's seeds for the block + MLP, DRDT3 (the goal's algorithm) before DT3
        ("drdt3_mlp_l2", _HME, 0),
        # session 10: drdt3_mlp_l2 scored 50.0 on medium-expert (DT 88.0, dt3_l2 90.1), and there the diffusion loss's
        # gradient on the sequence model is 8.0x its MSE term's per step (4.4x expected; loss_balance.py): the same fixes
        # with a stop-gradient, so that DT3 trains on its own loss as dt3_l2 does, first (medium-expert is where the
        # goal fails worst)
        *[("drdt3_mlp_l2_sg", ds, 0) for ds in (_HM, _HME, _HMR)],
        # and at the seeds (its coarse head fit hopper-medium better than DT's by 6000 steps at seed 0)
        *[("drdt3_mlp_l2_sg", ds, s) for s in (1, 2) for ds in (_HM, _HMR)],
        # its sequence model alone (DT3 with the block + MLP and DT's MSE loss), for the goal's "DT3 >= DT"
        *[("dt3_mlp_l2", ds, s) for s in (0, 1, 2) for ds in (_HM, _HMR)],
        ("dt3_mlp_l2", _HME, 0),
        *[("drdt3_mlp_l2", ds, 0) for ds in (_HM, _HMR)],
        *[("drdt3_mlp", _HM, s) for s in (1, 2)],
        *[("drdt3_mlp", _HMR, s) for s in (0, 1, 2)],
        ("drdt3_mlp", _HME, 0),
        *[("dt3_mlp", _HM, s) for s in (1, 2)],
        *[("dt3_mlp", _HMR, s) for s in (0, 1, 2)],
        ("dt3_mlp", _HME, 0),
        # a 4th seed of the three models on medium and medium-replay: more power for the goal's gaps, and 3 seeds
        # with a kept final model (for the 100-episode evaluation) where seed 0's early models were not kept
        *[(a, ds, 3) for ds in (_HM, _HMR) for a in ("dt", "drdt3", "dt3")],
        *[("drdt3_stopgrad", _HM, s) for s in (1, 2)],
        *[(a, _HM, 0) for a in ("drdt3_hidden", "drdt3_fp32")],
        # session 14: end-aligned training windows (window_sampling="end"), on medium-replay first (many short
        # episodes, where the start-aligned bias is largest: 1445 episodes of 110 steps on average)
        *[("drdt3_end", _HMR, s) for s in (0, 1, 2)],
        # session 16: a 4th seed, so that all four of DT's medium-replay seeds are paired
        ("drdt3_end", _HMR, 3),
        # and DT with the same windows (the fair control: one ingredient given to both sides)
        *[("dt_end", _HMR, s) for s in (0, 1, 2)],
        # session 18: the two best medium-replay settings combined, seed 0 first (an exploratory run)
        *[("drdt3_end_state", _HMR, s) for s in (0, 1, 2)],
        # session 20: its 4th seed, so that all four of DT's medium-replay seeds are paired (as drdt3_end's are):
        # at 3 seeds it ended 9.1 +- 3.8 above DT at the last checkpoint, against the goal's +10
        ("drdt3_end_state", _HMR, 3),
        # the end-aligned DRDT3s act better with their coarse action alone on medium-replay (35.1 and 41.5 at the
        # last checkpoints, refined 33.9 and 32.3; DT 25.4): DT3 with the same windows, the control for that
        ("dt3_end", _HMR, 0),
        # session 21 (a Zen 5 with AVX512-BF16, 3-4x the Zen 2's steps per second): the control at the goal's 3 seeds
        *[("dt3_end", _HMR, s) for s in (1, 2)],
    ]),
    # session 17: the end-aligned windows on hopper-medium, against DT on the same build of the data. The seeded
    # hopper-medium rollouts come out different on the AMD CPUs (normalised mean 47.5 against the Intel build's
    # 48.8), so these runs are a table of their own (``--out benchmarks/results/amd_hm/scores.json``), never mixed
    # with ``main``'s Intel hopper-medium runs; both sides here train on the same machine type and precision
    "amd_hm": dict(steps=20_000, eval_every=2000, runs=[
        *[(a, _HM, s) for s in (0, 1, 2) for a in ("dt", "drdt3_end")],
        *[("drdt3", _HM, s) for s in (0, 1, 2)],
        # session 19: the recipe that led on medium-replay (end-aligned windows + the refiner that sees the state)
        *[("drdt3_end_state", _HM, s) for s in (0, 1, 2)],
        # session 21: DT3 with end-aligned windows ended 19.8 above DT on medium-replay at seed 0 (42.6 against
        # 22.8): the same control on hopper-medium
        *[("dt3_end", _HM, s) for s in (0, 1, 2)],
    ]),
    # session 21: the goal's third clause (never below DT on hopper-medium-expert) for the recipe that led on
    # medium-replay, which had never run there. medium-expert is medium + expert, and its medium half is the AMD
    # build (the same 479 episodes as ``amd_hm``'s), so this is a table of its own too
    # (``--out benchmarks/results/amd_hme/scores.json``), DT trained beside it on the same machine and precision
    "amd_hme": dict(steps=20_000, eval_every=2000, runs=[
        *[(a, _HME, 0) for a in ("dt", "drdt3_end_state", "drdt3", "dt3")],
        *[(a, _HME, s) for s in (1, 2) for a in ("dt", "drdt3_end_state")],
        # the paper's recipe ended 19.5 above DT here at seed 0 (88.2 against 68.7; on the Intel build: 65.4 below)
        *[("drdt3", _HME, s) for s in (1, 2)],
    ]),
}


def data_summary(dataset: str) -> dict:
    """What identifies the local build of ``dataset`` (a rebuild on another CPU differs: ``common.machine_info``)."""
    from sb3_drdt3.data import load_trajectories

    buffer = load_trajectories(DATASETS[dataset])
    return {"n_steps": int(buffer.n_steps), "n_episodes": int(buffer.n_episodes),
            "mean_return": float(np.mean(buffer.episode_returns)), "best_return": float(np.max(buffer.episode_returns))}


def library_heads() -> int:
    """sb3_drdt3's default attention-head count (what our runs use unless a variant says otherwise;
    d3rlpy's DT gets the same)."""
    import inspect

    from sb3_drdt3.policies import SeqPolicy

    return int(inspect.signature(SeqPolicy.__init__).parameters["n_heads"].default)


def run_dir(spec: dict) -> Path:
    return RUNS / spec["study"] / f"{spec['algo']}__{spec['dataset']}__s{spec['seed']}"


def _write_json(path: Path, obj) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    tmp.replace(path)


# ---------------------------------------------------------------------------------------- ours
def _evaluate(model, spec: dict, target: float, deterministic: bool = True) -> list[float]:
    from sb3_drdt3.evaluation import evaluate

    env = make_eval_env(min(spec["eval_episodes"], EVAL_ENVS), spec["eval_seed"])
    results = evaluate(model, env, spec["eval_episodes"], target_returns=[target], deterministic=deterministic)
    return results[0].returns.tolist()


def run_ours(spec: dict) -> dict:
    import gymnasium as gym
    import torch as th
    from stable_baselines3.common.callbacks import BaseCallback

    import sb3_drdt3

    th.set_num_threads(spec["threads"])
    cls_name, algo_kwargs, policy_kwargs = VARIANTS[spec["algo"]]
    algo_kwargs = {"precision": spec["precision"], "compile": spec.get("compile", False), **algo_kwargs}
    cls = getattr(sb3_drdt3, cls_name)
    folder = run_dir(spec)
    folder.mkdir(parents=True, exist_ok=True)
    ckpt, progress_path = folder / "model.zip", folder / "progress.json"
    dataset = DATASETS[spec["dataset"]]
    progress = json.loads(progress_path.read_text()) if progress_path.exists() and ckpt.exists() else None
    if progress is not None:
        model = cls.load(ckpt, env=gym.make("Hopper-v5"), dataset=dataset, device="cpu")
        print(f"resuming {folder.name} at step {model.num_timesteps}", flush=True)
    else:
        progress = {"curve": [], "train_s": 0.0, "eval_s": 0.0, "losses": []}
        model = cls(
            "MlpSeqPolicy", gym.make("Hopper-v5"), dataset=dataset, batch_size=spec["batch_size"],
            context_len=spec["context_len"], learning_rate=spec["learning_rate"],
            warmup_steps=spec["warmup_steps"], seed=spec["seed"], target_return=spec["target_return"],
            device="cpu", policy_kwargs=policy_kwargs or None, **algo_kwargs,
        )

    class Evaluator(BaseCallback):
        """Every ``eval_every`` steps: evaluate, record the diagnostics, checkpoint."""

        def _on_training_start(self) -> None:
            self.t0 = time.perf_counter()

        def _on_step(self) -> bool:
            step = self.model.num_timesteps
            if step % max(1, spec["steps"] // 40) == 0:
                progress["losses"].append({"step": step, **{k: float(v) for k, v in self.locals["losses"].items()}})
            if step % spec["eval_every"] and step != spec["steps"]:
                return True
            progress["train_s"] += time.perf_counter() - self.t0
            e0 = time.perf_counter()
            point = curve_point(self.model, spec, step)
            progress["curve"].append(point)
            progress["eval_s"] += time.perf_counter() - e0
            self.model.save(ckpt)
            _write_json(progress_path, progress)
            print(f"{time.strftime('%H:%M:%S')} {folder.name} step {step}: norm {point['normalized_mean']:.1f} "
                  f"coarse MSE {point['coarse_mse']:.4f}", flush=True)
            self.t0 = time.perf_counter()
            return True

    # Every (re)start of the run: the code and the training mode it continued with (a resumed run keeps the
    # checkpoint's precision/compile, whatever the new spec says).
    progress.setdefault("segments", []).append({"from_step": int(model.num_timesteps), "commit": commit_id(),
                                                "precision": model.precision, "trains_in": model.trains_in,
                                                "compile": bool(model.compile)})
    remaining = spec["steps"] - model.num_timesteps
    if remaining > 0:
        model.learn(remaining, callback=Evaluator(), log_interval=0, reset_num_timesteps=model.num_timesteps == 0)
    record = {"curve": progress["curve"], "train_s": progress["train_s"], "eval_s": progress["eval_s"],
              "losses": progress["losses"], "n_params": sum(p.numel() for p in model.policy.parameters()),
              "returns": progress["curve"][-1]["returns"], "segments": progress["segments"],
              "precision": model.precision, "trains_in": model.trains_in, "compile": bool(model.compile)}
    if model.policy.refiner is not None:
        # The paper's Algorithm 2 samples the reverse chain; the curve uses its deterministic mean path.
        record["stochastic_returns"] = _evaluate(model, spec, spec["target_return"], deterministic=False)
        # The same trained model acting with its coarse actions (refiner bypassed): does the refiner help?
        with refiner_bypassed(model):
            record["coarse_only_returns"] = _evaluate(model, spec, spec["target_return"])
    record["final_eval"] = final_evaluation(model, spec)
    best = spec["target_return"] / spec["eta"]  # the dataset's best episode return
    record["conditioning"] = conditioning_diagnostics(model, shift=0.5 * best)  # does it use the asked return?
    if spec["seed"] == 0:
        record["target_sweep"] = [{"eta": eta, "target": eta * best, "returns": _evaluate(model, spec, eta * best)}
                                  for eta in ETA_GRID]
    return record


def curve_point(model, spec: dict, step: int) -> dict:
    """One checkpoint of the learning curve: the curve's episodes at the run's target (``returns``), the action
    diagnostics on the fixed windows and, with a refiner, the same episodes with it bypassed
    (``coarse_only_returns``, recorded from session 20 on), so that the coarse head's own curve exists."""
    returns = _evaluate(model, spec, spec["target_return"])
    point = {"step": step, "returns": returns, "normalized_mean": float(normalise(returns).mean())}
    if model.policy.refiner is not None:
        with refiner_bypassed(model):
            bypassed = _evaluate(model, spec, spec["target_return"])
        point.update(coarse_only_returns=bypassed, coarse_only_normalized_mean=float(normalise(bypassed).mean()))
    return {**point, **window_diagnostics(model)}


def final_evaluation(model, spec: dict) -> dict:
    """The final model on :data:`FINAL_EPISODES` fresh episodes at the run's target (10 envs seeded
    :data:`FINAL_SEED` + i at their first reset, then 10 consecutive episodes each): ``returns``, and with a
    refiner ``stochastic_returns`` (the paper's sampler) and ``coarse_only_returns`` (the refiner bypassed) too,
    on the same episodes; the normalised means are added by :func:`normalise_final_eval`."""
    fresh = {**spec, "eval_episodes": FINAL_EPISODES, "eval_seed": FINAL_SEED}
    out = {"episodes": FINAL_EPISODES, "eval_seed": FINAL_SEED, "returns": _evaluate(model, fresh, spec["target_return"])}
    if model.policy.refiner is not None:
        out["stochastic_returns"] = _evaluate(model, fresh, spec["target_return"], deterministic=False)
        with refiner_bypassed(model):
            out["coarse_only_returns"] = _evaluate(model, fresh, spec["target_return"])
    return out


def normalise_final_eval(final: dict) -> dict:
    """``final`` (from :func:`final_evaluation`) with ``normalized_mean`` (and ``stochastic_normalized_mean``,
    ``coarse_only_normalized_mean`` where it has those returns)
    and ``normalized_se``: the standard error of that mean from its episodes' spread (the evaluation's own error)."""
    scores = normalise(final["returns"])
    final.update(normalized_mean=float(scores.mean()), normalized_se=float(scores.std(ddof=1) / np.sqrt(len(scores))))
    for key in ("stochastic", "coarse_only"):
        if f"{key}_returns" in final:
            final[f"{key}_normalized_mean"] = float(normalise(final[f"{key}_returns"]).mean())
    return final


# ---------------------------------------------------------------------------------------- BC, peers
def run_bc(spec: dict) -> dict:
    from bc import run_bc as train_and_evaluate

    return train_and_evaluate(spec, DATASETS[spec["dataset"]], make_eval_env, eval_every=spec["eval_every"])


def run_peer(spec: dict) -> dict:
    return run_d3rlpy(spec, eval_every=spec["eval_every"])


def _final_model(rec: dict, grid: str):
    """The final model of ``rec`` (a finished sb3_drdt3 run of ``grid``) from its run folder, or None where the
    folder no longer holds it."""
    import sb3_drdt3

    if rec.get("study") != grid or rec["algo"] not in VARIANTS or "error" in rec:
        return None
    ckpt = run_dir(rec) / "model.zip"
    if not ckpt.exists() or json.loads((ckpt.parent / "progress.json").read_text())["curve"][-1]["step"] != rec["steps"]:
        return None  # (gone, or not the final model)
    # (acting eager, through FastActor: the same fp32 function as the curve's compiled acting, without a compile
    # per model)
    return getattr(sb3_drdt3, VARIANTS[rec["algo"]][0]).load(ckpt, dataset=DATASETS[rec["dataset"]], device="cpu",
                                                              compile=False)


def backfill_final_eval(path: Path, grid: str) -> None:
    """Add ``final_eval`` (:func:`final_evaluation`) to the grid's finished sb3_drdt3 runs that lack it, from the
    final model their run folder still holds (runs that finished before the final evaluation existed); where a
    DRDT3 run has it without the refiner bypassed (before session 20), add that part alone, on the same episodes."""
    import torch as th

    th.set_num_threads(1)
    for rec in load_runs(path):
        final = rec.get("final_eval")
        if final is not None and ("coarse_only_returns" in final or VARIANTS.get(rec["algo"], ("",))[0] != "DRDT3"):
            continue
        if (model := _final_model(rec, grid)) is None:
            continue
        if final is None:
            rec["final_eval"] = normalise_final_eval(final_evaluation(model, rec))
        elif model.policy.refiner is None:
            continue  # (a DRDT3 built without a refiner: nothing to bypass)
        else:
            fresh = {**rec, "eval_episodes": final["episodes"], "eval_seed": final["eval_seed"]}
            with refiner_bypassed(model):
                final["coarse_only_returns"] = _evaluate(model, fresh, rec["target_return"])
            normalise_final_eval(final)
        append_run(path, rec)
        print(f"{rec['algo']} {rec['dataset']} seed {rec['seed']}: last {rec['normalized_mean']:.1f} on "
              f"{rec['eval_episodes']} episodes, {rec['final_eval']['normalized_mean']:.1f} on {FINAL_EPISODES}"
              + (f" ({rec['final_eval']['coarse_only_normalized_mean']:.1f} with the refiner bypassed)"
                 if "coarse_only_normalized_mean" in rec["final_eval"] else ""), flush=True)


def backfill_conditioning(path: Path, grid: str) -> None:
    """Add ``conditioning`` to the grid's finished sb3_drdt3 runs that lack it, from the final model their run
    folder still holds (a run that finished before the diagnostic existed)."""
    for rec in load_runs(path):
        if "conditioning" in rec or (model := _final_model(rec, grid)) is None:
            continue
        rec["conditioning"] = conditioning_diagnostics(model, shift=0.5 * rec["target_return"] / rec["eta"])
        append_run(path, rec)
        print(f"{rec['algo']} {rec['dataset']} seed {rec['seed']}: {rec['conditioning']}", flush=True)


def run_one(spec: dict) -> dict:
    run = run_ours if spec["algo"] in VARIANTS else run_bc if spec["algo"] == "bc" else run_peer
    body, record = recorded_run(spec, run)
    if body is None:
        return record
    for point in body["curve"]:
        point.setdefault("normalized_mean", float(normalise(point["returns"]).mean()))
    for point in body.get("target_sweep", []):
        point["normalized_mean"] = float(normalise(point["returns"]).mean())
    if "final_eval" in body:
        normalise_final_eval(body["final_eval"])
    for name in ("stochastic", "coarse_only"):
        if f"{name}_returns" in body:
            body[f"{name}_normalized_mean"] = float(normalise(body[f"{name}_returns"]).mean())
    last = normalise(body["returns"])
    best = max(body["curve"], key=lambda p: p["normalized_mean"])
    return {
        **record,
        "mean_return": float(np.mean(body["returns"])),
        "normalized_mean": float(last.mean()),  # the LAST checkpoint's score
        "normalized_std": float(last.std()),
        "best_normalized_mean": best["normalized_mean"],  # the BEST checkpoint's score (of the curve)
        "best_step": best["step"],
        "normalization": NORMALIZATION,
        **body,
    }


# ---------------------------------------------------------------------------------------- store, report
def key(run: dict) -> tuple:
    return (run.get("study"), run["algo"], run["dataset"], run["seed"], run["steps"], run["batch_size"])


def append_run(path: Path, rec: dict) -> list[dict]:
    """Add ``rec`` to the JSON store under a file lock (several studies may write one file)."""
    with open(path.with_suffix(".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        runs = [r for r in load_runs(path) if key(r) != key(rec)] + [rec]
        save_runs(path, runs)
    return runs


def _per_seed(runs: list[dict], algo: str, dataset: str) -> list[dict]:
    return sorted((r for r in runs if r["algo"] == algo and r["dataset"] == dataset), key=lambda r: r["seed"])


def last_score(run: dict) -> float:
    return run["normalized_mean"]


def run_spread(runs: list[dict], value=last_score) -> float:
    """How much one run's score (``value``: the last checkpoint's by default) varies: with 3 or more seeds
    the sample std of their values; with fewer, for the last checkpoint only, the pooled sample std of each
    run's evaluations over its second half (the wobble of one trained run, a lower bound: it leaves out how
    much the seeds' policies differ), or the 2 seeds' std if that is larger. NaN when none applies."""
    if len(runs) >= 3:
        return float(np.std([value(r) for r in runs], ddof=1))
    if value is not last_score:
        return float("nan")
    lasts = [r["normalized_mean"] for r in runs]
    tails = [[p["normalized_mean"] for p in r["curve"][len(r["curve"]) // 2:]] for r in runs]
    within = [np.var(t, ddof=1) for t in tails if len(t) > 1]
    spread = float(np.sqrt(np.mean(within))) if within else float("nan")
    return max(spread, float(np.std(lasts, ddof=1))) if len(runs) == 2 else spread


def gap_noise(runs: list[dict], dataset: str, seeds: list[int], value=last_score,
              algos: tuple[str, str] = ("drdt3", "dt")) -> float:
    """One standard error of mean(``algos[0]`` value) - mean(``algos[1]`` value) over ``seeds`` (DRDT3 minus DT
    by default; see :func:`run_spread`)."""
    n = len(seeds)
    spread = {a: run_spread([r for r in _per_seed(runs, a, dataset) if r["seed"] in seeds], value) for a in algos}
    return float(np.sqrt(sum(s**2 / n for s in spread.values())))


def tail_mean(run: dict, tail: int = 3) -> float:
    """The mean score of the run's last ``tail`` evaluations (the report's less noisy companion of the last)."""
    return float(np.mean([p["normalized_mean"] for p in run["curve"][-tail:]]))


def score_gap(runs: list[dict], dataset: str, algos: tuple[str, str], tail: int = 3) -> dict:
    """mean(``algos[0]``) - mean(``algos[1]``) over the seeds both have on ``dataset``: ``seeds``, and for each of
    ``last``, ``best`` and ``tail`` (the mean of the last ``tail`` evaluations) the gap and its standard error
    (``<name>_se``, :func:`gap_noise`; NaN where it does not apply)."""
    seeds = sorted({r["seed"] for r in _per_seed(runs, algos[0], dataset)}
                   & {r["seed"] for r in _per_seed(runs, algos[1], dataset)})
    out: dict = {"seeds": seeds}
    for name, value in (("last", last_score), ("best", lambda r: r["best_normalized_mean"]),
                        ("tail", lambda r: tail_mean(r, tail))):
        per = [[value(r) for r in _per_seed(runs, a, dataset) if r["seed"] in seeds] for a in algos]
        out[name] = float(np.mean(per[0]) - np.mean(per[1])) if seeds else float("nan")
        out[f"{name}_se"] = gap_noise(runs, dataset, seeds, value, algos) if seeds else float("nan")
    return out


def _fmt_gap(gap: dict, name: str) -> str:
    se = gap[f"{name}_se"]
    return f"{gap[name]:+.1f}" + (f" ± {se:.1f}" if np.isfinite(se) else "")


def final_score(run: dict) -> float:
    """The final model's score on the :data:`FINAL_EPISODES` fresh episodes."""
    return run["final_eval"]["normalized_mean"]


def final_eval_gap(runs: list[dict], dataset: str, algos: tuple[str, str]) -> dict:
    """mean(``algos[0]``) - mean(``algos[1]``) of :func:`final_score` over the seeds where both have a final
    evaluation: ``seeds``, ``gap``, ``se``, one standard error from the seeds' spread, sqrt(s_1^2 / n + s_2^2 / n)
    with s the seeds' sample std (as :func:`gap_noise` from 3 seeds; from 2 seeds too here, where it is rough; NaN
    for 1), and ``eval_se``, what the evaluation alone contributes to it, from the episodes' spread:
    sqrt(sum over algorithms and seeds of the runs' ``normalized_se``^2) / n (the two combine in quadrature)."""
    def score(r: dict) -> float | None:
        return final_score(r) if "final_eval" in r else None

    g = _paired_gap(runs, dataset, ((algos[0], score), (algos[1], score)))
    if not g["seeds"]:
        return {"seeds": [], "gap": float("nan"), "se": float("nan"), "eval_se": float("nan")}
    paired = [r for a in algos for r in _per_seed(runs, a, dataset) if r["seed"] in g["seeds"] and "final_eval" in r]
    eval_se = float(np.sqrt(sum(r["final_eval"]["normalized_se"] ** 2 for r in paired)) / len(g["seeds"]))
    return {"seeds": g["seeds"], "gap": g["gap"], "se": g["se"], "eval_se": eval_se}


def _paired_gap(runs: list[dict], dataset: str, sides: tuple[tuple[str, object], tuple[str, object]]) -> dict:
    """mean(value_0 of ``sides[0]``'s runs) - mean(value_1 of ``sides[1]``'s) over the seeds where both values
    exist (``sides``: (algorithm, run -> score or None)): ``seeds``, ``gap``, ``means`` and ``se``, one standard
    error from the seeds' spread, sqrt(s_0^2 / n + s_1^2 / n) (s: the sample std; NaN for one seed)."""
    values = [{r["seed"]: v for r in _per_seed(runs, algo, dataset) if (v := value(r)) is not None}
              for algo, value in sides]
    seeds = sorted(set(values[0]) & set(values[1]))
    if not seeds:
        return {"seeds": [], "gap": float("nan"), "means": (float("nan"),) * 2, "se": float("nan")}
    per = [np.array([v[s] for s in seeds]) for v in values]
    se = float(np.sqrt(sum(np.var(x, ddof=1) / len(seeds) for x in per))) if len(seeds) > 1 else float("nan")
    return {"seeds": seeds, "gap": float(per[0].mean() - per[1].mean()), "means": tuple(float(x.mean()) for x in per),
            "se": se}


def bypass_gaps(runs: list[dict], dataset: str, algo: str, ref: str = "dt") -> dict:
    """``algo`` acting with its coarse action alone (the refiner bypassed) minus ``ref`` (acting as trained), and
    ``algo`` refined minus ``ref`` over the same runs (those that have the bypass), at the last checkpoint (the
    curve's episodes: ``last`` and ``last_refined``), on the final model's fresh episodes (``fresh``,
    ``fresh_refined``) and by the mean of the last 3 checkpoints (``tail``, ``tail_refined``: runs whose last 3
    curve points all have it): :func:`_paired_gap` dicts."""
    def final(key: str):
        return lambda r: r.get("final_eval", {}).get(key)

    def tail_bypassed(r: dict, tail: int = 3):  # (curves record the bypass from session 20 on)
        points = r["curve"][-tail:]
        return float(np.mean([p["coarse_only_normalized_mean"] for p in points])) if len(points) == tail and all(
            "coarse_only_normalized_mean" in p for p in points) else None

    out = {}
    for name, bypassed, refined in (("last", lambda r: r.get("coarse_only_normalized_mean"), last_score),
                                    ("fresh", final("coarse_only_normalized_mean"), final("normalized_mean")),
                                    ("tail", tail_bypassed, tail_mean)):
        out[name] = _paired_gap(runs, dataset, ((algo, bypassed), (ref, refined)))
        only_with_bypass = lambda r, b=bypassed, v=refined: v(r) if b(r) is not None else None  # noqa: E731
        out[f"{name}_refined"] = _paired_gap(runs, dataset, ((algo, only_with_bypass), (ref, refined)))
    return out


def second_half_trend(run: dict) -> tuple[float, float | None]:
    """Is the run still improving? The least-squares slope of its normalised score over the second half of
    its evaluations (the same half :func:`run_spread` reads: ``curve[len // 2:]``), in points per 10,000
    steps, and its coarse action MSE at the last evaluation over the one at the start of that half (None
    without MSEs)."""
    tail = run["curve"][len(run["curve"]) // 2:]
    steps = np.array([p["step"] for p in tail], dtype=float)
    scores = np.array([p["normalized_mean"] for p in tail], dtype=float)
    slope = float(np.polyfit(steps / 10_000, scores, 1)[0]) if len(tail) > 1 else float("nan")
    mse = [p.get("coarse_mse") for p in (tail[0], tail[-1])]
    return slope, (mse[1] / mse[0] if None not in mse else None)


# The path from DT to DRDT3, one ingredient per rung: (label, algorithm, the run's score, its action MSE).
LADDER = (
    ("DT: GPT-2 block, MSE on the action", "dt", last_score, lambda r: r["curve"][-1].get("coarse_mse")),
    ("DT3: the Attention-TTT block and the paper's L1 loss (summed over action dimensions) instead", "dt3", last_score,
     lambda r: r["curve"][-1].get("coarse_mse")),
    ("DRDT3 acting on its coarse actions: + the diffusion loss trained jointly into the sequence model (and the "
     "L1 term weighted zeta = 0.2)", "drdt3",
     lambda r: r["coarse_only_normalized_mean"], lambda r: r["curve"][-1].get("coarse_mse")),
    ("DRDT3: + the refiner at acting (deterministic sampler)", "drdt3", last_score,
     lambda r: r["curve"][-1].get("refined_mse")),
    ("DRDT3 with the paper's stochastic sampler (Algorithm 2)", "drdt3",
     lambda r: r["stochastic_normalized_mean"], lambda r: None),
)


def ingredient_ladder(runs: list[dict], dataset: str) -> tuple[list[int], list[dict]]:
    """The :data:`LADDER` on ``dataset``, over the seeds that DT, DT3 and DRDT3 all have (with the coarse-only
    and stochastic scores). Per rung: ``label``, ``mean`` score and ``mse`` over those seeds, and ``step``, its
    mean minus the rung above's, with ``se``, one standard error of that step: paired over seeds where both
    rungs are the same trained models (DRDT3's three ways of acting), else unpaired on purpose (runs of two
    algorithms that share a seed are independent trainings) from the two sets of seeds' spread,
    sqrt(s1^2 / n + s2^2 / n); NaN below 3 seeds, as in :func:`run_spread`. ``mse`` is None unless every seed
    has one. Returns ``(seeds, rows)``."""
    have = [{r["seed"] for r in _per_seed(runs, algo, dataset)
             if algo != "drdt3" or {"coarse_only_normalized_mean", "stochastic_normalized_mean"} <= r.keys()}
            for algo in ("dt", "dt3", "drdt3")]
    seeds = sorted(set.intersection(*have))
    rows: list[dict] = []
    previous = None
    for label, algo, score, mse in LADDER:
        by_seed = {r["seed"]: r for r in _per_seed(runs, algo, dataset)}
        values = np.array([score(by_seed[s]) for s in seeds], dtype=float)
        mses = [mse(by_seed[s]) for s in seeds]
        row = {"label": label, "algo": algo, "values": values, "mean": float(values.mean()) if seeds else float("nan"),
               "mse": float(np.mean(mses)) if mses and None not in mses else None, "step": None, "se": None}
        if previous is not None and seeds:
            row["step"] = row["mean"] - previous["mean"]
            n = len(seeds)
            if n < 3:
                row["se"] = float("nan")
            elif previous["algo"] == algo:
                row["se"] = float(np.std(values - previous["values"], ddof=1) / np.sqrt(n))
            else:
                row["se"] = float(np.sqrt((np.var(values, ddof=1) + np.var(previous["values"], ddof=1)) / n))
        rows.append(row)
        previous = row
    return seeds, rows


# two-sided 5 % critical values of Student's t by degrees of freedom (a df between two keys uses the smaller key:
# conservative)
_T95 = {1: 12.71, 2: 4.30, 3: 3.18, 4: 2.78, 5: 2.57, 6: 2.45, 7: 2.36, 8: 2.31, 9: 2.26, 10: 2.23, 12: 2.18,
        15: 2.13, 20: 2.09, 25: 2.06, 30: 2.04, 40: 2.02, 60: 2.00, 120: 1.98}


def t95(df: int) -> float:
    """The two-sided 5 % critical value of Student's t at ``df`` degrees of freedom (rounded down to a table key)."""
    return _T95[max(k for k in _T95 if k <= df)]


def refiner_pairs(runs: list[dict]) -> list[dict]:
    """Does the refiner help? Paired over every finished run with a refiner, per dataset and all together.

    Each run's final model acted three ways on the curve's evaluation episodes: refined with the deterministic
    sampler (the curve's last point), with the paper's stochastic sampler, and with its coarse action alone (the
    refiner bypassed). Per group: ``n`` runs, the three means, the paired differences from the deterministic
    refined score (mean, standard error, and ``t95`` at n - 1 df: a |difference| above ``t95 * se`` passes a
    t-test at 5 %), and the refined minus coarse action MSE on the fixed windows, relative to the coarse MSE.
    """
    rs = [r for r in runs if {"coarse_only_normalized_mean", "stochastic_normalized_mean"} <= r.keys()]
    groups = [(ds, [r for r in rs if r["dataset"] == ds]) for ds in dict.fromkeys(r["dataset"] for r in rs)]
    if len(groups) > 1:
        groups.append(("all", rs))
    out = []
    for name, group in groups:
        det = np.array([r["normalized_mean"] for r in group])
        row = {"group": name, "n": len(group), "refined": float(det.mean())}
        for field, label in (("coarse_only_normalized_mean", "bypassed"), ("stochastic_normalized_mean", "stochastic")):
            diff = np.array([r[field] for r in group]) - det
            row[label] = float(np.mean([r[field] for r in group]))
            row[f"{label}_minus_refined"] = float(diff.mean())
            row[f"{label}_se"] = float(diff.std(ddof=1) / np.sqrt(len(diff))) if len(diff) > 1 else float("nan")
        rel = [r["curve"][-1]["refined_mse"] / r["curve"][-1]["coarse_mse"] - 1 for r in group
               if "refined_mse" in r["curve"][-1]]
        row["mse_refined_vs_coarse"] = float(np.mean(rel)) if rel else float("nan")
        row["t95"] = t95(len(group) - 1) if len(group) > 1 else float("nan")
        out.append(row)
    return out


def _fmt(values: list[float]) -> str:
    if not values:
        return "—"
    if len(values) == 1:
        return f"{values[0]:.1f} (1 seed)"
    return f"{np.mean(values):.1f} ± {np.std(values):.1f} ({len(values)} seeds)"


def write_report(runs: list[dict], grid: str) -> None:
    """``results/study_<grid>.md`` and the plots, from the grid's finished runs."""
    sel = [r for r in runs if r.get("study") == grid and "error" not in r]
    if not sel:
        return
    cfg = GRIDS[grid]
    datasets = [d for d in DATASETS if any(r["dataset"] == d for r in sel)]
    order = list(dict.fromkeys(a for a, _, _ in cfg["runs"]))
    algos = [a for a in order if any(r["algo"] == a for r in sel)]
    r0 = sel[0]
    lines = [
        f"# Score study `{grid}`", "",
        f"Budget: **{cfg['steps']} gradient steps at batch {r0['batch_size']}** for every algorithm, evaluated every "
        f"{cfg['eval_every']} steps on {r0['eval_episodes']} Hopper-v5 episodes (reset seeds {r0['eval_seed']}+i, the same "
        f"for all). Return-conditioned methods start from {ETA:g} x the dataset's best episode return (the paper's "
        f"rule, the same eta for all). sb3_drdt3 runs: precision `{r0.get('precision', 'fp32')}` (eager or compiled, "
        f"and fp32 where the CPU had no bf16 kernels: see the run list at the end), lr "
        f"{r0['learning_rate']:g}, warm-up {r0['warmup_steps']}, K={r0['context_len']}, library defaults otherwise. "
        "D4RL-normalised. **last** = the final checkpoint's score, **best** = the best evaluation of the curve "
        "(what most of the literature reports); cells are mean ± std over seeds of the per-seed means.", "",
    ]
    for title, field in (("Last checkpoint", "normalized_mean"), ("Best checkpoint", "best_normalized_mean")):
        lines += [f"## {title}", "", "| algorithm | " + " | ".join(datasets) + " |", "|---|" + "---|" * len(datasets)]
        for algo in algos:
            cells = [_fmt([r[field] for r in _per_seed(sel, algo, ds)]) for ds in datasets]
            lines.append(f"| {LABELS.get(algo, algo)} | " + " | ".join(cells) + " |")
        lines.append("")
    tail = min(3, cfg["steps"] // cfg["eval_every"])  # a less noisy companion of "last" (supplementary, labelled)
    jumps = [abs(a["normalized_mean"] - b["normalized_mean"]) for r in sel for a, b in zip(r["curve"], r["curve"][1:])]
    lines += [f"## Mean of the last {tail} checkpoints (steps {cfg['steps'] - (tail - 1) * cfg['eval_every']}-"
              f"{cfg['steps']}; supplementary, less noisy than one checkpoint: consecutive evaluations of one run "
              f"differ by {np.median(jumps):.0f} points (median), up to {max(jumps):.0f})", "",
              "| algorithm | " + " | ".join(datasets) + " |", "|---|" + "---|" * len(datasets)]
    for algo in algos:
        cells = [_fmt([tail_mean(r, tail) for r in _per_seed(sel, algo, ds)]) for ds in datasets]
        lines.append(f"| {LABELS.get(algo, algo)} | " + " | ".join(cells) + " |")
    lines.append("")
    pairs = [(pair, title) for pair, title in (
        (("drdt3", "dt"), "DRDT3 (paper recipe) minus DT, per dataset (issue 11: >= +10 on medium and medium-replay, "
                          "mean of 3 seeds, last checkpoint; >= 0 on medium-expert)"),
        (("dt3", "dt"), "DT3 minus DT (issue 11: DT3 >= DT)")) if set(pair) <= set(algos)]
    for (first, second), title in pairs:
        lines += [f"## The goal: {title}", "",
                  f"| dataset | seeds (both) | last ± SE | best ± SE | mean of last {tail} ± SE |",
                  "|---|---|---|---|---|"]
        for ds in datasets:
            gap = score_gap(sel, ds, (first, second), tail)
            if gap["seeds"]:
                lines.append(f"| {ds} | {len(gap['seeds'])} | " + " | ".join(_fmt_gap(gap, n) for n in ("last", "best", "tail"))
                             + " |")
        lines.append("")
    others = [a for a in algos if a != "dt" and "dt" in algos]
    if others:  # the goal's measure for every algorithm, so that a recommended variant can be read off
        lines += [f"## Every algorithm minus DT (last ± SE / best ± SE / mean of last {tail} ± SE, over the seeds "
                  "both have; the goal asks a DRDT3 recipe for >= +10 on medium and medium-replay at 3 seeds and "
                  ">= 0 on medium-expert, and DT3 >= DT)", "",
                  "| algorithm | " + " | ".join(datasets) + " |", "|---|" + "---|" * len(datasets)]
        for algo in others:
            cells = []
            for ds in datasets:
                gap = score_gap(sel, ds, (algo, "dt"), tail)
                cells.append(" / ".join(_fmt_gap(gap, n) for n in ("last", "best", "tail"))
                             + f" ({len(gap['seeds'])} seed{'s' if len(gap['seeds']) > 1 else ''})"
                             if gap["seeds"] else "—")
            lines.append(f"| {LABELS.get(algo, algo)} | " + " | ".join(cells) + " |")
        lines.append("")
    if pairs:
        lines += ["SE: one standard error of the gap at this many seeds, sqrt(s_1^2 / n + s_2^2 / n), "
                  "where s is the spread of one run's score. With 3+ seeds s is the seeds' sample std (for each "
                  "column); with fewer, for the last checkpoint only, it is the larger of the seeds' std (2 "
                  "seeds) and the runs' own wobble (the pooled sample std of their evaluations over the second "
                  "half of training), a lower bound. A gap inside ±2 SE is not distinguishable from zero; with "
                  "3 seeds per side a t-test at 5 % needs about ±2.8 SE.", ""]
    if any("final_eval" in r for r in sel):
        lines += _final_eval_section(sel, datasets, algos)
    ladder = {ds: ingredient_ladder(sel, ds) for ds in datasets}
    if any(seeds for seeds, _ in ladder.values()):
        lines += ["## Which ingredient? From DT to DRDT3 one at a time (last checkpoint)", "",
                  "Each rung adds one ingredient to the one above: mean normalised score over the seeds that DT, DT3 "
                  "and DRDT3 all have, the step from the rung above ± one standard error (from 3 seeds on; paired "
                  "over seeds where both rungs are the same trained DRDT3 models, else from the two sets of seeds' "
                  "spread; with 3 seeds a t-test at 5 % needs about 4.3 SE paired and 2.8 SE unpaired), and the "
                  "action MSE on the fixed windows (coarse, or refined for the refiner's rung). The DT -> DT3 rung "
                  "changes the block and the loss together; `dt3_l2` (DT3 with DT's loss) splits them where it ran.", "",
                  "| dataset | seeds | rung | score | step ± SE | action MSE |", "|---|---|---|---|---|---|"]
        for ds, (seeds, rows) in ladder.items():
            if not seeds:
                continue
            for row in rows:
                step = "" if row["step"] is None else f"{row['step']:+.1f}" + (
                    f" ± {row['se']:.1f}" if np.isfinite(row["se"]) else "")
                mse = "—" if row["mse"] is None else f"{row['mse']:.4f}"
                lines.append(f"| {ds} | {','.join(map(str, seeds))} | {row['label']} | {row['mean']:.1f} | {step} | {mse} |")
        lines.append("")
    half = r0["curve"][len(r0["curve"]) // 2]["step"]  # where second_half_trend's half starts
    lines += [f"## Are the curves still rising? (the second half of the evaluations, steps {half}-{cfg['steps']})", "",
              "Slope: the least-squares slope of the normalised score over that half's evaluations, in points per "
              "10,000 steps, mean ± standard error over seeds (one seed: its own slope); a slope inside ±2 SE is "
              "flat, and with 3 seeds a t-test at 5 % needs about ±4.3 SE (2 degrees of freedom). Fit: the coarse action MSE on the fixed windows at the end over the one at the half "
              "(below 1: the model still fits the data better).", "",
              "| algorithm | dataset | seeds | score slope (points / 10k steps) | fit: MSE end / MSE half |",
              "|---|---|---|---|---|"]
    for algo in algos:
        for ds in datasets:
            trends = [second_half_trend(r) for r in _per_seed(sel, algo, ds)]
            if not trends:
                continue
            slopes = [t[0] for t in trends]
            fits = [t[1] for t in trends if t[1] is not None]
            spread = f" ± {np.std(slopes, ddof=1) / np.sqrt(len(slopes)):.1f}" if len(slopes) > 1 else ""
            lines.append(f"| {LABELS.get(algo, algo)} | {ds} | {len(trends)} | {np.mean(slopes):+.1f}{spread} | "
                         + (f"{np.mean(fits):.2f}" if fits else "—") + " |")
    lines.append("")
    ours = [a for a in algos if a in VARIANTS]
    if ours:
        lines += ["## Action error at the last checkpoint (MSE vs the dataset's actions on 4096 fixed windows, [-1, 1] units)",
                  "", "| algorithm | dataset | seeds | coarse MSE | refined MSE | last, stochastic sampler | "
                  "last, refiner bypassed | curve (normalised, per eval) |", "|---|---|---|---|---|---|---|---|"]
        for algo in ours:
            for ds in datasets:
                rs = _per_seed(sel, algo, ds)
                if not rs:
                    continue
                coarse = np.mean([r["curve"][-1]["coarse_mse"] for r in rs])
                stoch = [r["stochastic_normalized_mean"] for r in rs if "stochastic_normalized_mean" in r]
                bypass = [r["coarse_only_normalized_mean"] for r in rs if "coarse_only_normalized_mean" in r]
                refined = [r["curve"][-1]["refined_mse"] for r in rs if "refined_mse" in r["curve"][-1]]
                curve = np.mean([[p["normalized_mean"] for p in r["curve"]] for r in rs], axis=0)
                lines.append(f"| {LABELS.get(algo, algo)} | {ds} | {len(rs)} | {coarse:.4f} | "
                             + (f"{np.mean(refined):.4f}" if refined else "—") + " | "
                             + (f"{np.mean(stoch):.1f}" if stoch else "—") + " | "
                             + (f"{np.mean(bypass):.1f}" if bypass else "—") + " | "
                             + " ".join(f"{v:.0f}" for v in curve) + " |")
        lines.append("")
    bypass_rows = [(algo, ds, bypass_gaps(sel, ds, algo)) for algo in ours for ds in datasets
                   if any("coarse_only_normalized_mean" in r for r in _per_seed(sel, algo, ds))]
    if bypass_rows and "dt" in algos:
        lines += ["## Acting with the coarse action alone (the refiner bypassed) minus DT", "",
                  "The same final models as trained, acting with DT3's coarse action alone, against DT as trained, "
                  "over the seeds both have (± one standard error from the seeds' spread); the refined minus DT on "
                  f"the same seeds beside it. Last checkpoint: the curve's episodes; fresh: the {FINAL_EPISODES} "
                  "fresh episodes; mean of last 3: the last three checkpoints (the bypass on fresh episodes and "
                  "on every checkpoint is recorded from session 20 on, so fewer seeds may have them). "
                  "Found after the fact (the refiner is the method): read as a diagnostic, not a recipe.", "",
                  "| algorithm | dataset | seeds | last: bypassed - DT | last: refined - DT | seeds (fresh) | "
                  "fresh: bypassed - DT | fresh: refined - DT | seeds (mean of last 3) | last 3: bypassed - DT | "
                  "last 3: refined - DT |", "|---|---|---|---|---|---|---|---|---|---|---|"]

        def cell(g: dict) -> str:
            return f"{g['gap']:+.1f}" + (f" ± {g['se']:.1f}" if np.isfinite(g["se"]) else "") if g["seeds"] else "—"

        for algo, ds, g in bypass_rows:
            lines.append(f"| {LABELS.get(algo, algo)} | {ds} | {','.join(map(str, g['last']['seeds'])) or '—'} | "
                         f"{cell(g['last'])} | {cell(g['last_refined'])} | "
                         f"{','.join(map(str, g['fresh']['seeds'])) or '—'} | {cell(g['fresh'])} | "
                         f"{cell(g['fresh_refined'])} | {','.join(map(str, g['tail']['seeds'])) or '—'} | "
                         f"{cell(g['tail'])} | {cell(g['tail_refined'])} |")
        lines.append("")
    pooled = refiner_pairs(sel)
    if pooled:
        lines += ["## Does the refiner help? Paired over every finished run with a refiner (all recipes)", "",
                  "The same final models acting three ways on the curve's evaluation episodes: refined (the "
                  "deterministic sampler, the curve's last point), with the paper's stochastic sampler, and with the "
                  "coarse action alone (the refiner bypassed). Differences are paired per run, ± one standard error; "
                  "|difference| > t95 x SE passes a t-test at 5 %. Action MSE: refined over coarse on the fixed "
                  "windows, minus 1.", "",
                  "| dataset | runs | refined | bypassed - refined ± SE | stochastic - refined ± SE | t95 | "
                  "refined MSE vs coarse |", "|---|---|---|---|---|---|---|"]
        for row in pooled:
            se = {k: f" ± {row[k + '_se']:.1f}" if np.isfinite(row[k + "_se"]) else "" for k in ("bypassed", "stochastic")}
            lines.append(f"| {row['group']} | {row['n']} | {row['refined']:.1f} | "
                         f"{row['bypassed_minus_refined']:+.1f}{se['bypassed']} | "
                         f"{row['stochastic_minus_refined']:+.1f}{se['stochastic']} | "
                         + (f"{row['t95']:.2f}" if np.isfinite(row["t95"]) else "—") + " | "
                         + (f"{100 * row['mse_refined_vs_coarse']:+.1f} %" if np.isfinite(row["mse_refined_vs_coarse"])
                            else "—") + " |")
        lines.append("")
    cond = [r for r in sel if "conditioning" in r]
    if cond:
        lines += ["## Does the model use the return it is asked for? (final model, the same 4096 windows)", "",
                  "RTG effect: mean |a(RTG + s) - a(RTG - s)| / 2 of the coarse action ([-1, 1] units), every "
                  "return-to-go of the window moved by s = half the dataset's best return; state effect: mean "
                  "|a - a'| with the newest state swapped for another window's (see `common.conditioning_diagnostics`).",
                  "", "| algorithm | dataset | seeds | RTG effect | state effect | ratio |", "|---|---|---|---|---|---|"]
        for algo in ours:
            for ds in datasets:
                rs = _per_seed(cond, algo, ds)
                if rs:
                    c = {k: np.mean([r["conditioning"][k] for r in rs]) for k in ("rtg_effect", "state_effect",
                                                                                 "rtg_effect_ratio")}
                    lines.append(f"| {LABELS.get(algo, algo)} | {ds} | {len(rs)} | {c['rtg_effect']:.3f} | "
                                 f"{c['state_effect']:.3f} | {c['rtg_effect_ratio']:.2f} |")
        lines.append("")
    sweeps = [r for r in sel if r.get("target_sweep")]
    if sweeps:
        lines += ["## Target-return sweep (seed 0, last checkpoint): normalised return per eta", "",
                  "| algorithm | dataset | " + " | ".join(f"eta {e:g}" for e in ETA_GRID) + " |",
                  "|---|---|" + "---|" * len(ETA_GRID)]
        for r in sweeps:
            lines.append(f"| {LABELS.get(r['algo'], r['algo'])} | {r['dataset']} | "
                         + " | ".join(f"{p['normalized_mean']:.1f}" for p in r["target_sweep"]) + " |")
        lines.append("")
    def minutes(r: dict) -> float:  # training + evaluation over all segments of a resumed run, else wall time
        return (r["train_s"] + r.get("eval_s", 0.0)) / 60 if "train_s" in r else r["wall_s"] / 60

    cpus = Counter(r["machine"]["cpu"] for r in sel if "machine" in r)
    lines += [f"Machines: {sum(1 for r in sel if 'machine' not in r)} runs from before runs recorded theirs "
              "(sessions 1-13, Intel CPUs with AMX)" + "".join(f"; {n} on {cpu}" for cpu, n in cpus.items())
              + ". The hopper-medium and medium-expert builds differ between CPU types (the same seeded build: "
              "normalised mean 48.8 on the Intel machines, 47.5 on the AMD EPYC), medium-replay does not (a stored "
              "replay buffer).", ""]
    lines += ["Runs (commit, training mode, time training + evaluating; a resumed run lists the commit of each "
              "segment): " + "; ".join(
        f"{r['algo']}/{r['dataset']}/s{r['seed']} "
        + ("+".join(dict.fromkeys(seg["commit"] for seg in r["segments"])) if r.get("segments") else r["commit"]) + " "
        + (f"{_precision_label(r)}{' compiled' if r.get('compile') else ' eager'} " if r["algo"] in VARIANTS else "")
        + f"{minutes(r):.0f} min" + (f" ({_machine_label(r['machine'])})" if "machine" in r else "") for r in sel), "",
        f"Generated by `benchmarks/study.py --grid {grid}` from `scores.json`."]
    (RESULTS / f"study_{grid}.md").write_text("\n".join(lines) + "\n")
    _plots(sel, grid, datasets, algos)


def _final_eval_section(sel: list[dict], datasets: list[str], algos: list[str]) -> list[str]:
    """The report's tables of the final models' :data:`FINAL_EPISODES`-episode evaluation (``sel``: the grid's runs)."""
    final = [r for r in sel if "final_eval" in r]
    missing = [f"{r['algo']}/{r['dataset']}/s{r['seed']}" for r in sel if r["algo"] in VARIANTS and "final_eval" not in r]
    err10 = [float(np.std(normalise(r["curve"][-1]["returns"]), ddof=1) / np.sqrt(len(r["curve"][-1]["returns"])))
             for r in final]
    err100 = [r["final_eval"]["normalized_se"] for r in final]
    n_envs = min(FINAL_EPISODES, EVAL_ENVS)
    lines = [f"## Last checkpoint on {FINAL_EPISODES} fresh episodes (the final model; sb3_drdt3 runs whose final "
             "model was kept)", "",
             f"The final model evaluated again on {FINAL_EPISODES} episodes at the same target ({n_envs} envs seeded "
             f"{FINAL_SEED}+i, i = 0-{n_envs - 1}, at their first reset, {FINAL_EPISODES // n_envs} consecutive episodes "
             f"each; the curve's envs start from seeds {sel[0]['eval_seed']}+i): the same quantity as the last "
             "checkpoint's score above, measured more precisely. One run's evaluation error (the standard error of "
             "its mean score from its episodes' spread; root mean square over these "
             f"{len(final)} runs, the size that enters a mean of runs): {np.sqrt(np.mean(np.square(err10))):.1f} "
             f"points on the curve's last {len(final[0]['curve'][-1]['returns'])} episodes, "
             f"{np.sqrt(np.mean(np.square(err100))):.1f} on these {FINAL_EPISODES}. "
             "Runs without a final evaluation (their final model was not kept, or it is not yet backfilled): "
             + (", ".join(missing) if missing else "none") + "; so the seeds can differ from the tables above.", "",
             "| algorithm | " + " | ".join(datasets) + " |", "|---|" + "---|" * len(datasets)]
    for algo in [a for a in algos if any(r["algo"] == a for r in final)]:
        rows = [("", final_score, final)]
        for key, suffix in (("stochastic", ", stochastic sampler"), ("coarse_only", ", refiner bypassed")):
            with_key = [r for r in final if r["algo"] == algo and f"{key}_normalized_mean" in r["final_eval"]]
            if with_key:
                # only the runs that have it (the bypass on fresh episodes is recorded from session 20 on)
                rows.append((suffix, lambda r, k=key: r["final_eval"].get(f"{k}_normalized_mean"), with_key))
        for suffix, value, have in rows:
            cells = [_fmt([value(r) for r in _per_seed(have, algo, ds)]) for ds in datasets]
            lines.append(f"| {LABELS.get(algo, algo)}{suffix} | " + " | ".join(cells) + " |")
    lines += ["", f"| gap ({FINAL_EPISODES} episodes) | dataset | seeds (both) | gap ± SE | evaluation's part of the SE |",
              "|---|---|---|---|---|"]
    for pair, label in ((("drdt3", "dt"), "DRDT3 (paper recipe) minus DT"), (("dt3", "dt"), "DT3 minus DT")):
        for ds in datasets:
            g = final_eval_gap(final, ds, pair) if set(pair) <= set(algos) else {"seeds": []}
            if g["seeds"]:
                se = (f" ± {g['se']:.1f}" + (" (2 seeds: rough)" if len(g["seeds"]) == 2 else "")
                      if np.isfinite(g["se"]) else "")
                lines.append(f"| {label} | {ds} | {','.join(map(str, g['seeds']))} | {g['gap']:+.1f}{se} | "
                             f"± {g['eval_se']:.1f} |")
    return lines + ["", "SE from the seeds' spread, sqrt(s_1^2 / n + s_2^2 / n) (s: the seeds' sample std; from 2 "
                    "seeds a rough estimate); the evaluation's part: the SE the evaluation's own error alone would "
                    "give, from the episodes' spread. The two combine in quadrature: the rest, sqrt(SE^2 - "
                    "evaluation^2), is how much the seeds' trained policies differ.", ""]


def _plots(sel: list[dict], grid: str, datasets: list[str], algos: list[str]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    for ds in datasets:
        fig, ax = plt.subplots(figsize=(7, 4.5))
        for algo in algos:
            rs = _per_seed(sel, algo, ds)
            if not rs:
                continue
            steps = [p["step"] for p in rs[0]["curve"]]
            ys = np.array([[p["normalized_mean"] for p in r["curve"]] for r in rs if len(r["curve"]) == len(steps)])
            mean = ys.mean(axis=0)
            ax.plot(steps, mean, marker="o", ms=3, label=f"{LABELS.get(algo, algo)} ({len(ys)} seed{'s' * (len(ys) > 1)})")
            if len(ys) > 1:
                ax.fill_between(steps, ys.min(axis=0), ys.max(axis=0), alpha=0.15)
        _save_plot(plt, fig, ax, RESULTS / f"study_{grid}_{ds}_curves.png", xlabel="gradient steps (batch 256)",
                   ylabel="D4RL-normalised return", title=f"{ds}: mean, band = min-max over seeds")
        sweeps = [r for r in sel if r["dataset"] == ds and r.get("target_sweep")]
        if sweeps:
            fig, ax = plt.subplots(figsize=(6, 4.5))
            for r in sweeps:
                asked = [p["target"] for p in r["target_sweep"]]
                got = [float(np.mean(p["returns"])) for p in r["target_sweep"]]
                ax.plot(asked, got, marker="o", label=LABELS.get(r["algo"], r["algo"]))
            lim = max(max(p["target"] for r in sweeps for p in r["target_sweep"]), 1.0)
            ax.plot([0, lim], [0, lim], "k:", lw=1, label="returned = asked")
            _save_plot(plt, fig, ax, RESULTS / f"study_{grid}_{ds}_target_sweep.png", xlabel="target return asked",
                       ylabel="mean return (10 episodes)", title=f"{ds}: target-return sweep")


def _machine_label(machine: dict) -> str:
    """The CPU a run ran on, with its family/model where recorded (one model name covers several generations)."""
    if machine.get("cpu_family") is None:
        return machine["cpu"]
    return f"{machine['cpu']}, family {machine['cpu_family']} model {machine['cpu_model']}"


def _precision_label(run: dict) -> str:
    """The run's training precision, saying so where the CPU lacked the bf16 that was asked."""
    asked = run.get("precision", "fp32")
    ran = run.get("trains_in", asked)  # (runs before session 16 did not record it: they ran as asked)
    return asked if ran == asked else f"{ran} ({asked} asked; this CPU has no bf16 kernels)"


def _save_plot(plt, fig, ax, path: Path, **labels: str) -> None:
    """Label, grid and legend ``ax``, then write ``fig`` to ``path`` and close it."""
    ax.set(**labels)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def git_commit(message: str) -> None:
    paths = [str(p) for p in [RESULTS / "scores.json", *RESULTS.glob("study_*.md"), *RESULTS.glob("study_*.png")]]
    for _ in range(10):
        subprocess.run(["git", "add", "--", *paths], cwd=RESULTS, capture_output=True)
        proc = subprocess.run(["git", "commit", "-q", "-m", message, "--", *paths], cwd=RESULTS, capture_output=True,
                              text=True)
        if proc.returncode == 0 or "nothing to commit" in proc.stdout + proc.stderr:
            return
        time.sleep(3)  # another git process holds the index lock
    print(f"git commit failed: {proc.stderr.strip()}", flush=True)


def main() -> None:
    global RESULTS, RUNS
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--grid", choices=list(GRIDS), required=True)
    parser.add_argument("--only", nargs="+", help="run only these algorithms of the grid")
    parser.add_argument("--datasets", nargs="+", choices=sorted(DATASETS),
                        help="run only the grid's runs on these datasets (with --only, to split one algorithm's runs "
                             "between processes that never run the same run)")
    parser.add_argument("--seeds", nargs="+", type=int, help="run only the grid's runs with these seeds")
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--eval-seed", type=int, default=10_000)
    parser.add_argument("--learning-rate", type=float, default=3e-4)
    parser.add_argument("--context-len", type=int, default=6)
    parser.add_argument("--precision", choices=["fp32", "bf16"], default="bf16", help="sb3_drdt3's training path")
    parser.add_argument("--compile", action=argparse.BooleanOptionalAction, default=True,
                        help="sb3_drdt3's compile=True (the training step and acting; runs recorded before "
                             "session 4 were eager)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--jobs", type=int, default=1)
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "scores.json")
    parser.add_argument("--commit", action="store_true", help="git-commit the results after every finished run")
    parser.add_argument("--table-only", action="store_true")
    parser.add_argument("--backfill-final-eval", action="store_true",
                        help=f"evaluate the final models of finished runs that lack it on {FINAL_EPISODES} fresh episodes")
    parser.add_argument("--backfill-conditioning", action="store_true",
                        help="add the return-conditioning diagnostic to finished runs whose final model is in --runs-dir")
    parser.add_argument("--runs-dir", type=Path, default=RUNS,
                        help="where unfinished runs keep their checkpoints (default: $SB3_DRDT3_STUDY_RUNS, else "
                        "benchmarks/runs/study of this script's tree)")
    args = parser.parse_args()
    RUNS = args.runs_dir.resolve()
    os.environ["SB3_DRDT3_STUDY_RUNS"] = str(RUNS)  # (the spawned workers import this module afresh)
    RESULTS = args.out.resolve().parent  # tables, plots and commits go next to the results file
    RESULTS.mkdir(parents=True, exist_ok=True)  # (a new grid's own folder, e.g. results/amd_hme)
    cfg = GRIDS[args.grid]
    if args.backfill_conditioning:
        backfill_conditioning(args.out, args.grid)
    if args.backfill_final_eval:
        backfill_final_eval(args.out, args.grid)
    if args.table_only or args.backfill_conditioning or args.backfill_final_eval:
        write_report(load_runs(args.out), args.grid)
        return
    selected = [(algo, ds, seed) for algo, ds, seed in cfg["runs"]
                if (not args.only or algo in args.only) and (not args.datasets or ds in args.datasets)
                and (not args.seeds or seed in args.seeds)]
    data = {ds: data_summary(ds) for ds in {ds for _, ds, _ in selected}}  # only the datasets these runs use
    specs = [
        dict(study=args.grid, algo=algo, dataset=ds, seed=seed, steps=cfg["steps"], eval_every=cfg["eval_every"],
             batch_size=args.batch_size, eval_episodes=args.eval_episodes, eval_seed=args.eval_seed, eta=ETA,
             target_return=ETA * data[ds]["best_return"], data=data[ds], learning_rate=args.learning_rate, warmup_steps=cfg["steps"] // 10,
             context_len=args.context_len, precision=args.precision, compile=args.compile, threads=args.threads,
             **({"n_heads": library_heads()} if algo == "d3rlpy_dt" else {}))  # d3rlpy's DT at our size
        for algo, ds, seed in selected
    ]
    done = {key(r) for r in load_runs(args.out) if "error" not in r}
    specs = [s for s in specs if key(s) not in done]
    print(f"checkpoints in {RUNS}; resuming: {', '.join(run_dir(s).name for s in specs if (run_dir(s) / 'model.zip').exists()) or 'none'}",
          flush=True)
    for rec in finished_runs(run_one, specs, args.jobs):
        runs = append_run(args.out, rec)
        write_report(runs, args.grid)
        name = f"{rec['algo']} {rec['dataset']} seed {rec['seed']}"
        if "error" in rec:
            print(f"FAILED {name}:\n{rec['error']}", flush=True)
            continue
        print(f"{time.strftime('%H:%M:%S')} DONE {name}: last {rec['normalized_mean']:.1f}, best "
              f"{rec['best_normalized_mean']:.1f} at {rec['best_step']} (train {rec['train_s'] / 60:.0f} min)",
              flush=True)
        if args.commit:
            git_commit(f"benchmarks: study {args.grid}: {name} (last {rec['normalized_mean']:.1f}, "
                       f"best {rec['best_normalized_mean']:.1f})")


if __name__ == "__main__":
    main()
