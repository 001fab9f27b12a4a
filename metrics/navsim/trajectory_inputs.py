"""Agent trajectories for NAVSIM scoring from the three file formats users hold.

* ``predictions.parquet`` (or its run folder): :func:`cmmi_bench.core.predictions.read_predictions`;
* JSON ``{token: [[x, y, heading] x 8]}``: poses at 0.5 ... 4.0 s in the ego rear-axle frame
  at t0 (x forward, y left, metres; heading radians, CCW);
* a NAVSIM submission pickle (``navsim/planning/script/run_create_submission_pickle.py``):
  ``{"team_name", "authors", "email", "institution", "country / region", "predictions":
  [{token: Trajectory}]}``, each ``navsim.common.dataclasses.Trajectory`` holding ``poses``
  (8, 3) (float32 in practice) and ``trajectory_sampling`` (nuPlan ``TrajectorySampling``,
  4 s at 0.5 s); read with :mod:`.metric_cache_pickle` (only those two classes, NumPy arrays
  and builtins), several prediction dicts merged.

Files ending in ``.json`` are JSON, ``.pkl`` / ``.pickle`` submissions, anything else a run.

Examples
--------
>>> import json, os, tempfile
>>> path = os.path.join(tempfile.mkdtemp(), "preds.json")
>>> _ = open(path, "w").write(json.dumps({"tok": [[0.5 * k, 0.0, 0.0] for k in range(1, 9)]}))
>>> read_trajectories(path)["tok"].shape
(8, 3)
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cmmi_bench.core.errors import InputError
from cmmi_bench.core.predictions import read_predictions
from cmmi_bench.metrics.navsim.metric_cache_pickle import SUBMISSION_CLASSES, is_record, unpickle

POSES = (8, 3)


def _poses(path: Path, token: str, field: str, value: Any) -> NDArray[np.float64]:
    try:
        poses = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(
            path, field, "(8, 3) numbers: x, y, heading at 0.5 ... 4.0 s", record=token, got=type(value).__name__
        ) from None
    if poses.shape != POSES or not np.isfinite(poses).all():
        got = f"shape {poses.shape}" if poses.shape != POSES else "NaN or inf"
        raise InputError(path, field, "(8, 3) finite x, y, heading at 0.5 ... 4.0 s", record=token, got=got)
    return poses


def _from_json(path: Path) -> dict[str, NDArray[np.float64]]:
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(path, None, "an existing JSON file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(path, None, "valid JSON", got=str(exc)[:200]) from None
    if not isinstance(data, dict) or not data:
        raise InputError(path, None, "a non-empty JSON object {token: [[x, y, heading] x 8]}", got=type(data).__name__)
    return {str(token): _poses(path, str(token), "trajectory", poses) for token, poses in data.items()}


def _from_submission(path: Path) -> dict[str, NDArray[np.float64]]:
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise InputError(path, None, "an existing submission pickle") from None
    submission = unpickle(data, str(path), SUBMISSION_CLASSES)
    groups = submission.get("predictions") if isinstance(submission, dict) else None
    if not isinstance(groups, list) or not all(isinstance(g, dict) for g in groups):
        raise InputError(
            path, "predictions", "a NAVSIM submission dict whose 'predictions' is a list of {token: Trajectory}"
        )
    out: dict[str, NDArray[np.float64]] = {}
    for group in groups:
        for token, trajectory in group.items():
            if not isinstance(token, str) or not is_record(trajectory, "Trajectory"):
                raise InputError(
                    path,
                    "predictions",
                    "navsim Trajectory objects keyed by token",
                    record=str(token),
                    got=type(trajectory).__name__,
                )
            sampling = trajectory.state.get("trajectory_sampling")
            if is_record(sampling, "TrajectorySampling"):
                interval, horizon = sampling.state.get("interval_length"), sampling.state.get("time_horizon")
                if not (
                    isinstance(interval, (int, float))
                    and isinstance(horizon, (int, float))
                    and np.isclose(interval, 0.5)
                    and np.isclose(horizon, 4.0)
                ):
                    raise InputError(
                        path,
                        "trajectory_sampling",
                        "8 poses at 0.5 s over 4 s",
                        record=token,
                        got=f"interval {interval}, horizon {horizon}",
                    )
            out[token] = _poses(path, token, "poses", trajectory.state.get("poses"))
    if not out:
        raise InputError(path, "predictions", "at least one trajectory")
    return out


def read_trajectories(path: str | Path) -> dict[str, NDArray[np.float64]]:
    """token -> (8, 3) agent poses (ego rear-axle frame at t0) from a run, a JSON file or a submission pickle.

    Raises
    ------
    InputError
        Naming the file, the token and the field when a trajectory is not 8 finite poses, a
        pickle references any class besides navsim's ``Trajectory`` and nuPlan's
        ``TrajectorySampling``, or the file is unreadable.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".json":
        return _from_json(path)
    if suffix in (".pkl", ".pickle"):
        return _from_submission(path)
    frame = read_predictions(path)
    if frame["trajectory"].null_count():
        raise InputError(
            path,
            "trajectory",
            "a trajectory for every token",
            record=frame.filter(frame["trajectory"].is_null())["token"][0],
        )
    return dict(zip(frame["token"].to_list(), frame["trajectory"].to_numpy().reshape(-1, *POSES).astype(np.float64)))
