"""DT vs DT3 vs DRDT3 (and optional ablations) on one dataset, same budget, same seed.

    python examples/ablations.py                          # quickstart InvertedPendulum data, small budget
    python examples/ablations.py --dataset d4rl-local/hopper/medium-v0 --env Hopper-v5 --full
"""

from __future__ import annotations

import argparse

from sb3_drdt3 import DRDT3, DT, DT3
from sb3_drdt3.evaluation import evaluate

VARIANTS = {
    "DT": (DT, {}),
    "DT3": (DT3, {}),
    "DRDT3": (DRDT3, {}),
    "DRDT3 w/o gated MLP": (DRDT3, dict(policy_kwargs=dict(refiner_kwargs=dict(mlp="plain")))),
    "DRDT3 w/o adaLN": (DRDT3, dict(policy_kwargs=dict(refiner_kwargs=dict(conditioning="in_context")))),
    "DRDT3 w/o L_dt3": (DRDT3, dict(dt3_loss=None)),
    "DRDT3 L2 L_dt3": (DRDT3, dict(dt3_loss="l2")),
    "DRDT3 Attention-Mamba": (DRDT3, dict(policy_kwargs=dict(sequence_model="attention_mamba"))),
}


def main(argv: list[str] | None = None) -> dict[str, float]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dataset", help="Minari id (default: build the quickstart InvertedPendulum dataset)")
    parser.add_argument("--env", default="InvertedPendulum-v5")
    parser.add_argument("--steps", type=int, default=500)
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--variants", nargs="+", default=["DT", "DT3", "DRDT3"], choices=list(VARIANTS))
    parser.add_argument("--full", action="store_true", help="10k steps at batch 2048, 10 episodes, all variants")
    args = parser.parse_args(argv)
    batch, embed = 128, 64
    if args.full:
        args.steps, args.episodes, args.variants, batch, embed = 10_000, 10, list(VARIANTS), 2048, 128
    common = dict(batch_size=batch, seed=0, warmup_steps=max(1, args.steps // 10))
    if args.dataset is None:
        from sb3_drdt3.quickstart import EXAMPLES_DATASET, build_quickstart_dataset

        build_quickstart_dataset(EXAMPLES_DATASET, episodes_per_level=5)
        args.dataset = EXAMPLES_DATASET
        common.update(return_scale=100.0, learning_rate=1e-3)

    scores = {}
    for name in args.variants:
        cls, kwargs = VARIANTS[name]
        kwargs = {**common, **kwargs}
        kwargs["policy_kwargs"] = {"embed_dim": embed, **kwargs.get("policy_kwargs", {})}
        model = cls("MlpSeqPolicy", args.env, dataset=args.dataset, **kwargs)
        model.learn(args.steps)
        result = evaluate(model, args.env, n_episodes=args.episodes)
        scores[name] = result.mean_return
        print(f"{name:24} {result}")
    return scores


if __name__ == "__main__":
    main()
