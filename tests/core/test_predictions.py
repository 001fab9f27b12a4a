"""The run format: predictions round-trip, malformed predictions are named errors."""

from pathlib import Path

import numpy as np
import polars as pl
import pytest

from cmmi_bench.core.errors import InputError
from cmmi_bench.core.predictions import (
    PredictedBox,
    Prediction,
    PredictionWriter,
    RunInfo,
    frame_to_predictions,
    predictions_frame,
    read_predictions,
    read_run,
    write_run,
)


def _predictions():
    rng = np.random.default_rng(0)
    box = PredictedBox((1.0, 2.0, 0.5), (4.0, 2.0, 1.5), 0.3, (1.0, 0.0), "car", 0.9)
    return [
        Prediction("a", rng.normal(size=(8, 3)), rng.normal(size=(5, 8, 3)), rng.random(5), (box,), "bev/a.npy"),
        Prediction("b", rng.normal(size=(8, 3))),
    ]


def test_round_trip(tmp_path):
    preds = _predictions()
    write_run(tmp_path, RunInfo(model="cmmi", seed=3, steps=5), preds)
    back = frame_to_predictions(read_predictions(tmp_path))
    assert [p.token for p in back] == ["a", "b"]
    np.testing.assert_array_equal(back[0].candidates, preds[0].candidates)
    np.testing.assert_array_equal(back[1].candidates, preds[1].trajectory[None])  # one candidate: the plan
    assert back[0].boxes == preds[0].boxes and back[0].bev_seg_path == "bev/a.npy"
    run = read_run(tmp_path)
    assert run["model"] == "cmmi" and run["seed"] == 3 and run["prediction_format_version"]


def test_non_finite_trajectory_names_token_and_field(tmp_path):
    preds = _predictions()
    bad = preds[1].trajectory.copy()
    bad[3, 1] = np.nan
    preds[1] = Prediction("b", bad)
    with pytest.raises(InputError, match=r"record 'b'.*field 'trajectory'"):
        write_run(tmp_path, RunInfo(model="x"), preds)
    assert not (tmp_path / "predictions.parquet").exists()


def test_duplicate_tokens_and_wrong_types(tmp_path):
    frame = predictions_frame(_predictions())
    with pytest.raises(InputError, match="unique tokens"):
        write_run(tmp_path, RunInfo(model="x"), pl.concat([frame, frame]))
    frame.with_columns(pl.col("trajectory").cast(pl.List(pl.List(pl.Float64)))).write_parquet(
        tmp_path / "predictions.parquet"
    )
    with pytest.raises(InputError, match="field 'trajectory'"):
        read_predictions(tmp_path)
    (tmp_path / "predictions.parquet").write_bytes(b"PAR1 truncated")
    with pytest.raises(InputError, match="readable Parquet"):
        read_predictions(tmp_path)


def test_run_json_records_the_environment(tmp_path):
    import subprocess
    from importlib.metadata import version

    write_run(tmp_path, RunInfo(model="constant-velocity", seed=3), [Prediction("t0", np.zeros((8, 3)))])
    env = read_run(tmp_path)["environment"]
    assert env["dependencies"]["numpy"] == version("numpy") and env["dependencies"]["torch"] == version("torch")
    # the tests run from a git checkout (CI clones one): the commit is the checkout's HEAD
    head = subprocess.run(
        ["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=Path(__file__).parent
    ).stdout.strip()
    assert env["git_commit"] == head and isinstance(env["git_dirty"], bool)


def _many(n):
    rng = np.random.default_rng(1)
    box = PredictedBox((1.0, 2.0, 0.5), (4.0, 2.0, 1.5), 0.3, (1.0, 0.0), "car", 0.9)
    return [
        Prediction(f"t{i:03d}", rng.normal(size=(8, 3)), rng.normal(size=(3, 8, 3)), rng.random(3), (box,) * (i % 3))
        for i in range(n)
    ]


def test_the_streamed_run_equals_the_written_one(tmp_path, monkeypatch):
    monkeypatch.setattr(PredictionWriter, "PART_ROWS", 7)  # 50 predictions: 8 part files
    preds = _many(50)
    write_run(tmp_path / "whole", RunInfo(model="cmmi"), preds)
    writer = PredictionWriter(tmp_path / "streamed")
    for start in range(0, 50, 4):
        writer.add(preds[start : start + 4])
    assert writer.rows == 50  # counted as they come, written or not
    writer.finish(RunInfo(model="cmmi"))
    assert read_predictions(tmp_path / "streamed").equals(read_predictions(tmp_path / "whole"))
    assert sorted(p.name for p in (tmp_path / "streamed").iterdir()) == ["predictions.parquet", "run.json"]


def test_the_streamed_run_checks_every_part_and_leaves_nothing_when_it_fails(tmp_path, monkeypatch):
    monkeypatch.setattr(PredictionWriter, "PART_ROWS", 4)
    preds = _many(10)
    with pytest.raises(InputError, match="unique tokens"):
        with PredictionWriter(tmp_path) as writer:
            writer.add(preds)
            writer.add(preds[:1])  # a token of the first part again
            writer.finish(RunInfo(model="cmmi"))
    assert list(tmp_path.iterdir()) == []
    writer = PredictionWriter(tmp_path)  # without a with block: the parts go with the writer
    writer.add(preds)
    assert len(list(tmp_path.iterdir())) == 1
    del writer
    assert list(tmp_path.iterdir()) == []


def test_a_streamed_run_without_predictions(tmp_path):
    PredictionWriter(tmp_path).finish(RunInfo(model="cmmi"))
    assert read_predictions(tmp_path).height == 0


def test_the_writer_counts_every_prediction_added_before_it_finishes(tmp_path):
    # the run's timings read the count before finish: predictions short of a part count too
    writer = PredictionWriter(tmp_path / "run")
    writer.add([Prediction(f"t{i}", np.zeros((8, 3))) for i in range(3)])
    assert writer.rows == 3
    writer.add([Prediction("t3", np.zeros((8, 3)))])
    assert writer.rows == 4
    writer.finish(RunInfo(model="constant-velocity"))
    assert writer.rows == 4 and read_predictions(tmp_path / "run").height == 4
