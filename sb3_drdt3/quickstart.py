"""``python -m sb3_drdt3 quickstart``: DRDT3 vs DT learning from imperfect data, in minutes on a CPU.

With no arguments it needs no network: it builds a local Minari dataset of mixed quality on
Gymnasium's MuJoCo ``InvertedPendulum-v5`` from a linear balancing controller whose actions carry
Gaussian noise of a per-episode level (0.5, 1.0, 1.5) or are uniformly random; most noisy episodes
fall early. It trains DRDT3 and DT on it, evaluates both and prints a table. With ``--dataset``
(any Minari id) and ``--env`` it does the same on that data, downloading it through Minari when it
is not in the local store, with the library's model sizes and learning rate (the built-in data uses a
smaller model and a decaying rate tuned to it), bf16 where the CPU has it (AMX or AVX512-BF16; fp32
elsewhere, said once at the start) and a warm-up of a tenth of ``--steps``.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import io
import json
import os
import platform
import shlex
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

QUICKSTART_ENV = "InvertedPendulum-v5"
QUICKSTART_DATASET = "sb3_drdt3/invertedpendulum/mixed-v0"
#: The examples' smaller build of the same data (5 episodes per level), under its own id so that it never
#: replaces the quickstart's 40-episode dataset in the local store.
EXAMPLES_DATASET = "sb3_drdt3/invertedpendulum/mixed-small-v0"
# Per-episode action-noise levels (standard deviation; None = uniform random actions), one level
# per quarter of the episodes.
NOISE_LEVELS = (0.5, 1.0, 1.5, None)
# The controller balances for the whole 1000-step episode: the best return the env allows.
CONTROLLER_RETURN = 1000.0
_GAINS = np.array([1.0, 10.0, 1.0, 1.0])  # cart position, pole angle, cart velocity, pole velocity


def inverted_pendulum_controller(obs: np.ndarray) -> np.ndarray:
    """A linear state-feedback controller ``u = K s`` that balances ``InvertedPendulum-v5`` forever."""
    return np.clip(np.array([_GAINS @ np.asarray(obs, dtype=np.float64).reshape(-1)[:4]], dtype=np.float32), -3, 3)


class NoisyController:
    """The controller plus N(0, noise^2) action noise, or uniform random actions when noise is None."""

    def __init__(self, noise: float | None, seed: int) -> None:
        self.noise = noise
        self.rng = np.random.default_rng(seed)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        if self.noise is None:
            return self.rng.uniform(-3.0, 3.0, 1).astype(np.float32)
        action = inverted_pendulum_controller(obs) + self.rng.normal(0.0, self.noise, 1)
        return np.clip(action, -3.0, 3.0).astype(np.float32)


def build_quickstart_dataset(
    dataset_id: str = QUICKSTART_DATASET, episodes_per_level: int = 10, seed: int = 0
):
    """Collect the mixed-quality dataset: ``episodes_per_level`` episodes for each noise level.

    Reference scores: the random level's mean return (0) and the controller's return, 1000 (100).
    """
    import minari

    parts: list[str] = []
    try:
        return _build_from_parts(dataset_id, episodes_per_level, seed, parts)
    finally:  # the parts are scaffolding: never left in the user's store, even after an interrupt
        listed = set(minari.list_local_datasets())
        with contextlib.redirect_stdout(io.StringIO()):  # Minari prints "Dataset ... deleted!" per part
            for part in parts:
                if part in listed:
                    minari.delete_dataset(part)


def _build_from_parts(dataset_id: str, episodes_per_level: int, seed: int, parts: list[str]):
    """:func:`build_quickstart_dataset`'s work; every part dataset it writes is appended to ``parts``."""
    import gymnasium as gym

    from sb3_drdt3.data import collect_dataset, concatenate_datasets, load_trajectories

    for level, noise in enumerate(NOISE_LEVELS):
        policy = NoisyController(noise, seed + level)
        # Exactly episodes_per_level whole episodes: measure their length with the same seeds first.
        env, n_steps = gym.make(QUICKSTART_ENV), 0
        for episode in range(episodes_per_level):
            obs, _ = env.reset(seed=seed + 1000 * level + episode)
            done = False
            while not done:
                obs, _, terminated, truncated, _ = env.step(policy(obs))
                n_steps, done = n_steps + 1, terminated or truncated
        part_id = f"{dataset_id.rsplit('-v', 1)[0]}-level{level}-v0"
        collect_dataset(
            QUICKSTART_ENV, NoisyController(noise, seed + level), part_id, n_steps, seed=seed + 1000 * level,
            overwrite=True, algorithm_name=f"linear controller, action noise {noise or 'uniform random'}",
        )
        parts.append(part_id)
    random_mean = float(np.mean(load_trajectories(parts[-1]).episode_returns))
    return concatenate_datasets(
        parts, dataset_id, ref_min_score=random_mean, ref_max_score=CONTROLLER_RETURN, overwrite=True,
        description=f"{QUICKSTART_ENV}, linear balancing controller with per-episode action noise "
        f"{NOISE_LEVELS} (None: uniform random), one level per quarter of the episodes.",
    )


