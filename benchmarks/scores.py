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
import json
import os
import subprocess
import sys
import tempfile
import time
import traceback
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from multiprocessing import get_context
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parent
RESULTS = ROOT / "results"
PEER_PYTHON = ROOT / "peers" / ".venv-d3rlpy" / "bin" / "python"
DATASETS = {
    "hopper-medium": "d4rl-local/hopper/medium-v0",
    "hopper-medium-replay": "d4rl-local/hopper/medium-replay-v0",
    "hopper-medium-expert": "d4rl-local/hopper/medium-expert-v0",
    "hopper-expert": "d4rl-local/hopper/expert-v0",
}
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
DIAGNOSTICS = ("dt3_l2", "dt_l1", "drdt3_gpt", "drdt3_clip1", "drdt3_zeta1")
PEERS = ("d3rlpy_dt", "d3rlpy_td3bc", "d3rlpy_iql")
ALGOS = ("bc", *OURS, *PEERS)
# D4RL's hopper constants (reference.md); the local datasets store the same ref_min/ref_max scores.
HOPPER_REF = (-20.272305, 3234.3)
ENV_ID = "Hopper-v5"
LABELS = {
    "bc": "BC (MLP, ours)",
    "dt": "DT (sb3_drdt3)",
    "dt3": "DT3 (sb3_drdt3)",
    "drdt3": "DRDT3 (sb3_drdt3)",
    "drdt3_incontext": "DRDT3, in-context conditioning (paper's w/o-adaLN ablation)",
    "dt3_l2": "DT3 with DT's MSE loss (diagnostic)",
    "dt_l1": "DT with DT3's L1 loss (diagnostic)",
    "drdt3_gpt": "DRDT3 with GPT-2 blocks (diagnostic)",
    "drdt3_clip1": "DRDT3, grad clip 1.0 instead of 0.25 (diagnostic)",
    "drdt3_zeta1": "DRDT3, DT3-loss weight zeta 1.0 instead of 0.2 (diagnostic)",
    "d3rlpy_dt": "DT (d3rlpy 2.8.1)",
    "d3rlpy_td3bc": "TD3+BC (d3rlpy 2.8.1)",
    "d3rlpy_iql": "IQL (d3rlpy 2.8.1)",
}


# The paper's normalised scores on D4RL's v2 hopper data (Tables 1 and 3 of DRDT3.tex; DT3 and DRDT3
# are means ± std over three seeds at 100k steps x batch 2048, the others the papers they cite).
PAPER = {
    "bc": {"hopper-medium": "52.9", "hopper-medium-replay": "18.1", "hopper-medium-expert": "52.5"},
    "dt": {"hopper-medium": "67.6", "hopper-medium-replay": "82.7", "hopper-medium-expert": "107.6"},
    "dt3": {"hopper-medium": "73.0 ± 6.6", "hopper-medium-replay": "75.9 ± 4.4", "hopper-medium-expert": "109.9 ± 1.8"},
    "drdt3": {"hopper-medium": "92.7 ± 8.8", "hopper-medium-replay": "92.7 ± 2.1", "hopper-medium-expert": "112.5 ± 1.5"},
    "d3rlpy_dt": {"hopper-medium": "67.6", "hopper-medium-replay": "82.7", "hopper-medium-expert": "107.6"},
    "d3rlpy_td3bc": {"hopper-medium": "59.3", "hopper-medium-replay": "60.9", "hopper-medium-expert": "98.0"},
    "d3rlpy_iql": {"hopper-medium": "66.3", "hopper-medium-replay": "94.7", "hopper-medium-expert": "91.5"},
}


def normalise(returns) -> np.ndarray:
    low, high = HOPPER_REF
    return 100.0 * (np.asarray(returns, dtype=np.float64) - low) / (high - low)


def make_eval_env(n_envs: int, seed: int):
    import gymnasium as gym
    from stable_baselines3.common.vec_env import DummyVecEnv

    venv = DummyVecEnv([lambda: gym.make(ENV_ID) for _ in range(n_envs)])
    venv.seed(seed)  # env i resets with seed + i: episode i of every algorithm starts the same
    return venv


