"""How much the return-to-go tells about the action, beyond the state, in each benchmark dataset.

A return-conditioned policy (DT, DT3, DRDT3) can only follow the return it is asked for if, in the
data, actions taken in the same state differ with the return that followed. This measures that
directly on the data, with no model trained: the held-out R^2 of a least-squares fit of the action
([-1, 1] units) on quadratic features (all pairwise products) of

- the normalised state;
- the state and the timestep;
- the state, the timestep and the return-to-go (divided by 1000, as the models see it).

An 80/20 split of the steps (seed 0). The gain of the third row over the second is what return
conditioning has to work with (a quadratic probe: a lower bound on what a network could extract, but
the same probe for every dataset). Also printed: the correlation of an episode's return with its
length (Hopper pays about 1 per step alive: return is mostly survival time), and how the episodes'
D4RL-normalised returns are spread (mean, percentiles, the share that reach ``FULL_SCORE``): the
score a policy gets by cloning the typical episode is the median, not the mean.

    python benchmarks/rtg_information.py   # writes results/rtg_information.md (seconds)
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT))

from common import DATASETS  # noqa: E402


def quadratic(*cols: np.ndarray) -> np.ndarray:
    """[1, z, z_i z_j (i <= j)] of the concatenated columns, (n, 1 + d + d(d+1)/2)."""
    z = np.concatenate(cols, axis=1)
    i, j = np.triu_indices(z.shape[1])
    return np.concatenate([np.ones((len(z), 1)), z, z[:, i] * z[:, j]], axis=1)


def held_out_r2(features: np.ndarray, targets: np.ndarray, train: np.ndarray, test: np.ndarray) -> float:
    """1 - residual variance / variance of the held-out targets (summed over action dimensions)."""
    w, *_ = np.linalg.lstsq(features[train], targets[train], rcond=None)
    residual = targets[test] - features[test] @ w
    return float(1.0 - residual.var(axis=0).sum() / targets[test].var(axis=0).sum())


FULL_SCORE = 90.0  # a D4RL-normalised Hopper return this high means the hopper did not fall


def return_spread(scores: np.ndarray) -> dict[str, float]:
    """Mean, 10th / 50th / 90th percentile, best, and share >= ``FULL_SCORE`` of episodes' normalised returns."""
    p10, p50, p90 = np.percentile(scores, [10, 50, 90])
    return {"mean": float(scores.mean()), "p10": float(p10), "median": float(p50), "p90": float(p90),
            "best": float(scores.max()), "full": float((scores >= FULL_SCORE).mean())}


def main() -> None:
    from sb3_drdt3.data import load_trajectories

    rows, spreads = [], []
    for name in ("hopper-medium", "hopper-medium-replay", "hopper-medium-expert"):
        buf = load_trajectories(DATASETS[name])
        states = (buf.observations - buf.obs_mean) / buf.obs_std
        actions = np.clip(buf.actions, -1.0, 1.0)  # (Hopper's action box is [-1, 1])
        rtg, t = buf.returns_to_go[:, None] / 1000.0, buf.timesteps[:, None] / 1000.0
        order = np.random.default_rng(0).permutation(len(actions))
        train, test = order[: int(0.8 * len(order))], order[int(0.8 * len(order)):]
        r2 = [held_out_r2(quadratic(*cols), actions, train, test) for cols in ((states,), (states, t), (states, t, rtg))]
        corr = float(np.corrcoef(buf.episode_returns, buf.episode_lengths)[0, 1])
        rows.append((name, buf.n_steps, *r2, corr))
        spreads.append((name, buf.n_episodes, return_spread(buf.normalized_score(buf.episode_returns))))
        print(f"{name}: R^2 state {r2[0]:.3f}, + timestep {r2[1]:.3f}, + return-to-go {r2[2]:.3f}; "
              f"corr(return, length) {corr:.2f}", flush=True)
    lines = ["# What the return-to-go tells about the action (`benchmarks/rtg_information.py`)", "",
             "Held-out R^2 of a quadratic least-squares fit of the action on the inputs (80/20 split of the "
             "steps, seed 0); 'RTG adds' is what return conditioning has to work with.", "",
             "| dataset | steps | state | state + timestep | state + timestep + RTG | RTG adds | corr(return, length) |",
             "|---|---|---|---|---|---|---|"]
    lines += [f"| {n} | {steps} | {a:.3f} | {b:.3f} | {c:.3f} | {c - b:+.3f} | {corr:.2f} |"
              for n, steps, a, b, c, corr in rows]
    lines += ["", f"The episodes' D4RL-normalised returns (what cloning the typical episode scores is the median; "
              f"'full': the share of episodes scoring >= {FULL_SCORE:.0f}, i.e. not falling):", "",
              "| dataset | episodes | mean | 10th pct | median | 90th pct | best | full |", "|---|---|---|---|---|---|---|---|"]
    lines += [f"| {n} | {eps} | {r['mean']:.1f} | {r['p10']:.1f} | {r['median']:.1f} | {r['p90']:.1f} | {r['best']:.1f} "
              f"| {100 * r['full']:.0f} % |" for n, eps, r in spreads]
    (ROOT / "results" / "rtg_information.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