def quickstart_warmup(steps: int) -> int:
    """Learning-rate warm-up of a ``--dataset`` run: a tenth of its steps, at least 1, at most the library's 10,000."""
    return max(1, min(10_000, steps // 10))


def _ensure_minari_dataset(dataset_id: str) -> None:
    import minari

    if dataset_id in minari.list_local_datasets():
        return
    from sb3_drdt3.data import DatasetError

    print(f"Downloading {dataset_id} through Minari (needs network) ...")
    try:
        minari.load_dataset(dataset_id, download=True)
    except Exception as error:  # no network, an unknown id, a server error: Minari raises many kinds
        raise DatasetError(
            f"{dataset_id!r} is not in the local Minari store ({minari.storage.get_dataset_path()}) and could not "
            f"be downloaded ({type(error).__name__}: {error}). Check the id and the network, or build the "
            "dataset locally (benchmarks/make_datasets.py builds D4RL-style Hopper datasets; "
            "`python -m sb3_drdt3 quickstart` without --dataset uses one it builds itself)."
        ) from error


def run_quickstart(
    dataset: str | None = None,
    env_id: str | None = None,
    steps: int = 1000,
    output: str = "quickstart_output",
    seed: int = 0,
    eval_episodes: int = 5,
    progress_bar: bool = True,
    curve_points: int = 5,
    curve_episodes: int = 2,
    command: str | None = None,
) -> dict[str, dict[str, float]]:
    """Build (or fetch) the data, train DRDT3 and DT, evaluate, save models, curves and a plot.

    The training curves evaluate ``curve_episodes`` episodes at ``curve_points`` points of training;
    the final table uses ``eval_episodes`` deterministic episodes per model. The run's record (the
    command, commit, load, wall time, dataset size, behaviour mean and the table) goes to
    ``quickstart.json`` in ``output`` (see :func:`quickstart_record`).

    :return: ``{"behaviour data" | "DT" | "DRDT3": {"return": ..., "normalized": ...}}``.
    """
    from stable_baselines3.common.callbacks import EvalCallback
    from stable_baselines3.common.logger import configure
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.utils import LinearSchedule, get_device

    from sb3_drdt3 import DRDT3, DT
    from sb3_drdt3 import drdt3 as drdt3_module
    from sb3_drdt3.data import load_trajectories
    from sb3_drdt3.evaluation import evaluate

    out = Path(output)
    started = time.time()
    # The training fast path where the device has it (on CPU bf16 autocast needs AMX or AVX512-BF16); else fp32,
    # said once here rather than warned by each model.
    bf16, why_not = drdt3_module.bf16_support(get_device("auto"))  # (the device the models will train on)
    precision = "bf16" if bf16 else "fp32"
    print(f"Training precision: {precision}" + ("" if bf16 else f" ({why_not})"))
    commit, load_before = _commit(), os.getloadavg()
    if dataset is None:
        print(f"Building the local dataset {QUICKSTART_DATASET} ({QUICKSTART_ENV}, mixed quality) ...")
        build_quickstart_dataset(seed=seed)
        dataset, env_id = QUICKSTART_DATASET, env_id or QUICKSTART_ENV
        # A small model suffices here and fits the CPU budget; the paper's sizes are the defaults.
        # The learning rate decays linearly from 1e-3 to 1e-4: at a constant 1e-3 both models reach
        # 1000 within 600 steps and then oscillate (a late drop can land on the final evaluation).
        kwargs = dict(batch_size=256, warmup_steps=100, learning_rate=LinearSchedule(1e-3, 1e-4, 1.0),
                      return_scale=100.0, precision=precision)
        policy_kwargs = dict(embed_dim=64)
    else:
        _ensure_minari_dataset(dataset)
        # The library's defaults (the paper's sizes and learning rate) on the fast path, with the warm-up
        # scaled to the run: the default 10,000 warm-up steps would outlast a quickstart's --steps.
        kwargs = dict(batch_size=256, warmup_steps=quickstart_warmup(steps), precision=precision)
        policy_kwargs = {}
    buffer = load_trajectories(dataset, seed=seed)
    print(buffer)
    out.mkdir(parents=True, exist_ok=True)  # once the data is there: a failed download leaves no folder
    env_factory = (lambda: __import__("gymnasium").make(env_id)) if env_id else (lambda: buffer.make_env())

    rows: dict[str, dict[str, float]] = {}
    behaviour = float(np.mean(buffer.episode_returns))
    curves: list[dict[str, float | str]] = []
    for name, cls in (("DT", DT), ("DRDT3", DRDT3)):
        print(f"\nTraining {name} for {steps} gradient steps ...")
        model = cls("MlpSeqPolicy", env_factory(), dataset=buffer, seed=seed, policy_kwargs=policy_kwargs, **kwargs)
        log_dir = out / name
        model.set_logger(configure(str(log_dir), ["csv"]))
        eval_cb = EvalCallback(
            Monitor(env_factory()), eval_freq=max(1, steps // curve_points), n_eval_episodes=curve_episodes,
            log_path=str(log_dir), verbose=0,
        )
        model.learn(steps, callback=eval_cb, log_interval=max(1, steps // 50), progress_bar=progress_bar)
        model.save(out / f"{name.lower()}_model")
        result = evaluate(model, env_factory(), n_episodes=eval_episodes)
        rows[name] = {"return": result.mean_return, "std": result.std_return, "normalized": result.normalized_mean}
        evaluations = np.load(log_dir / "evaluations.npz")
        losses = _read_losses(log_dir / "progress.csv")
        for step, returns in zip(evaluations["timesteps"], evaluations["results"]):
            curves.append(dict(algo=name, step=int(step), eval_return=float(np.mean(returns)), loss=losses.get(int(step), "")))
    rows = {
        "behaviour data": {
            "return": behaviour,
            "std": float(np.std(buffer.episode_returns)),
            "normalized": None if buffer.ref_min_score is None else float(buffer.normalized_score(behaviour)),
        },
        **rows,
    }
    _write_curves(out / "curves.csv", curves)
    _plot(out / "curves.png", curves, behaviour, curve_episodes)
    print(_table(rows, dataset, steps, eval_episodes))
    record = quickstart_record(
        rows, command=command or _default_command(dataset, env_id, steps, output, seed, eval_episodes),
        commit=commit, load_before=load_before, load_after=os.getloadavg(), started=started,
        wall_s=time.time() - started, dataset=dataset, env_id=env_id, buffer=buffer,
        settings=dict(steps=steps, seed=seed, eval_episodes=eval_episodes, curve_points=curve_points,
                      curve_episodes=curve_episodes, **{k: repr(v) if callable(v) else v for k, v in kwargs.items()},
                      policy_kwargs=policy_kwargs),
    )
    write_record(out / "quickstart.json", record)
    print(f"\nModels: {out}/dt_model.zip, {out}/drdt3_model.zip; curves: {out}/curves.csv; plot: {out}/curves.png; "
          f"record: {out}/quickstart.json")
    print(f"Total time {record['wall_s']:.0f} s")
    return rows


def _commit() -> str:
    """The checkout's commit (short), "+dirty" when sb3_drdt3/ has uncommitted changes; "unknown" outside git."""
    here = Path(__file__).resolve().parent
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=here,
                              check=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "."], capture_output=True, text=True, cwd=here,
                               timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return head + ("+dirty" if dirty else "") if head else "unknown"


def _default_command(dataset, env_id, steps, output, seed, eval_episodes) -> str:
    args = ["python", "-m", "sb3_drdt3", "quickstart"]
    if dataset != QUICKSTART_DATASET:
        args += ["--dataset", str(dataset)] + (["--env", str(env_id)] if env_id else [])
    for flag, value, default in (("--steps", steps, 1000), ("--output", output, "quickstart_output"),
                                 ("--seed", seed, 0), ("--eval-episodes", eval_episodes, 5)):
        if value != default:
            args += [flag, str(value)]
    return shlex.join(args)


def quickstart_record(
    rows: dict[str, dict[str, Any]],
    *,
    command: str,
    commit: str,
    load_before: tuple[float, float, float],
    load_after: tuple[float, float, float],
    started: float,
    wall_s: float,
    dataset: str,
    env_id: str | None,
    buffer: Any,
    settings: dict[str, Any],
) -> dict[str, Any]:
    """The results record of one quickstart run (what ``quickstart.json`` holds).

    ``rows`` is :func:`run_quickstart`'s table; ``buffer`` the dataset's
    :class:`~sb3_drdt3.data.TrajectoryBuffer` (its size, behaviour returns and reference scores).
    """
    import torch

    returns = np.asarray(buffer.episode_returns, dtype=np.float64)
    return {
        "command": command,
        "commit": commit,
        "started_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(started)),
        "wall_s": float(wall_s),
        "loadavg_before": [float(x) for x in load_before],
        "loadavg_after": [float(x) for x in load_after],
        "machine": {"cpus": os.cpu_count(), "torch": torch.__version__, "torch_threads": torch.get_num_threads(),
                    "python": platform.python_version()},
        "dataset": {"id": dataset, "env": env_id, "episodes": int(buffer.n_episodes), "steps": int(buffer.n_steps),
                    "ref_min_score": buffer.ref_min_score, "ref_max_score": buffer.ref_max_score},
        "behaviour": {"mean_return": float(returns.mean()), "std_return": float(returns.std()),
                      "best_return": float(returns.max())},
        "settings": settings,
        "results": {name: {key: None if value is None else float(value) for key, value in row.items()}
                    for name, row in rows.items()},
    }


def write_record(path: str | Path, record: dict[str, Any]) -> None:
    """Write ``record`` as indented JSON (a temporary file replaced at the end: never half written)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(record, indent=1, sort_keys=False) + "\n")
    tmp.replace(path)


def _read_losses(path: Path) -> dict[int, float]:
    if not path.exists():
        return {}
    with open(path) as f:
        return {
            int(float(row["time/total_timesteps"])): float(row["train/loss"])
            for row in csv.DictReader(f)
            if row.get("train/loss") and row.get("time/total_timesteps")
        }


def _write_curves(path: Path, curves: list[dict]) -> None:
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["algo", "step", "eval_return", "loss"])
        writer.writeheader()
        writer.writerows(curves)


def _plot(path: Path, curves: list[dict], behaviour: float, episodes: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for name in dict.fromkeys(c["algo"] for c in curves):
        points = [(c["step"], c["eval_return"]) for c in curves if c["algo"] == name]
        ax.plot(*zip(*points), marker="o", label=name)
    ax.axhline(behaviour, color="grey", linestyle="--", label="behaviour data (mean)")
    ax.set_xlabel("gradient steps")
    ax.set_ylabel(f"evaluation return ({episodes} episodes)")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _table(rows: dict[str, dict], dataset: str, steps: int, eval_episodes: int) -> str:
    lines = [
        f"\nDataset {dataset}; {steps} gradient steps; {eval_episodes} evaluation episodes (deterministic).",
        f"{'':16} {'return':>18} {'normalised':>11}",
    ]
    for name, row in rows.items():
        norm = "" if row["normalized"] is None else f"{row['normalized']:.1f}"
        lines.append(f"{name:16} {row['return']:>10.1f} +- {row['std']:<6.1f} {norm:>10}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m sb3_drdt3 quickstart", description=__doc__.split("\n")[0])
    parser.add_argument("--dataset", help="a Minari dataset id (default: build the local InvertedPendulum dataset)")
    parser.add_argument("--env", help="env id to evaluate on (default: the dataset's env)")
    parser.add_argument("--steps", type=int, default=1000, help="gradient steps per model")
    parser.add_argument("--output", default="quickstart_output", help="folder for models, curves and plot")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument("--no-progress-bar", action="store_true")
    args = parser.parse_args(argv)
    command = shlex.join(["python", "-m", "sb3_drdt3", "quickstart", *(sys.argv[1:] if argv is None else argv)])
    run_quickstart(
        args.dataset, args.env, args.steps, args.output, args.seed, args.eval_episodes, not args.no_progress_bar,
        command=command,
    )