# ---------------------------------------------------------------------------------------- ours
def _window_diagnostics(model, n: int = 4096) -> dict:
    """Action errors (in [-1, 1] units) of coarse vs refined actions on dataset windows."""
    import torch as th

    buf = model._get_buffer()
    batch = buf.sample(n, model.context_len, rng=np.random.default_rng(12345))
    policy = model.policy
    policy.set_training_mode(False)
    with th.inference_mode():
        states = th.as_tensor(batch.states)
        actions = policy.scale_actions(th.as_tensor(batch.actions)).clamp(-1, 1)
        rtg, ts, mask = (th.as_tensor(x) for x in (batch.returns_to_go, batch.timesteps, batch.mask))
        coarse = policy.coarse_actions(states, actions, rtg, ts, mask)[:, -1]
        target = actions[:, -1]
        out = {"coarse_mse": float((coarse - target).square().mean())}
        if policy.refiner is not None:
            refined = policy.act(states, actions, rtg, ts, mask, deterministic=True)
            stoch = policy.act(states, actions, rtg, ts, mask, deterministic=False)
            out.update(
                refined_mse=float((refined - target).square().mean()),
                refined_stochastic_mse=float((stoch - target).square().mean()),
                refined_minus_coarse_abs=float((refined - coarse).abs().mean()),
                # Per action dim: least-squares slope of refined on coarse (1: follows it; 0: ignores it).
                refined_vs_coarse_slope=[
                    float(np.polyfit(coarse[:, j].numpy(), refined[:, j].numpy(), 1)[0]) for j in range(coarse.shape[1])
                ],
            )
    return out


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
    model._init_from_buffer(model._get_buffer())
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
        "diagnostics": _window_diagnostics(model),
    }
    if model.policy.refiner is not None:
        # The same trained model, acting with its coarse (DT3 head) actions: is the refiner helping?
        refiner, model.policy.refiner = model.policy.refiner, None
        try:
            coarse = evaluate(model, make_eval_env(n_envs, spec["eval_seed"]), spec["eval_episodes"],
                              target_returns=[spec["target_return"]])[0]
        finally:
            model.policy.refiner = refiner
        record["coarse_only_returns"] = coarse.returns.tolist()
        record["coarse_only_normalized_mean"] = float(normalise(coarse.returns).mean())
    return record


# ---------------------------------------------------------------------------------------- BC
def run_bc(spec: dict) -> dict:
    sys.path.insert(0, str(ROOT))
    from bc import run_bc as train_and_evaluate

    record = train_and_evaluate(spec, DATASETS[spec["dataset"]], make_eval_env)
    record.pop("curve")  # one evaluation, at the end: the record's returns
    return record


# ---------------------------------------------------------------------------------------- peers
def run_peer(spec: dict) -> dict:
    sys.path.insert(0, str(ROOT / "peers"))
    from export import export

    if not PEER_PYTHON.exists():
        raise RuntimeError(f"{PEER_PYTHON} missing: see benchmarks/README.md to create d3rlpy's venv")
    npz = export(DATASETS[spec["dataset"]])
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "out.json"
        cmd = [
            str(PEER_PYTHON), str(ROOT / "peers" / "d3rlpy_dt.py"), "--mode", "score",
            "--algo", spec["algo"].removeprefix("d3rlpy_"), "--npz", str(npz), "--out", str(out),
            "--steps", str(spec["steps"]), "--batch-size", str(spec["batch_size"]),
            "--seed", str(spec["seed"]), "--eval-episodes", str(spec["eval_episodes"]),
            "--eval-seed", str(spec["eval_seed"]), "--target-return", str(spec["target_return"]),
            "--context-len", str(spec["context_len"]), "--learning-rate", str(spec["learning_rate"]),
            "--warmup-steps", str(spec["warmup_steps"]), "--threads", str(spec["threads"]),
        ]
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp)  # d3rlpy_logs/ lands in tmp
        if proc.returncode != 0:
            raise RuntimeError(f"d3rlpy peer failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
        record = json.loads(out.read_text())
    record["normalization"] = "D4RL constants for hopper"
    return record


# ---------------------------------------------------------------------------------------- driver
def _commit() -> str:
    """The sb3_drdt3 commit the run used ("+dirty" when the working tree had changes)."""
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=ROOT, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "../sb3_drdt3"], capture_output=True,
                               text=True, cwd=ROOT).stdout.strip()
        return head + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def run_one(spec: dict) -> dict:
    started = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    commit = _commit()  # at the start: the code this process imports now
    load_before = os.getloadavg()
    t0 = time.perf_counter()
    try:
        if spec["algo"] in OURS:
            body = run_ours(spec)
        elif spec["algo"] == "bc":
            body = run_bc(spec)
        else:
            body = run_peer(spec)
    except Exception:  # a failed run is recorded, not lost
        return {**spec, "started_at": started, "error": traceback.format_exc()[-4000:]}
    wall_s = time.perf_counter() - t0
    norm = normalise(body["returns"])
    return {
        **spec,
        "budget": {"steps": spec["steps"], "batch_size": spec["batch_size"]},
        "commit": commit,
        "started_at": started,
        "wall_s": wall_s,
        "loadavg_before": load_before,
        "loadavg_after": os.getloadavg(),
        "mean_return": float(np.mean(body["returns"])),
        "std_return": float(np.std(body["returns"])),
        "normalized_mean": float(norm.mean()),
        "normalized_std": float(norm.std()),
        **body,
    }


