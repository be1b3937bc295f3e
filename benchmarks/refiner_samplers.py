"""Why does the refiner cost points? Action errors of one trained DRDT3 under several reverse-chain samplers.

Trained DRDT3s of the study act no better through their refiner than with their coarse actions alone (the
study's "refiner bypassed" column and its paired "Does the refiner help?" table). This script takes finished
study models and measures, on the study's
fixed dataset windows (:func:`common.fixed_windows`, actions in [-1, 1] units), the MSE against the
dataset action of:

- ``coarse``: DT3's coarse action (the refiner bypassed);
- ``ddpm_mean``: the library's deterministic sampler (DDPM reverse chain from a^N = 0, no injected noise);
- ``ddpm_sample``: one stochastic DDPM chain (the paper's Algorithm 2);
- ``ddpm_mean_of_k``: the average of K stochastic chains (a Monte-Carlo estimate of the refiner's
  conditional mean E[a | condition], the MSE-optimal action of the distribution it learnt);
- ``ddim``: the deterministic DDIM chain (eta = 0) from a^N = 0;
- ``x0_first``: the refiner's one-shot estimate of a^0 at the first reverse step from a^N = 0;

plus the per-step noise-prediction error (the diffusion loss at each i, on the same windows, fixed noise)
and the least-squares slope of each sampler's action on the coarse one.

``--headroom`` adds what the refiner could have learnt: the dataset's episodes are split in two halves; an MLP
probe (2 hidden layers of 256, Adam, early-stopped on a tenth of its windows; windows drawn as the model trained:
its ``window_sampling``, newest steps without repeats) fits the dataset action from the
coarse action alone, and another from the coarse action and the normalised state, on windows of one half; both
are scored, next to the coarse and refined actions, on windows of the other half (the trained model saw every
episode, the probes only theirs). A probe below the coarse MSE is information the refiner's condition carries
and the coarse head leaves unused. ``--act EPISODES`` then asks whether that information is worth points: the
model acts on fresh episodes (the study's final evaluation: seeds 20000 + i, the run's target return) with its
coarse action alone and with the (coarse, state) probe's action in the refiner's place (the refined score of the
same episodes is the study's ``final_eval``).

Usage (finished run folders of ``study.py``; read only)::

    python benchmarks/refiner_samplers.py --runs benchmarks/runs/study/main/drdt3_end_state__hopper-medium-replay__s0 \\
        --out benchmarks/results/refiner_samplers.json

It prints a markdown table and, with ``--out``, writes the numbers as JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import DATASETS, fixed_windows, refiner_bypassed  # noqa: E402


def ddim_chain(refiner, condition, a_start):
    """Deterministic DDIM (eta = 0) from ``a_start`` at step N down to a^0."""
    import torch as th

    abar = refiner.alphas_cumprod
    a = a_start
    for idx in reversed(range(refiner.n_steps)):
        i = th.full((a.shape[0],), idx + 1, dtype=th.long)
        eps = refiner.model(a, i, condition)
        a0 = (a - (1 - abar[idx]).sqrt() * eps) / abar[idx].sqrt()
        if refiner.clip_denoised:
            a0 = a0.clamp(-1.0, 1.0)
            eps = (a - abar[idx].sqrt() * a0) / (1 - abar[idx]).sqrt()
        prev = abar[idx - 1] if idx > 0 else abar.new_tensor(1.0)
        a = prev.sqrt() * a0 + (1 - prev).sqrt() * eps
    return a.clamp(-1.0, 1.0)


def one_shot_x0(refiner, condition):
    """The refiner's estimate of a^0 at the first reverse step from a^N = 0: -sqrt(1/abar_N - 1) eps(0, N, c),
    clipped to [-1, 1] as the sampler clips it."""
    import torch as th

    n, N = condition.shape[0], refiner.n_steps
    eps = refiner.model(condition.new_zeros(n, refiner.act_dim), th.full((n,), N, dtype=th.long), condition)
    return (-refiner.sqrt_recipm1_alphas_cumprod[N - 1] * eps).clamp(-1.0, 1.0)


def probe(model, n: int, k: int, seed: int) -> dict:
    import torch as th

    policy = model.policy
    refiner = policy.refiner
    if refiner is None:
        raise ValueError("this model has no refiner (a DT or DT3): nothing to probe")
    g = th.Generator().manual_seed(seed)
    with th.inference_mode():
        states, actions, rtg, ts, mask = fixed_windows(model, n)
        coarse, condition = policy.coarse_and_condition(states, actions, rtg, ts, mask, last_only=True)
        target = actions[:, -1]
        N = refiner.n_steps
        zeros = th.zeros_like(target)
        x0_first = one_shot_x0(refiner, condition)
        samples = th.stack([refiner.sample(condition, generator=g) for _ in range(k)])
        actions_by = {
            "coarse": coarse,
            "ddpm_mean": refiner.sample(condition, deterministic=True),
            "ddpm_sample": samples[0],
            "ddpm_mean_of_k": samples.mean(0),
            "ddim": ddim_chain(refiner, condition, zeros),
            "x0_first": x0_first,
        }
        noise = th.randn(target.shape, generator=g)
        per_step = []
        for i in range(1, N + 1):
            steps = th.full((n,), i, dtype=th.long)
            pred = refiner.model(refiner.q_sample(target, steps, noise), steps, condition)
            per_step.append(float((pred - noise).square().mean()))
    c = coarse.numpy()
    out = {"n_windows": n, "k": k, "mse": {}, "slope_on_coarse": {}, "sample_std": float(samples.std(0).mean()),
           "eps_mse_per_step": per_step}
    for name, a in actions_by.items():
        out["mse"][name] = float((a - target).square().mean())
        a = a.numpy()
        out["slope_on_coarse"][name] = [float(np.polyfit(c[:, j], a[:, j], 1)[0]) for j in range(c.shape[1])]
    return out


class _Draws:
    """Stands in for a Generator in ``TrajectoryBatch`` sampling: returns the given window indices."""

    def __init__(self, index: np.ndarray) -> None:
        self.index = index

    def integers(self, low: int, high: int, size: int) -> np.ndarray:
        return self.index[:size]


def split_windows(model, n_train: int, n_eval: int, seed: int):
    """Window tensors from two disjoint halves of the dataset's episodes: (train, eval), each
    ``(states, actions, rtg, timesteps, mask)`` as :meth:`SeqPolicy.batch_to_tensors` gives them."""
    buffer = model.setup_dataset()
    rng = np.random.default_rng(seed)
    align = getattr(model, "window_sampling", "start")  # (the windows the model trained on)
    ends = buffer._step_episode_end  # (N,) the exclusive end of each step's episode: an episode id
    episodes = np.unique(ends)
    train_eps = rng.permutation(episodes)[: len(episodes) // 2]
    in_train = np.isin(ends, train_eps)
    out = []
    for steps, n in ((np.flatnonzero(in_train), n_train), (np.flatnonzero(~in_train), n_eval)):
        drawn = rng.choice(steps, size=n, replace=n > len(steps))  # (no step twice where the half has enough)
        batch = buffer.sample(n, model.context_len, rng=_Draws(drawn), align=align)
        out.append(model.policy.batch_to_tensors(batch))
    return out


def fit_probe(x, y, steps: int, seed: int):
    """An MLP x (n, d) -> y (n, A) fitted by MSE, early-stopped on the last tenth of the rows; returns it (eval mode)."""
    import torch as th

    th.manual_seed(seed)
    n_val = max(1, len(x) // 10)
    xt, yt, xv, yv = x[:-n_val], y[:-n_val], x[-n_val:], y[-n_val:]
    net = th.nn.Sequential(th.nn.Linear(x.shape[1], 256), th.nn.SiLU(), th.nn.Linear(256, 256), th.nn.SiLU(),
                           th.nn.Linear(256, y.shape[1]))
    opt = th.optim.Adam(net.parameters(), lr=1e-3)
    g = th.Generator().manual_seed(seed)
    best, best_state = float("inf"), None
    for step in range(steps):
        idx = th.randint(0, len(xt), (512,), generator=g)
        loss = (net(xt[idx]) - yt[idx]).square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 100 == 99 or step == steps - 1:
            with th.no_grad():
                val = float((net(xv) - yv).square().mean())
            if val < best:
                best, best_state = val, {k: v.clone() for k, v in net.state_dict().items()}
    net.load_state_dict(best_state)
    return net.eval()


def headroom(model, n_train: int, n_eval: int, steps: int, seed: int) -> dict:
    """MSE on held-out episodes' windows of the coarse and refined actions and of the two probes (see the module doc)."""
    import torch as th

    policy = model.policy
    policy.set_training_mode(False)
    train, evaluation = split_windows(model, n_train, n_eval, seed)

    def features(tensors):
        with th.inference_mode():
            parts = [policy.coarse_and_condition(*[t[i:i + 4096] for t in tensors], last_only=True)
                     for i in range(0, len(tensors[0]), 4096)]
            coarse = th.cat([c for c, _ in parts])
            state = policy.normalize_states(tensors[0][:, -1])
            return coarse, th.cat([c for _, c in parts]), th.cat((coarse, state), dim=-1), tensors[1][:, -1]

    coarse_t, _, with_state_t, target_t = features(train)
    coarse_e, cond_e, with_state_e, target_e = features(evaluation)
    with th.inference_mode():
        refined = policy.refiner.sample(cond_e, deterministic=True)
    out = {"n_train": n_train, "n_eval": n_eval, "mse": {
        "coarse": float((coarse_e - target_e).square().mean()),
        "ddpm_mean": float((refined - target_e).square().mean())}}
    nets = {}
    for name, xt, xe in (("probe_coarse", coarse_t, coarse_e), ("probe_coarse_state", with_state_t, with_state_e)):
        nets[name] = net = fit_probe(xt.clone(), target_t.clone(), steps, seed)
        with th.no_grad():
            out["mse"][name] = float((net(xe).clamp(-1, 1) - target_e).square().mean())
    return out, nets


