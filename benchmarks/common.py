"""What the score benchmarks (``scores.py``, ``study.py``) share: the datasets, the evaluation env, the
D4RL normalisation, the sb3_drdt3 window diagnostics, the JSON result store, the commit id and the
header of every run's record."""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import time
import traceback
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from sb3_drdt3.evaluation import D4RL_REF_SCORES, d4rl_normalized_score

ROOT = Path(__file__).resolve().parent
RESULTS = ROOT / "results"
PEER_PYTHON = ROOT / "peers" / ".venv-d3rlpy" / "bin" / "python"
DATASETS = {
    "hopper-medium": "d4rl-local/hopper/medium-v0",
    "hopper-medium-replay": "d4rl-local/hopper/medium-replay-v0",
    "hopper-medium-expert": "d4rl-local/hopper/medium-expert-v0",
    "hopper-expert": "d4rl-local/hopper/expert-v0",
}
ENV_ID = "Hopper-v5"
# D4RL's hopper constants; the local datasets store the same ref_min/ref_max scores.
HOPPER_REF = D4RL_REF_SCORES["hopper"]
NORMALIZATION = "D4RL constants for hopper"


def normalise(returns) -> np.ndarray:
    """D4RL-normalised Hopper scores (float64, the shape of ``returns``)."""
    return d4rl_normalized_score(returns, *HOPPER_REF)


def make_eval_env(n_envs: int, seed: int):
    """``n_envs`` Hopper-v5 envs; env ``i`` resets with ``seed + i`` (episode i of every algorithm starts the same)."""
    import gymnasium as gym
    from stable_baselines3.common.vec_env import DummyVecEnv

    venv = DummyVecEnv([lambda: gym.make(ENV_ID) for _ in range(n_envs)])
    venv.seed(seed)
    return venv


def fixed_windows(model, n: int):
    """The same ``n`` dataset windows for every diagnostic of every run (seeded), as the policy's tensors;
    the policy is put in evaluation mode."""
    batch = model.setup_dataset().sample(n, model.context_len, rng=np.random.default_rng(12345))
    model.policy.set_training_mode(False)
    return model.policy.batch_to_tensors(batch)


@contextlib.contextmanager
def refiner_bypassed(model) -> Iterator:
    """Within the block ``model`` acts with its coarse actions alone (its refiner detached, put back after, also
    when the block raises)."""
    refiner, model.policy.refiner = model.policy.refiner, None
    try:
        yield model
    finally:
        model.policy.refiner = refiner


def window_diagnostics(model, n: int = 4096) -> dict:
    """Action errors (MSE in [-1, 1] units) of the coarse and refined actions on fixed dataset windows.

    ``coarse_mse`` and ``coarse_mae`` (mean absolute error: the fair yardstick between a model trained
    with an L1 loss, DT3/DRDT3, and one trained with MSE, DT) always; with a refiner also ``refined_mse`` (deterministic sampler),
    ``refined_stochastic_mse``, ``refined_minus_coarse_abs`` and ``refined_vs_coarse_slope`` (per action
    dimension, the least-squares slope of refined on coarse: 1 follows it, 0 ignores it).
    """
    import torch as th

    policy = model.policy
    with th.inference_mode():
        states, actions, rtg, ts, mask = fixed_windows(model, n)
        coarse = policy.coarse_actions(states, actions, rtg, ts, mask)[:, -1]
        target = actions[:, -1]
        out = {"coarse_mse": float((coarse - target).square().mean()), "coarse_mae": float((coarse - target).abs().mean())}
        if policy.refiner is not None:
            refined = policy.act(states, actions, rtg, ts, mask, deterministic=True)
            stoch = policy.act(states, actions, rtg, ts, mask, deterministic=False)
            coarse_np, refined_np = coarse.cpu().numpy(), refined.cpu().numpy()
            out.update(
                refined_mse=float((refined - target).square().mean()),
                refined_stochastic_mse=float((stoch - target).square().mean()),
                refined_minus_coarse_abs=float((refined - coarse).abs().mean()),
                refined_vs_coarse_slope=[
                    float(np.polyfit(coarse_np[:, j], refined_np[:, j], 1)[0]) for j in range(coarse_np.shape[1])
                ],
            )
    return out


