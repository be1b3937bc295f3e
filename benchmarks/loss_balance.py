"""How much of the gradient on DRDT3's sequence model comes from each loss term.

DRDT3 minimises ``L = L_diff + zeta * L_dt3``. The sequence model (DT3 and its coarse-action head) gets the
gradient of both terms; the refiner only the diffusion term's. For a trained model this measures, on the
sequence model's parameters only, the gradient of the diffusion loss and of ``zeta *`` each form of the DT3
term: the paper's L1 summed over action dimensions, the old mean-reduced L1, and DT's mean-reduced MSE (the
``dt3_loss="l2", dt3_loss_reduction="mean"`` option). Every form is evaluated on the same model and the same
batches, whatever loss the model was trained with (for a model trained with L1 the MSE column says what that
term's gradient *would* be there, and for a stop-gradient model the diffusion term's gradient is what it
would be without the stop). Measured in fp32 with dropout off, also on models trained in bf16.

Two readings per pair of terms, over ``--batches`` batches ``g_1..g_n`` of each term:

* **per step**: the root mean square of ``|g_i|`` over the batches, the gradient one training step sees
  (signal plus batch noise), whose ratio is what the global gradient clipping and Adam's running averages see;
* **expected**: ``|E g|``, the gradient of the loss itself, estimated without the batch noise that a plain
  ``|mean g_i|`` keeps: ``(|sum g_i|^2 - sum |g_i|^2) / (n (n - 1))`` for the squared norm and likewise for the
  inner product behind the cosine (the diffusion term, with its random step and noise per sample, is far
  noisier than the DT3 term, so the plain norm would overstate it).

All are global L2 norms over the sequence model's parameters, so the tensors with the largest gradients
dominate them; Adam normalises each tensor's update, so a ratio is a summary, not what every tensor sees.

Usage (the models of finished study runs, in the study's run folder)::

    OMP_NUM_THREADS=1 python benchmarks/loss_balance.py --runs-dir /work/main/benchmarks/runs/study \\
        drdt3__hopper-medium__s1 drdt3_mlp_l2__hopper-medium-expert__s0

Prints a markdown table; ``--out x.json`` also writes the rows to ``x.json`` and the table to ``x.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch as th  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import DATASETS  # noqa: E402

import sb3_drdt3  # noqa: E402

FORMS = {"L1, sum (paper)": ("l1", "sum"), "L1, mean": ("l1", "mean"), "MSE, mean (DT's)": ("l2", "mean")}


def dt3_term(coarse: th.Tensor, actions: th.Tensor, mask: th.Tensor, loss: str, reduction: str) -> th.Tensor:
    """The DT3 term as :meth:`DRDT3.compute_losses` defines it, written out here: coarse, actions (B,K,A); mask (B,K)."""
    real = mask.unsqueeze(-1).to(coarse.dtype)
    error = (coarse - actions).abs() if loss == "l1" else (coarse - actions).square()
    per_step = real.sum() * (coarse.shape[-1] if reduction == "mean" else 1)
    return (error * real).sum() / per_step


def flat_grad(loss: th.Tensor, params: list[th.Tensor]) -> th.Tensor:
    grads = th.autograd.grad(loss, params, retain_graph=True, allow_unused=True)
    return th.cat([(g if g is not None else th.zeros_like(p)).reshape(-1) for g, p in zip(grads, params)])


def balance(model, n_batches: int, batch_size: int, seed: int) -> dict[str, th.Tensor]:
    """Per-batch gradients on ``model``'s sequence model (every parameter but the refiner's): ``"diffusion"``,
    the diffusion loss's, and one per :data:`FORMS` entry, ``zeta *`` that DT3 term's; each ``(n_batches, P)``.

    ``n_batches`` windows batches of the model's dataset, in eval mode (dropout off; the model's mode is
    restored after); batch ``i``'s diffusion steps and noise come from ``torch.manual_seed(seed + i)`` inside a
    forked RNG (torch's global RNG is left as it was)."""
    policy = model.policy
    if policy.refiner is None:
        raise ValueError("not a DRDT3 model (no refiner): there is no second loss to compare with")
    was_training = policy.training
    policy.set_training_mode(False)  # dropout off: the same function for every term
    refiner_params = {id(p) for p in policy.refiner.parameters()}
    params = [p for p in policy.parameters() if p.requires_grad and id(p) not in refiner_params]
    buffer = model.setup_dataset()
    rng = np.random.default_rng(seed)
    grads: dict[str, list[th.Tensor]] = {"diffusion": [], **{f: [] for f in FORMS}}
    try:
        with th.random.fork_rng():
            for i in range(n_batches):
                batch = buffer.sample(batch_size, model.context_len, rng=rng)
                states, actions, rtg, timesteps, mask = policy.batch_to_tensors(batch)
                coarse, condition = policy.coarse_and_condition(states, actions, rtg, timesteps, mask)
                th.manual_seed(seed + i)  # (the diffusion step and noise of this batch)
                grads["diffusion"].append(flat_grad(policy.refiner.loss(actions[:, -1], condition[:, -1]), params))
                for form, (loss, reduction) in FORMS.items():
                    term = model.dt3_loss_coef * dt3_term(coarse.float(), actions, mask, loss, reduction)
                    grads[form].append(flat_grad(term, params))
    finally:
        policy.set_training_mode(was_training)
    return {k: th.stack(v) for k, v in grads.items()}


def expected_inner(a: th.Tensor, b: th.Tensor) -> float:
    """An unbiased estimate of ``<E a, E b>`` from ``n`` paired draws ``a, b (n, P)``: the mean of ``<a_i, b_j>``
    over ``i != j`` (the ``i == j`` terms would add the batch noise's covariance)."""
    n = a.shape[0]
    if n < 2:
        raise ValueError("the expected-gradient estimate needs at least 2 batches")
    total = float(a.sum(0) @ b.sum(0)) - float((a * b).sum())
    return total / (n * (n - 1))


def compare(diffusion: th.Tensor, term: th.Tensor) -> dict[str, float]:
    """Per-step and expected-gradient ratios |diffusion| / |term| and the expected gradients' cosine."""
    per_step = float(diffusion.square().sum(1).mean().sqrt() / term.square().sum(1).mean().sqrt())
    dd, tt, dt = expected_inner(diffusion, diffusion), expected_inner(term, term), expected_inner(diffusion, term)
    if dd <= 0 or tt <= 0:  # (too few batches for the noise: the estimate is not usable)
        return dict(per_step=per_step, expected=float("nan"), cosine=float("nan"))
    return dict(per_step=per_step, expected=(dd / tt) ** 0.5, cosine=dt / (dd * tt) ** 0.5)


def measure(run: Path, n_batches: int, batch_size: int, seed: int) -> dict:
    """:func:`balance` for the model in study run folder ``run`` (``algo__dataset__sN``), compared per form."""
    algo, dataset, _ = run.name.split("__")
    model = sb3_drdt3.DRDT3.load(run / "model.zip", dataset=DATASETS[dataset], device="cpu", compile=False,
                                 precision="fp32")
    grads = balance(model, n_batches, batch_size, seed)
    step = json.loads((run / "progress.json").read_text())["curve"][-1]["step"]
    return dict(run=run.name, step=step, algo=algo, dataset=dataset, zeta=model.dt3_loss_coef,
                trained_with=f"{model.dt3_loss}, {model.dt3_loss_reduction}",
                stop_gradient=bool(model.refiner_stop_gradient), n_batches=n_batches, batch_size=batch_size,
                **{form: compare(grads["diffusion"], grads[form]) for form in FORMS})


def table(rows: list[dict]) -> str:
    lines = ["| run | trained with | " + " | ".join(f"diffusion / zeta {f}: per step, expected" for f in FORMS)
             + " | cosine of the expected gradients: " + ", ".join(FORMS) + " |",
             "|---|---|" + "---|" * (len(FORMS) + 1)]
    for r in rows:
        sg = ", stop-gradient" if r["stop_gradient"] else ""
        lines.append(f"| {r['run']} (step {r['step']}) | {r['trained_with']}{sg} | "
                     + " | ".join(f"{r[f]['per_step']:.2f}x, {r[f]['expected']:.2f}x" for f in FORMS)
                     + " | " + ", ".join(f"{r[f]['cosine']:+.2f}" for f in FORMS) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("runs", nargs="+", help="run folder names (algo__dataset__sN) under --runs-dir")
    parser.add_argument("--runs-dir", type=Path, default=Path(__file__).resolve().parent / "runs" / "study",
                        help="the study's --runs-dir (its main/ folder is used where it has one)")
    parser.add_argument("--batches", type=int, default=16)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    th.set_num_threads(1)
    runs_dir = args.runs_dir / "main" if (args.runs_dir / "main").is_dir() else args.runs_dir
    rows = [measure(runs_dir / name, args.batches, args.batch_size, args.seed) for name in args.runs]
    text = (f"Gradient on the sequence model's parameters (all but the refiner's), {args.batches} batches of "
            f"{args.batch_size} windows (seed {args.seed}), dropout off, fp32; `benchmarks/loss_balance.py`. Each ratio "
            "is the norm of the diffusion loss's gradient over that of zeta x the DT3 term in that form, on the same "
            "model: per step (RMS over the batches) and of the expected gradient (the batch noise removed; see the "
            "script's docstring).\n\n" + table(rows) + "\n")
    print(text)
    if args.out:  # the rows as JSON, the table next to it as markdown
        args.out.write_text(json.dumps(rows, indent=1))
        args.out.with_suffix(".md").write_text(text)


if __name__ == "__main__":
    main()