def act_scores(model, probe_net, episodes: int) -> dict:
    """Normalised mean return on the study's fresh final-evaluation episodes with the coarse action alone
    (``coarse``) and with ``probe_net`` of (coarse action, normalised state) in the refiner's place (``probe``)."""
    from unittest import mock

    import torch as th
    from common import make_eval_env, normalise
    from study import FINAL_SEED

    import sb3_drdt3.policies
    from sb3_drdt3.evaluation import evaluate

    policy = model.policy

    def probe_act(states, actions, returns_to_go, timesteps, mask, deterministic=False):
        coarse = policy.coarse_actions(states, actions, returns_to_go, timesteps, mask, last_only=True)
        features = th.cat((coarse, policy.normalize_states(states[:, -1]).to(coarse.dtype)), dim=-1)
        return probe_net(features).clamp(-1.0, 1.0)

    def score() -> float:
        env = make_eval_env(min(episodes, 10), FINAL_SEED)
        return float(normalise(evaluate(model, env, episodes, target_returns=[model.target_return])[0].returns).mean())

    with refiner_bypassed(model):
        coarse = score()
        # (the eager fast path computes DRDT3's own action from prepared weights: off, so that `act` is what acts)
        with mock.patch.object(sb3_drdt3.policies, "fast_actor", lambda p: None), \
                mock.patch.object(policy, "act", probe_act):
            probe = score()
    return {"episodes": episodes, "eval_seed": FINAL_SEED, "coarse": coarse, "probe_coarse_state": probe}


