"""nuScenes open-loop planning (L2, collision, intersection) in the published conventions."""

from __future__ import annotations

import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from cmmi_bench.core.errors import InputError
from cmmi_bench.core.metric_report import MetricReport
from cmmi_bench.evaluation.result import Evaluation
from cmmi_bench.metrics import open_loop
from cmmi_bench.metrics.protocols import Convention

#: The ``.npz`` member (and ``inputs.road_mask`` value) of each convention's road test.
OPEN_LOOP_ROAD_KEY = {open_loop.RoadTest.BOUNDARY_BOX_HIT: "boundary", open_loop.RoadTest.OFF_DRIVABLE: "drivable"}


def nuscenes_open_loop(
    convention: Convention,
    *,
    arrays: Path | None = None,
    data: Path | None = None,
    pred: Path | None = None,
) -> Evaluation[open_loop.OpenLoopResult]:
    """nuScenes open-loop L2 / collision / intersection in one of the published conventions.

    Parameters
    ----------
    convention
        Whose indexing and aggregation (UniAD, ST-P3, VAD, BEV-Planner, OmniDrive).
    arrays
        ``FILE.npz`` with ``pred`` and ``gt`` (N, 6, 2) waypoints (ego frame, x forward, y left,
        metres) and optional ``gt_valid`` (N, 6), ``occupancy`` (N, 6, H, W) and the convention's
        road mask (N, H, W). Exclusive with ``data``.
    data
        A converted dataset: the GT future, the agents' future boxes and the road masks are
        rasterised from it.
    pred
        With ``data``: a run folder or its ``predictions.parquet``; ``None`` scores the logged expert.

    Returns
    -------
    Evaluation
        Report ``nuscenes-open-loop`` (version: the convention), one row per sample.

    Raises
    ------
    ValueError
        Neither or both of ``arrays`` and ``data``, or ``pred`` without ``data``.
    InputError
        Unreadable or mis-shaped inputs, naming the file and the field.

    Examples
    --------
    Two samples' waypoints as arrays, the second 1 m off at every step:

    >>> import tempfile, pathlib
    >>> gt = np.cumsum(np.full((2, 6, 2), [2.0, 0.0]), axis=1)
    >>> pred = gt + np.array([[0.0, 0.0], [0.0, 1.0]])[:, None, :]
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "arrays.npz"
    >>> np.savez(path, pred=pred, gt=gt)
    >>> evaluation = nuscenes_open_loop(Convention.UNIAD, arrays=path)
    >>> evaluation.report.summary["l2_avg"], evaluation.per_sample.height
    (0.5, 2)
    """
    spec = open_loop.convention_spec(convention)
    if (arrays is None) == (data is None):
        raise ValueError("pass arrays or data, exactly one of them")
    if data is not None:
        result, inputs = _open_loop_from_dataset(data, pred, convention)
    else:
        if pred is not None:
            raise ValueError("pred needs data (a converted dataset)")
        assert arrays is not None
        result, inputs = _open_loop_from_arrays(arrays, convention, OPEN_LOOP_ROAD_KEY.get(spec.road_test))
    report = MetricReport(
        protocol="nuscenes-open-loop",
        protocol_version=convention.value,
        inputs=inputs | {"samples": len(result.counted), "samples_counted": int(result.counted.sum())},
        summary=result.summary(),
        extra={
            "units": "l2 in metres; collision and intersection in percent",
            "grid": {"size": spec.grid_size, "resolution_m": spec.resolution_m, "layout": spec.layout.value},
            "aggregation": spec.aggregation.value,
            "ego_box_m": {
                "length": spec.ego_length_m,
                "width": spec.ego_width_m,
                "offset": spec.ego_offset_m,
                "yawed": spec.yawed,
            },
        },
    )
    return Evaluation(report, pl.DataFrame(result.per_sample()), result)


def _npz_array(arrays: Any, key: str, dtype: type | None = None) -> np.ndarray | None:
    if key not in arrays.files:
        return None
    member: np.ndarray = arrays[key] if dtype is None else arrays[key].astype(dtype)
    return member


def _open_loop_from_arrays(
    arrays: Path, convention: Convention, road_key: str | None
) -> tuple[open_loop.OpenLoopResult, dict[str, Any]]:
    try:
        npz = np.load(arrays)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise InputError(arrays, None, "an .npz archive", got=str(exc)) from None
    with npz:
        for key in ("pred", "gt"):
            if key not in npz.files:
                raise InputError(arrays, key, "an (N, 6, 2) array")
        try:  # members are read lazily: a damaged member surfaces here
            valid, occupancy = _npz_array(npz, "gt_valid", bool), _npz_array(npz, "occupancy", bool)
            road = None if road_key is None else _npz_array(npz, road_key, bool)
            pred, gt = npz["pred"].astype(np.float64), npz["gt"].astype(np.float64)
        except (OSError, ValueError, TypeError, EOFError, zipfile.BadZipFile) as exc:
            raise InputError(arrays, None, "an .npz archive of numeric arrays", got=str(exc)) from None
    try:
        result = open_loop.evaluate_open_loop(pred, gt, valid, occupancy=occupancy, road=road, convention=convention)
    except ValueError as exc:
        raise InputError(
            arrays, None, "arrays shaped as `cmmi-bench eval nuscenes-plan --help` describes", got=str(exc)
        ) from None
    inputs = {
        "arrays": str(arrays),
        "gt_valid": valid is not None,
        "occupancy": occupancy is not None,
        "road_mask": road_key if road is not None else None,
    }
    return result, inputs


def _open_loop_from_dataset(
    data: Path, pred: Path | None, convention: Convention
) -> tuple[open_loop.OpenLoopResult, dict[str, Any]]:
    # the store, the predictions, the rasteriser and the map (shapely): for a dataset only
    from cmmi_bench.core.predictions import PREDICTIONS_FILE, read_predictions
    from cmmi_bench.core.store import Dataset
    from cmmi_bench.metrics import open_loop_inputs

    dataset = Dataset(data)
    predictions_path = None if pred is None else (pred / PREDICTIONS_FILE if pred.is_dir() else pred)
    predictions = None if predictions_path is None else read_predictions(predictions_path)
    parts = [
        open_loop.evaluate_open_loop(
            chunk.pred, chunk.gt, chunk.gt_valid, occupancy=chunk.occupancy, road=chunk.road, convention=convention
        )
        for chunk in open_loop_inputs.iter_open_loop_arrays(
            dataset, predictions, convention, source=str(predictions_path)
        )
    ]
    if not parts:
        raise InputError(data if predictions_path is None else predictions_path, "token", "at least one sample")
    spec = open_loop.convention_spec(convention)
    inputs = {
        "data": str(data),
        "pred": "expert (logged ego future)" if predictions_path is None else str(predictions_path),
        "gt_valid": True,
        "occupancy": "agents' future boxes, rasterised here",
        "road_mask": OPEN_LOOP_ROAD_KEY.get(spec.road_test),
    }
    return open_loop.OpenLoopResult.concatenate(parts), inputs
