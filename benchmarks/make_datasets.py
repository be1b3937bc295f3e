"""Build local Minari datasets following D4RL's recipe from the behaviour policies in ``shared/behavior``.

Datasets (ids in the local Minari store, ``$MINARI_DATASETS_PATH`` or ``~/.minari/datasets``):

==========================  =========================================  ==================================
name (``--datasets``)       Minari id                                  recipe
==========================  =========================================  ==================================
hopper-medium               d4rl-local/hopper/medium-v0                SAC medium policy, stochastic
hopper-medium-replay        d4rl-local/hopper/medium-replay-v0         SAC replay buffer (whole npz)
hopper-medium-expert        d4rl-local/hopper/medium-expert-v0         medium + expert concatenated
hopper-expert               d4rl-local/hopper/expert-v0                TQC expert policy, stochastic
walker2d-expert             d4rl-local/walker2d/expert-v0              TQC expert policy, stochastic
halfcheetah-expert          d4rl-local/halfcheetah/expert-v0           TQC expert policy, stochastic
==========================  =========================================  ==================================

Policy datasets record exactly ``--n-steps`` steps (episodes reset with seeds ``seed, seed + 1, ...``,
a trailing unfinished episode kept as truncated). medium-replay always holds the whole replay file
(``--n-steps`` does not apply). medium-expert builds medium and expert first when they are missing.
Existing datasets are kept (and reused) unless ``--overwrite``. Reference scores are D4RL's.

Example::

    python benchmarks/make_datasets.py --n-steps 200000 \
        --datasets hopper-medium hopper-medium-replay hopper-medium-expert hopper-expert
"""

from __future__ import annotations

import argparse
import time
import warnings
from pathlib import Path

import gymnasium as gym
import minari
import numpy as np
import torch

from sb3_drdt3.data import (
    D4RL_REF_SCORES,
    collect_dataset,
    concatenate_datasets,
    dataset_exists,
    load_trajectories,
    minari_root,
    replay_buffer_to_minari,
)

REPO_ROOT = Path(__file__).resolve().parents[1]
NAMESPACE = "d4rl-local"

ENV_IDS = {"hopper": "Hopper-v5", "walker2d": "Walker2d-v5", "halfcheetah": "HalfCheetah-v5"}

#: name -> (env, kind, behaviour file, algorithm)
DATASETS: dict[str, tuple[str, str, str | None, str | None]] = {
    "hopper-medium": ("hopper", "medium", "hopper-medium-sac.zip", "SAC"),
    "hopper-medium-replay": ("hopper", "medium-replay", "hopper-sac-replay.npz", "SAC"),
    "hopper-medium-expert": ("hopper", "medium-expert", None, None),
    "hopper-expert": ("hopper", "expert", "hopper-expert-tqc.zip", "TQC"),
    "walker2d-expert": ("walker2d", "expert", "walker2d-expert-tqc.zip", "TQC"),
    "halfcheetah-expert": ("halfcheetah", "expert", "halfcheetah-expert-tqc.zip", "TQC"),
}


def dataset_id(name: str) -> str:
    env_name, kind, _, _ = DATASETS[name]
    return f"{NAMESPACE}/{env_name}/{kind}-v0"


def load_policy(path: Path, algorithm: str, env: gym.Env):
    """Load an SB3/sb3-contrib model pickled with the old gym package (spaces passed in, see datasets.md)."""
    if algorithm == "SAC":
        from stable_baselines3 import SAC as algo
    elif algorithm == "TQC":
        from sb3_contrib import TQC as algo
    else:
        raise ValueError(f"Unknown algorithm {algorithm}")
    custom_objects = {
        "observation_space": env.observation_space,
        "action_space": env.action_space,
        "learning_rate": 0.0,
        "lr_schedule": lambda _: 0.0,
    }
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return algo.load(path, device="cpu", custom_objects=custom_objects)


