"""The markdown report of ``scores.py``'s runs (``results/scores.md``): score tables per budget, the
paper side by side, and the sb3_drdt3 runs' action-error diagnostics."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from common import DATASETS, ENV_ID, HOPPER_REF

# Row order of the tables: BC, sb3_drdt3's algorithms and diagnostics (scores.VARIANTS), the d3rlpy peers.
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
DIAGNOSTICS = ("dt3_l2", "dt_l1", "drdt3_gpt", "drdt3_clip1", "drdt3_zeta1")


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


def write_table(runs: list[dict], md_path: Path) -> None:
    """Write the markdown report of ``runs`` (the records of ``scores.py``) to ``md_path``."""
    # (records of benchmarks/study.py share scores.json; study.py writes their tables)
    ok = [r for r in runs if "error" not in r and "study" not in r]
    datasets = [d for d in DATASETS if any(r["dataset"] == d for r in ok)]
    algos = [a for a in LABELS if any(r["algo"] == a for r in ok)]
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
        ours = sorted((r for r in sel if "diagnostics" in r),  # (sb3_drdt3's runs)
                      key=lambda r: (list(DATASETS).index(r["dataset"]), list(LABELS).index(r["algo"]), r["seed"]))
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
