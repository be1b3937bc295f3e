"""Normalised scores of DT, DT3, DRDT3, behaviour cloning and d3rlpy peers on local D4RL-recipe Hopper data.

Every run trains one algorithm on one dataset with one seed for the SAME budget (``--steps`` gradient
steps at ``--batch-size``), then evaluates ``--eval-episodes`` episodes on Hopper-v5 (episode ``i``
reset with seed ``--eval-seed + i`` for every algorithm; return-conditioned methods start from
``--target-return``). Each finished run is appended to ``--out`` (JSON) at once, so partial
results survive, and the markdown table next to it (``.md``) is rewritten.

Algorithms (``--algos``):

- ``drdt3_incontext``: DRDT3 with ``refiner_kwargs=dict(conditioning="in_context")`` (the paper's
  "w/o adaLN" noise-approximator ablation: the coarse action is concatenated to the noisy action);
- ``dt``, ``dt3``, ``drdt3``: sb3_drdt3's presets (embed 128, 1 layer, 1 head, K=6, dropout 0.1,
  AdamW lr ``--learning-rate``, linear warm-up ``--warmup-steps``, return scale 1000);
- ``dt3_l2``, ``dt_l1``, ``drdt3_gpt``, ``drdt3_clip1``, ``drdt3_zeta1`` (diagnostics): one ingredient
  swapped between DT and DT3/DRDT3 (the action loss, the sequence block, the grad-norm clip, the
  DT3-loss weight); see ``VARIANTS``;
- ``bc``: behaviour cloning written here: MLP 11-256-256-3 (ReLU, tanh output), states normalised
  with the dataset's mean/std, MSE on actions, Adam at ``--learning-rate``, uniform transitions;
- ``d3rlpy_dt``, ``d3rlpy_td3bc``, ``d3rlpy_iql``: d3rlpy 2.8.1 run from its own venv
  (``benchmarks/peers/.venv-d3rlpy``) through ``benchmarks/peers/d3rlpy_dt.py`` on the same data
  exported as npz. d3rlpy's DT gets our width/depth/context/lr/warm-up; TD3+BC and IQL d3rlpy's
  defaults (with its D4RL scalers).

For DRDT3 the run also records diagnostics: action error of the coarse (DT3 head) and refined
(diffusion) actions against dataset actions on held-out-sampled windows, the loss curves, and the
return of the same trained model evaluated with its coarse actions only (refiner bypassed).

Usage (what benchmarks/README.md ran)::

    OMP_NUM_THREADS=1 nohup python benchmarks/scores.py --jobs 2 > benchmarks/results/scores.log 2>&1 &
    python benchmarks/scores.py --table-only   # rebuild scores.md from scores.json
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))

# (normalise, load_runs, save_runs, write_table, LABELS and PAPER are importable from here too, as before the split)
from common import (  # noqa: E402
    DATASETS,
    ENV_ID,
    RESULTS,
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
from report import LABELS, PAPER, write_table  # noqa: E402

__all__ = ["ALGOS", "DATASETS", "LABELS", "PAPER", "VARIANTS", "key", "load_runs", "normalise", "run_one", "save_runs",
           "write_table"]

# sb3_drdt3 runs: algorithm class name, extra algorithm kwargs, extra policy kwargs. The last four are
# diagnostics for "why does DRDT3 not beat DT here": they swap one ingredient between DT and DT3.
VARIANTS = {
    "dt": ("DT", {}, {}),
    "dt3": ("DT3", {}, {}),
    "drdt3": ("DRDT3", {}, {}),
    "drdt3_incontext": ("DRDT3", {}, {"refiner_kwargs": {"conditioning": "in_context"}}),
    "dt3_l2": ("DT3", {"dt3_loss": "l2"}, {}),
    "dt_l1": ("DT", {"dt3_loss": "l1"}, {}),
    "drdt3_gpt": ("DRDT3", {}, {"sequence_model": "gpt"}),
    "drdt3_clip1": ("DRDT3", {"max_grad_norm": 1.0}, {}),
    "drdt3_zeta1": ("DRDT3", {"dt3_loss_coef": 1.0}, {}),
}
OURS = tuple(VARIANTS)
PEERS = ("d3rlpy_dt", "d3rlpy_td3bc", "d3rlpy_iql")
ALGOS = ("bc", *OURS, *PEERS)


# ---------------------------------------------------------------------------------------- ours
def run_ours(spec: dict) -> dict:
    import gymnasium as gym
    import torch as th
    from stable_baselines3.common.callbacks import BaseCallback

    import sb3_drdt3
    from sb3_drdt3.evaluation import evaluate

    th.set_num_threads(spec["threads"])
    cls_name, algo_kwargs, extra_policy_kwargs = VARIANTS[spec["algo"]]
    cls = getattr(sb3_drdt3, cls_name)
    policy_kwargs = dict(embed_dim=128, n_layers=1, n_heads=1, dropout=0.1, **extra_policy_kwargs)
    every = max(1, spec["steps"] // 20)

    class LossRecorder(BaseCallback):
        def __init__(self):
            super().__init__()
            self.curve = []

        def _on_step(self) -> bool:
            step = self.model.num_timesteps
            if step % every == 0 or step == 1:
                self.curve.append({"step": step, **{k: float(v) for k, v in self.locals["losses"].items()}})
            return True

    t0 = time.perf_counter()
    model = cls(
        "MlpSeqPolicy",
        gym.make(ENV_ID),
        dataset=DATASETS[spec["dataset"]],
        batch_size=spec["batch_size"],
        context_len=spec["context_len"],
        learning_rate=spec["learning_rate"],
        warmup_steps=spec["warmup_steps"],
        seed=spec["seed"],
        target_return=spec["target_return"],
        return_scale=1000.0,
        device="cpu",
        policy_kwargs=policy_kwargs,
        **algo_kwargs,
    )
    model.setup_dataset()
    load_s = time.perf_counter() - t0
    recorder = LossRecorder()
    t0 = time.perf_counter()
    model.learn(spec["steps"], callback=recorder, log_interval=0)
    train_s = time.perf_counter() - t0

    n_envs = min(spec["eval_episodes"], 10)
    t0 = time.perf_counter()
    result = evaluate(model, make_eval_env(n_envs, spec["eval_seed"]), spec["eval_episodes"],
                      target_returns=[spec["target_return"]])[0]
    eval_s = time.perf_counter() - t0
    record = {
        "returns": result.returns.tolist(),
        "lengths": result.lengths.tolist(),
        "normalization": result.normalization,
        "load_s": load_s,
        "train_s": train_s,
        "eval_s": eval_s,
        "n_params": sum(p.numel() for p in model.policy.parameters()),
        "losses": recorder.curve,
        "diagnostics": window_diagnostics(model),
    }
    if model.policy.refiner is not None:
        # The same trained model, acting with its coarse (DT3 head) actions: is the refiner helping?
        with refiner_bypassed(model):
            coarse = evaluate(model, make_eval_env(n_envs, spec["eval_seed"]), spec["eval_episodes"],
                              target_returns=[spec["target_return"]])[0]
        record["coarse_only_returns"] = coarse.returns.tolist()
        record["coarse_only_normalized_mean"] = float(normalise(coarse.returns).mean())
    return record


# ---------------------------------------------------------------------------------------- BC
def run_bc(spec: dict) -> dict:
    from bc import run_bc as train_and_evaluate

    record = train_and_evaluate(spec, DATASETS[spec["dataset"]], make_eval_env)
    record.pop("curve")  # one evaluation, at the end: the record's returns
    return record


# ---------------------------------------------------------------------------------------- driver
def run_one(spec: dict) -> dict:
    run = run_ours if spec["algo"] in OURS else run_bc if spec["algo"] == "bc" else run_d3rlpy
    body, record = recorded_run(spec, run)
    if body is None:
        return record
    norm = normalise(body["returns"])
    return {
        **record,
        "mean_return": float(np.mean(body["returns"])),
        "std_return": float(np.std(body["returns"])),
        "normalized_mean": float(norm.mean()),
        "normalized_std": float(norm.std()),
        **body,
    }


def key(run: dict) -> tuple:
    return (run["algo"], run["dataset"], run["seed"], run["steps"], run["batch_size"], run["target_return"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--datasets", nargs="+", default=["hopper-medium", "hopper-medium-replay", "hopper-medium-expert"],
                        choices=list(DATASETS))
    parser.add_argument("--algos", nargs="+", default=["drdt3", "dt", "dt3", "bc", "d3rlpy_dt"], choices=list(ALGOS))
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--eval-seed", type=int, default=10_000)
    parser.add_argument("--target-return", type=float, default=3600.0)
    parser.add_argument("--learning-rate", type=float, default=3e-4)
    parser.add_argument("--warmup-steps", type=int, default=None, help="default: 10%% of --steps")
    parser.add_argument("--context-len", type=int, default=6)
    parser.add_argument("--threads", type=int, default=1, help="torch threads per run")
    parser.add_argument("--jobs", type=int, default=1, help="runs at once (separate processes)")
    parser.add_argument("--out", type=Path, default=RESULTS / "scores.json")
    parser.add_argument("--rerun", action="store_true", help="rerun runs already in --out")
    parser.add_argument("--table-only", action="store_true", help="only rebuild the markdown table")
    args = parser.parse_args()

    md_path = args.out.with_suffix(".md")
    runs = load_runs(args.out)
    if args.table_only:
        write_table(runs, md_path)
        return
    warmup = args.warmup_steps if args.warmup_steps is not None else max(1, args.steps // 10)
    specs = [
        dict(algo=algo, dataset=ds, seed=seed, steps=args.steps, batch_size=args.batch_size,
             eval_episodes=args.eval_episodes, eval_seed=args.eval_seed, target_return=args.target_return,
             learning_rate=args.learning_rate, warmup_steps=warmup, context_len=args.context_len,
             threads=args.threads)
        for seed in args.seeds for ds in args.datasets for algo in args.algos
    ]
    done = {key(r) for r in runs if "error" not in r}
    if not args.rerun:
        specs = [s for s in specs if key(s) not in done]
    for rec in finished_runs(run_one, specs, args.jobs):
        runs = [r for r in load_runs(args.out) if key(r) != key(rec)] + [rec]
        save_runs(args.out, runs)
        write_table(runs, md_path)
        if "error" in rec:
            print(f"FAILED {rec['algo']} {rec['dataset']} seed {rec['seed']}:\n{rec['error']}", flush=True)
        else:
            print(f"{time.strftime('%H:%M:%S')} {rec['algo']:>13} {rec['dataset']:<22} seed {rec['seed']}: "
                  f"norm {rec['normalized_mean']:6.1f} ± {rec['normalized_std']:5.1f} "
                  f"(train {rec['train_s']:.0f}s, eval {rec['eval_s']:.0f}s)", flush=True)


if __name__ == "__main__":
    main()