def conditioning_diagnostics(model, shift: float, n: int = 4096) -> dict:
    """How much the coarse action depends on the return-to-go, next to how much it depends on the state.

    On the same fixed dataset windows as :func:`window_diagnostics` (actions in [-1, 1] units):
    ``rtg_effect`` = mean |a(RTG + shift) - a(RTG - shift)| / 2, every return-to-go of the window moved by
    ``shift`` (the study passes half the dataset's best return: "ask for more / less"); ``state_effect``
    = mean |a - a'| where a' has the newest state taken from another window (a random permutation);
    ``rtg_effect_ratio`` = their quotient. A model that ignores the return it is asked for has
    ``rtg_effect`` near 0; the ratio says how that compares with what the state does to the action.
    """
    import torch as th

    policy = model.policy
    with th.inference_mode():
        states, actions, rtg, ts, mask = fixed_windows(model, n)

        def coarse(s, r):
            return policy.coarse_actions(s, actions, r, ts, mask)[:, -1]

        base = coarse(states, rtg)
        up, down = coarse(states, rtg + shift), coarse(states, rtg - shift)
        other = states.clone()
        other[:, -1] = states[th.as_tensor(np.random.default_rng(0).permutation(n)), -1]
        rtg_effect = float(((up - down).abs() / 2).mean())
        state_effect = float((coarse(other, rtg) - base).abs().mean())
    return {"rtg_shift": float(shift), "rtg_effect": rtg_effect, "state_effect": state_effect,
            "rtg_effect_ratio": rtg_effect / state_effect if state_effect > 0 else float("nan")}


# ---------------------------------------------------------------------------------------- result store
def load_runs(path: Path) -> list[dict]:
    """The runs of a JSON store (``{"runs": [...]}``); none when the file does not exist."""
    return json.loads(path.read_text())["runs"] if path.exists() else []


def save_runs(path: Path, runs: list[dict]) -> None:
    """Write the store atomically (a temporary file moved over ``path``)."""
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps({"runs": runs}, indent=1))
    tmp.replace(path)


def commit_id() -> str:
    """The sb3_drdt3 commit the run used ("+dirty" when the working tree had changes)."""
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=ROOT, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "../sb3_drdt3"], capture_output=True,
                               text=True, cwd=ROOT).stdout.strip()
        return head + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def machine_info() -> dict:
    """What a run's numbers depend on beyond the code: the CPU model and the torch / MuJoCo / gymnasium versions.

    Datasets rebuilt on another CPU differ (session 14: the same seeded hopper-medium build gave a normalised mean
    of 47.5 on an AMD EPYC with MuJoCo 4.0.1 or 4.2.0 against 48.8 on the earlier Intel machines), so every stored
    run says where it ran.
    """
    import platform
    from importlib import metadata

    cpu = platform.processor() or "unknown"
    cpu_id: dict = {}
    try:
        fields = dict(line.split(":", 1) for line in Path("/proc/cpuinfo").read_text().split("\n\n")[0].splitlines()
                      if ":" in line)
        fields = {k.strip(): v.strip() for k, v in fields.items()}
        cpu = fields.get("model name", cpu)
        # "AMD EPYC" names several generations (session 16's Zen 2 has no AVX512 at all, session 14's had
        # AVX512-BF16): family/model and the bf16 flags tell them apart
        flags = set(fields.get("flags", "").split())
        cpu_id = {"cpu_family": fields.get("cpu family"), "cpu_model": fields.get("model"),
                  "cpu_bf16_flags": sorted(flags & {"avx512f", "avx512_bf16", "amx_bf16"})}
    except OSError:
        pass
    versions = {}
    for package in ("torch", "mujoco", "gymnasium", "minari"):
        try:
            versions[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            versions[package] = None
    return {"cpu": cpu, **cpu_id, **versions}


def recorded_run(spec: dict, run: Callable[[dict], dict]) -> tuple[dict | None, dict]:
    """``run(spec)``, timed, with the header every stored run carries.

    :return: ``(body, header)``: ``run``'s result and ``{**spec, budget, commit, machine, started_at, wall_s,
        loadavg_before, loadavg_after}`` (``machine``: :func:`machine_info`); when ``run`` raises, ``(None, {**spec, started_at, error})``
        (a failed run is recorded, not lost).
    """
    started = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    commit = commit_id()  # at the start: the code this process imports now
    load_before = os.getloadavg()
    t0 = time.perf_counter()
    try:
        body = run(spec)
    except Exception:  # a failed run is recorded, not lost
        return None, {**spec, "started_at": started, "error": traceback.format_exc()[-4000:]}
    wall_s = time.perf_counter() - t0
    return body, {
        **spec,
        "budget": {"steps": spec["steps"], "batch_size": spec["batch_size"]},
        "commit": commit,
        "machine": machine_info(),
        "started_at": started,
        "wall_s": wall_s,
        "loadavg_before": load_before,
        "loadavg_after": os.getloadavg(),
    }


def finished_runs(run_one: Callable[[dict], dict], specs: list[dict], jobs: int) -> Iterator[dict]:
    """The records of ``run_one(spec)`` for every spec, run ``jobs`` at a time in spawned processes,
    in the order they finish."""
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from multiprocessing import get_context

    print(f"{len(specs)} runs to do, {jobs} at a time", flush=True)
    with ProcessPoolExecutor(max_workers=jobs, mp_context=get_context("spawn")) as pool:
        pending = {pool.submit(run_one, s) for s in specs}
        while pending:
            finished, pending = wait(pending, return_when=FIRST_COMPLETED)
            for fut in finished:
                yield fut.result()
