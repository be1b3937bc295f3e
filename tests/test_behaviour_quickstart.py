"""The quickstart's results record (``quickstart.json``): what it holds and that a run writes it."""

from __future__ import annotations

import json
import re
import warnings

import numpy as np
import pytest
import torch as th

from sb3_drdt3 import DT, quickstart
from sb3_drdt3 import drdt3 as drdt3_module
from sb3_drdt3.data import TrajectoryBuffer, collect_dataset

ROWS = {
    "behaviour data": {"return": 297.25, "std": 417.5, "normalized": 29.25},
    "DT": {"return": 1000.0, "std": 0.0, "normalized": 100.0},
    "DRDT3": {"return": np.float32(990.5), "std": 12.0, "normalized": None},
}


@pytest.fixture(autouse=True)
def one_thread():
    threads = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(threads)


def test_record_and_writer(tmp_path):
    rng = np.random.default_rng(0)
    rewards = [rng.normal(size=n) for n in (3, 5, 4)]
    buffer = TrajectoryBuffer.from_episodes(
        [dict(observations=rng.normal(size=(len(r), 2)), actions=rng.uniform(-1, 1, (len(r), 1)), rewards=r)
         for r in rewards],
        ref_min_score=-1.0, ref_max_score=2.0,
    )
    record = quickstart.quickstart_record(
        ROWS, command="python -m sb3_drdt3 quickstart --steps 7", commit="abc1234+dirty",
        load_before=(1.5, 1.0, 0.5), load_after=(2.0, 1.5, 1.0), started=0.0, wall_s=329.25,
        dataset="local/x-v0", env_id="Pendulum-v1", buffer=buffer, settings={"steps": 7, "seed": 0},
    )
    path = tmp_path / "quickstart.json"
    quickstart.write_record(path, record)
    assert [p.name for p in tmp_path.iterdir()] == ["quickstart.json"]  # no temporary file left
    saved = json.loads(path.read_text())
    returns = [float(np.sum(r, dtype=np.float32)) for r in rewards]
    assert saved["command"] == "python -m sb3_drdt3 quickstart --steps 7" and saved["commit"] == "abc1234+dirty"
    assert saved["started_at"] == "1970-01-01T00:00:00Z" and saved["wall_s"] == 329.25
    assert saved["loadavg_before"] == [1.5, 1.0, 0.5] and saved["loadavg_after"] == [2.0, 1.5, 1.0]
    assert saved["dataset"] == {"id": "local/x-v0", "env": "Pendulum-v1", "episodes": 3, "steps": 12,
                                "ref_min_score": -1.0, "ref_max_score": 2.0}
    assert saved["behaviour"]["mean_return"] == pytest.approx(np.mean(returns), rel=1e-6)
    assert saved["behaviour"]["std_return"] == pytest.approx(np.std(returns), rel=1e-6)
    assert saved["behaviour"]["best_return"] == pytest.approx(max(returns), rel=1e-6)
    assert saved["results"] == {name: {k: None if v is None else float(v) for k, v in row.items()} for name, row in ROWS.items()}
    assert saved["settings"] == {"steps": 7, "seed": 0}
    assert saved["machine"]["torch"] == th.__version__


def test_commit_names_this_checkout():
    assert re.fullmatch(r"[0-9a-f]{4,40}(\+dirty)?|unknown", quickstart._commit())


def test_main_passes_its_command(monkeypatch):
    seen = {}
    monkeypatch.setattr(quickstart, "run_quickstart", lambda *args, **kwargs: seen.update(args=args, **kwargs))
    quickstart.main(["--steps", "7", "--output", "some dir"])
    assert seen["command"] == "python -m sb3_drdt3 quickstart --steps 7 --output 'some dir'"
    assert seen["args"][2:4] == (7, "some dir")


def test_a_run_writes_its_record(minari_tmp, tmp_path, monkeypatch, capsys):
    """A tiny run on a local Minari dataset (--dataset) writes quickstart.json with the table it printed (the
    behaviour row: the dataset's own mean return).

    On a CPU without bf16 (faked here, so the test means the same on every machine) it trains in fp32 and says
    so once, instead of each model warning that the bf16 it was asked for is missing."""
    monkeypatch.setattr(drdt3_module, "bf16_support", lambda device: (False, "no bf16 on this test CPU"))
    collect_dataset("Pendulum-v1", None, "test/pendulum/random-v0", 300, seed=0)
    out = tmp_path / "qs"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rows = quickstart.run_quickstart(
            "test/pendulum/random-v0", "Pendulum-v1", steps=2, output=str(out), eval_episodes=1, progress_bar=False,
            curve_points=1, curve_episodes=1,
        )
    assert not [w for w in caught if "precision=" in str(w.message)]
    printed = capsys.readouterr().out
    assert "Training precision: fp32 (no bf16 on this test CPU)" in printed
    saved = json.loads((out / "quickstart.json").read_text())
    assert saved["command"] == (
        f"python -m sb3_drdt3 quickstart --dataset test/pendulum/random-v0 --env Pendulum-v1 --steps 2 "
        f"--output {out} --eval-episodes 1"
    )
    assert saved["dataset"]["id"] == "test/pendulum/random-v0" and saved["dataset"]["steps"] == 300
    assert set(saved["results"]) == {"behaviour data", "DT", "DRDT3"}
    for name, row in rows.items():
        assert saved["results"][name]["return"] == pytest.approx(row["return"])
        line = next(line for line in printed.splitlines() if line.startswith(name))  # the printed table's row
        assert f"{row['return']:.1f}" == line[len(name):].split()[0]
    # the behaviour row is the dataset's mean episode return, read here from the Minari dataset itself
    import minari

    returns = [float(np.sum(ep.rewards)) for ep in minari.load_dataset("test/pendulum/random-v0").iterate_episodes()]
    assert saved["results"]["behaviour data"]["return"] == pytest.approx(np.mean(returns), rel=1e-6)
    assert saved["wall_s"] > 0 and saved["settings"]["steps"] == 2 and saved["settings"]["precision"] == "fp32"
    # The warm-up fits the run (the library's 10,000 steps would keep the rate at steps / 10,000 of its value).
    model = DT.load(out / "dt_model.zip")
    assert model.warmup_steps == saved["settings"]["warmup_steps"] == 1
    assert quickstart.quickstart_warmup(1000) == 100 and quickstart.quickstart_warmup(10**6) == 10_000