def load_runs(path: Path) -> list[dict]:
    return json.loads(path.read_text())["runs"] if path.exists() else []


def save_runs(path: Path, runs: list[dict]) -> None:
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps({"runs": runs}, indent=1))
    tmp.replace(path)


def key(run: dict) -> tuple:
    return (run["algo"], run["dataset"], run["seed"], run["steps"], run["batch_size"], run["target_return"])


def write_table(runs: list[dict], md_path: Path) -> None:
    # (records of benchmarks/study.py share scores.json; study.py writes their tables)
    ok = [r for r in runs if "error" not in r and "study" not in r]
    datasets = [d for d in DATASETS if any(r["dataset"] == d for r in ok)]
    algos = [a for a in ALGOS if any(r["algo"] == a for r in ok)]
    budgets = sorted({(r["steps"], r["batch_size"], r["eval_episodes"], r["target_return"]) for r in ok})
    lines = ["# Normalised scores on local D4RL-recipe Hopper datasets", ""]
    for steps, batch, episodes, target in budgets:
        sel = [r for r in ok if (r["steps"], r["batch_size"], r["eval_episodes"], r["target_return"])
               == (steps, batch, episodes, target)]
        seeds = sorted({r["seed"] for r in sel})
        lines += [
            f"Budget: **{steps} gradient steps at batch {batch}** for every algorithm; seeds {seeds}; "
            f"{episodes} evaluation episodes on {ENV_ID} (same reset seeds for all); return-conditioned "
            f"methods start at target return {target:g}. D4RL normalisation 100 (R - {HOPPER_REF[0]}) / "
            f"({HOPPER_REF[1]} - {HOPPER_REF[0]}). Cell: mean ± std of the normalised return over the "
            f"episodes of one seed, or, where the cell says `n seeds`, over the seeds' means; in brackets the "
            "mean raw return and the training wall time per run.",
        ]
        cell_means: dict[tuple[str, str], float] = {}
        main = [a for a in algos if a not in DIAGNOSTICS]
        diag = [a for a in algos if a in DIAGNOSTICS]
        for title, group in (("", main), ("Diagnostics: DT / DT3 / DRDT3 with one ingredient swapped (same budget):", diag)):
            if not group:
                continue
            ds_here = [d for d in datasets if any(r["algo"] in group and r["dataset"] == d for r in sel)]
            lines += ["", *([title, ""] if title else []),
                      "| algorithm | " + " | ".join(ds_here) + " |", "|---|" + "---|" * len(ds_here)]
            for algo in group:
                cells = []
                for ds in ds_here:
                    rs = [r for r in sel if r["algo"] == algo and r["dataset"] == ds]
                    if not rs:
                        cells.append("—")
                        continue
                    if len(rs) == 1:
                        m, s = rs[0]["normalized_mean"], rs[0]["normalized_std"]
                    else:
                        per_seed = [r["normalized_mean"] for r in rs]
                        m, s = float(np.mean(per_seed)), float(np.std(per_seed))
                    raw = float(np.mean([r["mean_return"] for r in rs]))
                    train = float(np.mean([r["train_s"] for r in rs]))
                    cell_means[(algo, ds)] = m
                    n_seeds = f", {len(rs)} seeds" if len(rs) > 1 else ""
                    cells.append(f"{m:.1f} ± {s:.1f} ({raw:.0f}; {train / 60:.1f} min{n_seeds})")
                lines.append(f"| {LABELS[algo]} | " + " | ".join(cells) + " |")
        side = [a for a in main if a in PAPER]
        if side:
            lines += ["", "Side by side with the paper (its Tables 1 and 3: D4RL v2 data, 100k steps at batch 2048, "
                      "3 seeds for DT3/DRDT3; for d3rlpy's runs the paper's number for the same method). "
                      "Ours: the mean above, at this budget, on the local D4RL-recipe datasets (not D4RL's files).", "",
                      "| algorithm | " + " | ".join(f"{ds}: ours | paper" for ds in datasets) + " |",
                      "|---|" + "---|---|" * len(datasets)]
            for algo in side:
                cells = [f"{cell_means[(algo, ds)]:.1f}" if (algo, ds) in cell_means else "—" for ds in datasets]
                lines.append(f"| {LABELS[algo]} | " + " | ".join(
                    f"{c} | {PAPER[algo].get(ds, '—')}" for c, ds in zip(cells, datasets)) + " |")
        lines.append("")
        for ds in datasets:
            if ("drdt3", ds) in cell_means and ("dt", ds) in cell_means:
                d, t = cell_means[("drdt3", ds)], cell_means[("dt", ds)]
                verdict = "beats" if d > t else "does NOT beat"
                lines.append(f"- {ds}: DRDT3 {verdict} DT ({d:.1f} vs {t:.1f}).")
        ours = sorted((r for r in sel if r["algo"] in OURS and "diagnostics" in r),
                      key=lambda r: (list(DATASETS).index(r["dataset"]), list(OURS).index(r["algo"]), r["seed"]))
        if ours:
            lines += ["", "Action error of every sb3_drdt3 run on 4096 dataset windows (MSE against the dataset's "
                      "actions, in [-1, 1] units; coarse = the sequence model's head, refined = after the "
                      "diffusion refiner, deterministic), next to its score and, for refiner runs, the score of the "
                      "same trained model acting with its coarse actions (refiner bypassed):", "",
                      "| algorithm | dataset | seed | score | coarse only | coarse MSE | refined MSE | mean abs(refined - coarse) |",
                      "|---|---|---|---|---|---|---|---|"]
            for r in ours:
                dg = r["diagnostics"]
                refined = "refined_mse" in dg
                lines.append(
                    f"| {LABELS[r['algo']]} | {r['dataset']} | {r['seed']} | {r['normalized_mean']:.1f} | "
                    + (f"{r['coarse_only_normalized_mean']:.1f}" if "coarse_only_normalized_mean" in r else "—")
                    + f" | {dg['coarse_mse']:.4f} | " + (f"{dg['refined_mse']:.4f}" if refined else "—") + " | "
                    + (f"{dg['refined_minus_coarse_abs']:.4f}" if refined else "—") + " |"
                )
        lines.append("")
    failed = [r for r in runs if "error" in r]
    if failed:
        lines += ["Failed runs: " + ", ".join(f"{r['algo']}/{r['dataset']}/seed {r['seed']}" for r in failed), ""]
    lines.append("Generated by `benchmarks/scores.py` from `scores.json` (every run with its losses, wall time and load).")
    md_path.write_text("\n".join(lines) + "\n")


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
    print(f"{len(specs)} runs to do, {args.jobs} at a time", flush=True)
    with ProcessPoolExecutor(max_workers=args.jobs, mp_context=get_context("spawn")) as pool:
        pending = {pool.submit(run_one, s) for s in specs}
        while pending:
            finished, pending = wait(pending, return_when=FIRST_COMPLETED)
            for fut in finished:
                rec = fut.result()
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
