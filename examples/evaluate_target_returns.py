"""Sweep the target return and plot the return achieved against the return asked for.

The classic Decision Transformer diagnostic: a return-conditioned policy should follow the target
inside the range of returns seen in the data and saturate beyond it.

    python examples/evaluate_target_returns.py --model quickstart_output/drdt3_model.zip
    python examples/evaluate_target_returns.py            # trains a small model on the quickstart data first
"""

from __future__ import annotations

import argparse

import numpy as np

from sb3_drdt3 import DRDT3, DT, DT3
from sb3_drdt3.evaluation import evaluate
from sb3_drdt3.serialization import read_model_zip


def main(argv: list[str] | None = None) -> list:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", help="a saved DRDT3/DT3/DT zip (default: train one on the quickstart data)")
    parser.add_argument("--env", default="InvertedPendulum-v5")
    parser.add_argument("--targets", type=float, nargs="+", help="target returns (default: spread over the data)")
    parser.add_argument("--steps", type=int, default=1000, help="gradient steps when training a model")
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--full", action="store_true", help="train 5000 steps, 10 episodes per target")
    parser.add_argument("--plot", default="target_returns.png")
    args = parser.parse_args(argv)
    if args.full:
        args.steps, args.episodes = 5000, 10

    if args.model:
        # (the class that saved it: the zip records it; DRDT3.load would read a DT file too, with a warning)
        saved = read_model_zip(args.model)[1].get("_saved_by")
        model = {"DT": DT, "DT3": DT3}.get(saved if isinstance(saved, str) else "", DRDT3).load(args.model)
        low, high = 0.0, 1000.0
    else:
        from sb3_drdt3.data import load_trajectories
        from sb3_drdt3.quickstart import EXAMPLES_DATASET, build_quickstart_dataset

        build_quickstart_dataset(EXAMPLES_DATASET, episodes_per_level=5)
        buffer = load_trajectories(EXAMPLES_DATASET)
        low, high = float(buffer.episode_returns.min()), float(buffer.episode_returns.max())
        model = DRDT3(
            "MlpSeqPolicy", args.env, dataset=buffer, batch_size=128, return_scale=100.0, seed=0,
            warmup_steps=args.steps // 10, learning_rate=1e-3, policy_kwargs=dict(embed_dim=64),
        )
        model.learn(args.steps, progress_bar=True)
    targets = args.targets or list(np.linspace(low, high, 5))
    results = evaluate(model, args.env, n_episodes=args.episodes, target_returns=targets)
    for result in results:
        print(result)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 4))
    asked = [r.target_return for r in results]
    ax.errorbar(asked, [r.mean_return for r in results], yerr=[r.std_return for r in results], marker="o")
    ax.plot(asked, asked, "k--", alpha=0.4, label="achieved = asked")
    ax.set_xlabel("target return")
    ax.set_ylabel("achieved return")
    ax.legend()
    fig.tight_layout()
    fig.savefig(args.plot, dpi=100)
    print(f"plot: {args.plot}")
    return results


if __name__ == "__main__":
    main()