def build(name: str, args: argparse.Namespace, built: set[str]) -> None:
    if name in built:
        return
    env_name, kind, filename, algorithm = DATASETS[name]
    target = dataset_id(name)
    ref_min, ref_max = D4RL_REF_SCORES[env_name]
    if dataset_exists(target) and not args.overwrite:
        print(f"{target}: exists, kept (--overwrite to rebuild)", flush=True)
        built.add(name)
        return
    start = time.perf_counter()
    env_id = ENV_IDS[env_name]
    if kind == "medium-expert":
        parts = [f"{env_name}-medium", f"{env_name}-expert"]
        for part in parts:
            build(part, args, built)
        concatenate_datasets(
            [dataset_id(p) for p in parts],
            target,
            description=f"D4RL-recipe {env_name} medium-expert: {dataset_id(parts[0])} + {dataset_id(parts[1])}.",
            overwrite=args.overwrite,
        )
    elif kind == "medium-replay":
        replay_buffer_to_minari(
            args.behavior_dir / filename,
            target,
            env_id,
            ref_min_score=ref_min,
            ref_max_score=ref_max,
            description=f"D4RL-recipe {env_name} medium-replay: the whole SAC replay buffer {filename}, split into "
            "episodes in insertion order.",
            overwrite=args.overwrite,
            algorithm_name=algorithm,
        )
    else:
        env = gym.make(env_id)
        model = load_policy(args.behavior_dir / filename, algorithm, env)
        model.set_random_seed(
            args.seed
        )  # reproducible stochastic actions (seeds numpy/torch/random globally)
        collect_dataset(
            env,
            model,
            target,
            args.n_steps,
            seed=args.seed,
            deterministic=False,
            ref_min_score=ref_min,
            ref_max_score=ref_max,
            description=f"D4RL-recipe {env_name} {kind}: {args.n_steps} steps of {filename} ({algorithm}), "
            f"stochastic actions, episodes reset with seeds {args.seed}, {args.seed}+1, ...",
            overwrite=args.overwrite,
            algorithm_name=algorithm,
            verbose=1,
        )
    buffer = load_trajectories(target)
    score = buffer.normalized_score(buffer.episode_returns)
    print(
        f"{target}: {buffer.n_steps} steps, {buffer.n_episodes} episodes, return mean {buffer.episode_returns.mean():.1f} "
        f"(max {buffer.episode_returns.max():.1f}), normalised {score.mean():.1f}, built in "
        f"{time.perf_counter() - start:.0f} s",
        flush=True,
    )
    built.add(name)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--n-steps", type=int, default=1_000_000, help="steps of each policy dataset")
    parser.add_argument(
        "--datasets", nargs="+", choices=list(DATASETS), default=list(DATASETS), help="datasets to build"
    )
    parser.add_argument(
        "--seed", type=int, default=0, help="seed of the first episode reset and of the policy"
    )
    parser.add_argument("--overwrite", action="store_true", help="rebuild datasets that already exist")
    parser.add_argument(
        "--behavior-dir",
        type=Path,
        default=REPO_ROOT / ".." / "shared" / "behavior",
        help="folder with the behaviour policies (default: ../shared/behavior relative to the repo root)",
    )
    parser.add_argument(
        "--torch-threads", type=int, default=1, help="torch CPU threads (1 is fastest for MLPs)"
    )
    args = parser.parse_args()
    args.behavior_dir = args.behavior_dir.resolve()
    if not args.behavior_dir.is_dir():
        parser.error(f"--behavior-dir {args.behavior_dir} does not exist")
    torch.set_num_threads(args.torch_threads)
    np.set_printoptions(precision=3)
    print(
        f"Minari store: {minari_root()} (minari {minari.__version__}); n_steps={args.n_steps}, seed={args.seed}"
    )
    built: set[str] = set()
    for name in args.datasets:
        build(name, args, built)


if __name__ == "__main__":
    main()