def main(argv: list[str] | None = None) -> None:
    import torch as th

    import sb3_drdt3

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs", nargs="+", required=True, help="finished study run folders (ALGO__DATASET__sSEED)")
    parser.add_argument("--n", type=int, default=4096, help="dataset windows (the study's diagnostics use 4096)")
    parser.add_argument("--k", type=int, default=32, help="stochastic chains averaged for ddpm_mean_of_k")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--headroom", action="store_true", help="also fit the probes on held-out episodes (see above)")
    parser.add_argument("--probe-steps", type=int, default=3000, help="Adam steps of each --headroom probe")
    parser.add_argument("--act", type=int, metavar="EPISODES",
                        help="with --headroom: score the coarse action and the (coarse, state) probe on fresh episodes")
    parser.add_argument("--out", type=Path, help="write the results here as JSON")
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    results = []
    for folder in map(Path, args.runs):
        algo, dataset, seed = folder.name.split("__")
        cls = sb3_drdt3.DT3 if algo.startswith("dt3") else sb3_drdt3.DT if algo.split("_")[0] == "dt" else sb3_drdt3.DRDT3
        model = cls.load(folder / "model.zip", dataset=DATASETS[dataset], device="cpu", compile=False)
        if model.policy.refiner is None:
            print(f"{folder.name}: no refiner (a DT or DT3), skipped", flush=True)
            continue
        res = {"run": folder.name, "step": int(model.num_timesteps), **probe(model, args.n, args.k, args.seed)}
        print(f"{folder.name} (step {res['step']}): " + ", ".join(f"{k} {v:.4f}" for k, v in res["mse"].items())
              + f"; eps MSE per step {[round(x, 3) for x in res['eps_mse_per_step']]}", flush=True)
        if args.headroom:
            res["headroom"], nets = headroom(model, 8 * args.n, args.n, args.probe_steps, args.seed)
            print("  held-out episodes: " + ", ".join(f"{k} {v:.4f}" for k, v in res["headroom"]["mse"].items()),
                  flush=True)
            if args.act:
                res["acting"] = act_scores(model, nets["probe_coarse_state"], args.act)
                print("  acting on fresh episodes: " + ", ".join(f"{k} {v:.1f}" for k, v in res["acting"].items()
                                                                if k in ("coarse", "probe_coarse_state")), flush=True)
        results.append(res)
    names = list(results[0]["mse"])
    print("\n| run | step | " + " | ".join(names) + " |\n|---|---|" + "---|" * len(names))
    for r in results:
        print(f"| {r['run']} | {r['step']} | " + " | ".join(f"{r['mse'][k]:.4f}" for k in names) + " |")
    if args.headroom:
        names = list(results[0]["headroom"]["mse"])
        print("\nheld-out episodes:\n\n| run | " + " | ".join(names) + " |\n|---|" + "---|" * len(names))
        for r in results:
            print(f"| {r['run']} | " + " | ".join(f"{r['headroom']['mse'][k]:.4f}" for k in names) + " |")
    if args.act:
        print(f"\nacting on {args.act} fresh episodes (normalised):\n\n| run | coarse | probe_coarse_state |\n|---|---|---|")
        for r in results:
            print(f"| {r['run']} | {r['acting']['coarse']:.1f} | {r['acting']['probe_coarse_state']:.1f} |")
    if args.out:
        args.out.write_text(json.dumps({"n": args.n, "k": args.k, "seed": args.seed, "results": results}, indent=1))


if __name__ == "__main__":
    main()
