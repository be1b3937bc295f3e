"""Evaluating return-conditioned policies: raw and normalised scores, optionally per target return."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.type_aliases import GymEnv
from stable_baselines3.common.vec_env import (
    VecEnv,
    VecMonitor,
    VecNormalize,
    is_vecenv_wrapped,
)

from sb3_drdt3.data.d4rl import D4RL_REF_SCORES, d4rl_normalized_score
from sb3_drdt3.wrappers import inner_reward_feedback

__all__ = ["D4RL_REF_SCORES", "EvaluationResult", "evaluate", "reference_scores"]


@dataclass
class EvaluationResult:
    """Scores of ``n_episodes`` episodes at one target return.

    ``normalized_*`` are ``100 * (R - ref_min) / (ref_max - ref_min)`` (D4RL's convention) or
    ``None`` when no reference scores are known; ``normalization`` says which were used.
    """

    target_return: float
    returns: np.ndarray  # (n_episodes,)
    lengths: np.ndarray  # (n_episodes,)
    mean_return: float
    std_return: float
    normalized_mean: float | None
    normalized_std: float | None
    normalization: str

    def __str__(self) -> str:
        text = f"target {self.target_return:.1f}: return {self.mean_return:.1f} +- {self.std_return:.1f}"
        if self.normalized_mean is not None:
            text += f", normalised {self.normalized_mean:.1f} +- {self.normalized_std:.1f} ({self.normalization})"
        return text


def reference_scores(model, env=None) -> tuple[float | None, float | None, str]:
    """``(ref_min, ref_max, source)``: the dataset's reference scores when it had them, else D4RL's
    constants for the D4RL env families (hopper, halfcheetah, walker2d, ant), else ``(None, None, ...)``.

    ``env``: a gym env, VecEnv or env id (``None``: the model's env) whose id names the family."""
    ref_min, ref_max = getattr(model, "ref_min_score", None), getattr(model, "ref_max_score", None)
    if ref_min is not None and ref_max is not None:
        return float(ref_min), float(ref_max), "dataset reference scores"
    env = env if env is not None else model.get_env()
    if isinstance(env, str):
        import gymnasium as gym

        spec = gym.spec(env)
    elif isinstance(env, VecEnv):
        spec = env.get_attr("spec", indices=[0])[0]
    else:
        spec = getattr(env, "spec", None)
    env_id = (getattr(spec, "id", "") or "").lower()
    family = env_id.split("-")[0]
    if family in D4RL_REF_SCORES:
        low, high = D4RL_REF_SCORES[family]
        return low, high, f"D4RL constants for {family}"
    return None, None, "no reference scores"


def evaluate(
    model,
    env: GymEnv | None = None,
    n_episodes: int = 10,
    target_returns: Sequence[float] | None = None,
    deterministic: bool = True,
) -> EvaluationResult | list[EvaluationResult]:
    """Evaluate a DRDT3/DT3/DT model with SB3's ``evaluate_policy``.

    :param model: the trained model.
    :param env: gym env, VecEnv or env id (``None``: the model's env). It is wrapped with the reward
        feedback the policy needs.
    :param n_episodes: episodes per target return.
    :param target_returns: returns-to-go to start from; ``None``: the model's own target. The
        model's target is restored afterwards.
    :param deterministic: the diffusion sampler's mean path (reproducible) or stochastic samples.
    :return: one :class:`EvaluationResult`, or a list of them (one per target) when
        ``target_returns`` is given.
    """
    venv = model.wrap_env(env) if env is not None else model.get_env()
    if venv is None:
        raise ValueError("The model has no env: pass env= to evaluate().")
    ref_min, ref_max, source = reference_scores(model, venv)
    own_target = model.target_return
    if target_returns is None and own_target is None:
        raise ValueError(
            "The model has no target return yet (it is set from the dataset by the paper's rule on the first learn "
            "or setup_dataset): call model.setup_dataset(), set model.target_return, or pass target_returns=[...]."
        )
    targets = [own_target] if target_returns is None else list(target_returns)
    results = []
    with model._target_return_kept():  # (the model's target, and whether the paper's rule holds, as they were)
        for target in targets:
            model.set_target_return(float(target))
            returns, lengths = _evaluate_raw(model, venv, n_episodes, deterministic)
            norm = None if ref_min is None else d4rl_normalized_score(returns, ref_min, ref_max)
            results.append(
                EvaluationResult(
                    target_return=float(target),
                    returns=returns,
                    lengths=lengths,
                    mean_return=float(returns.mean()),
                    std_return=float(returns.std()),
                    normalized_mean=None if norm is None else float(norm.mean()),
                    normalized_std=None if norm is None else float(norm.std()),
                    normalization=source,
                )
            )
    return results[0] if target_returns is None else results


def _records_the_envs_own_returns(venv: VecEnv) -> bool:
    """Whether SB3's ``evaluate_policy`` reports ``venv``'s own episode returns: it reads a ``Monitor``'s or a
    ``VecMonitor``'s records when the chain has one (SB3's test), which are the env's own rewards for a
    ``Monitor`` (inside the vectorised env) and for a ``VecMonitor`` with no ``VecNormalize`` below it."""
    if venv.env_is_wrapped(Monitor)[0]:
        return True
    if not is_vecenv_wrapped(venv, VecMonitor):
        return False
    layer = venv
    while not isinstance(layer, VecMonitor):  # (the outermost VecMonitor writes the "episode" record SB3 reads)
        layer = layer.venv
    return not is_vecenv_wrapped(layer.venv, VecNormalize)  # (a VecNormalize below it scaled what it recorded)


def _evaluate_raw(model, venv: VecEnv, n_episodes: int, deterministic: bool) -> tuple[np.ndarray, np.ndarray]:
    """SB3's ``evaluate_policy`` episode returns and lengths, the returns always the env's own rewards.

    With a ``Monitor`` in the chain (or a ``VecMonitor`` below every ``VecNormalize``) SB3 reports its episode
    records, the env's own returns. Otherwise it sums the rewards ``venv.step`` returns (or a ``VecMonitor``
    above a ``VecNormalize`` records them), which a ``VecNormalize(norm_reward=True)`` has scaled: the returns
    are then summed here from the rewards the policy's reward feedback attaches (the innermost
    ``VecNormalize``'s original rewards, see :class:`~sb3_drdt3.wrappers.VecRewardFeedback`), per env over the
    episodes SB3 counts.
    """
    feedback = None if _records_the_envs_own_returns(venv) else inner_reward_feedback(venv)
    raw: list[float] = []
    running = np.zeros(venv.num_envs)

    def add_raw_reward(local_vars: dict, _globals: dict) -> None:
        i = local_vars["i"]
        running[i] += feedback.last_rewards[i]  # type: ignore[union-attr]
        if local_vars["done"]:
            raw.append(float(running[i]))
            running[i] = 0.0

    returns, lengths = evaluate_policy(
        model, venv, n_eval_episodes=n_episodes, deterministic=deterministic, return_episode_rewards=True,
        warn=False, callback=None if feedback is None else add_raw_reward,
    )
    if feedback is not None:
        returns = raw
    return np.asarray(returns, dtype=np.float64), np.asarray(lengths)
