"""The d3rlpy peers of the score benchmarks: ``peers/d3rlpy_dt.py`` run in d3rlpy's own venv on the
same data exported as a D4RL-layout npz (``peers/export.py``)."""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

from common import DATASETS, NORMALIZATION, PEER_PYTHON, ROOT


def run_d3rlpy(spec: dict, eval_every: int | None = None) -> dict:
    """Train and evaluate ``spec["algo"]`` (``d3rlpy_dt``, ``d3rlpy_td3bc``, ``d3rlpy_iql``) in a subprocess.

    :param eval_every: also evaluate every this many steps (the record's ``curve``); ``None``: at the end only.
    :return: the peer's JSON record (``returns``, ``lengths``, timings...) with ``normalization``.
    """
    sys.path.insert(0, str(ROOT / "peers"))
    from export import export

    if not PEER_PYTHON.exists():
        raise RuntimeError(f"{PEER_PYTHON} missing: see benchmarks/README.md to create d3rlpy's venv")
    npz = export(DATASETS[spec["dataset"]])
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "out.json"
        cmd = [
            str(PEER_PYTHON), str(ROOT / "peers" / "d3rlpy_dt.py"), "--mode", "score",
            "--algo", spec["algo"].removeprefix("d3rlpy_"), "--npz", str(npz), "--out", str(out),
            "--steps", str(spec["steps"]), "--batch-size", str(spec["batch_size"]), "--seed", str(spec["seed"]),
            "--eval-episodes", str(spec["eval_episodes"]), "--eval-seed", str(spec["eval_seed"]),
            *(["--eval-every", str(eval_every)] if eval_every is not None else []),
            "--target-return", str(spec["target_return"]),
            "--context-len", str(spec["context_len"]), "--learning-rate", str(spec["learning_rate"]),
            "--warmup-steps", str(spec["warmup_steps"]), "--threads", str(spec["threads"]),
            *(["--n-heads", str(spec["n_heads"])] if "n_heads" in spec else []),  # DT's size = ours
        ]
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp)  # d3rlpy_logs/ lands in tmp
        if proc.returncode != 0:
            raise RuntimeError(f"d3rlpy peer failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
        return {**json.loads(out.read_text()), "normalization": NORMALIZATION}
