"""The run format: ``RUN/run.json`` and ``RUN/predictions.parquet``.

``predictions.parquet`` has one row per scored sample:

========================  ==================================================================
``token``                 the sample token (``Sample.token``)
``trajectory``            (8, 3) planned x, y (metres), heading (radians), ego rear-axle frame,
                          at ``FUTURE_TIMES_S`` (0.5 ... 4.0 s, 2 Hz)
``candidates``            (K, 8, 3) every candidate trajectory, same frame
``candidate_scores``      (K,) the planner's score of each candidate (higher is better)
``boxes``                 predicted 3-D boxes, ego frame: centre (3,), size (l, w, h), yaw,
                          velocity (2,), unified category, detection score
``bev_seg_path``          path (relative to RUN/) of a ``.npy`` float16 (C, H, W) array of BEV
                          segmentation probabilities, classes and grid in ``run.json``; null if none
========================  ==================================================================

``run.json`` records what is needed to repeat the run (model, variant, preset, checkpoint,
seed, steps, device, options, and the environment: package and dependency versions, git
commit, interpreter; :mod:`cmmi_bench.core.provenance`) and its timings.

Examples
--------
>>> import tempfile, numpy as np
>>> run = tempfile.mkdtemp()
>>> p = Prediction("t0", np.zeros((8, 3)))
>>> _ = write_run(run, RunInfo(model="constant-velocity"), [p])
>>> read_predictions(run)["token"].to_list()
['t0']
"""

from __future__ import annotations

import datetime as _dt
import json
import shutil
import tempfile
import weakref
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
from numpy.typing import NDArray

from cmmi_bench import __version__
from cmmi_bench.core import atomic
from cmmi_bench.core.errors import InputError
from cmmi_bench.core.provenance import environment
from cmmi_bench.core.schema import FUTURE_STEPS, polars_schema
from cmmi_bench.core.taxonomy import Category

PREDICTION_FORMAT_VERSION = "1.0.0"
RUN_FILE = "run.json"
PREDICTIONS_FILE = "predictions.parquet"
#: The largest |x|, |y| (m) or |heading| (rad) a planned pose 4 s ahead may have.
MAX_TRAJECTORY_VALUE = 1000.0

_TRAJ = pl.Array(pl.Float64, (FUTURE_STEPS, 3))
PREDICTED_BOX = pl.Struct(
    {
        "center": pl.Array(pl.Float64, 3),
        "size": pl.Array(pl.Float64, 3),
        "yaw": pl.Float64,
        "velocity": pl.Array(pl.Float64, 2),
        "category": pl.String,
        "score": pl.Float64,
    }
)
PREDICTIONS_SCHEMA = polars_schema(
    {
        "token": pl.String,
        "trajectory": _TRAJ,
        "candidates": pl.List(_TRAJ),
        "candidate_scores": pl.List(pl.Float64),
        "boxes": pl.List(PREDICTED_BOX),
        "bev_seg_path": pl.String,
    }
)


@dataclass(frozen=True, slots=True)
class PredictedBox:
    """A detected box in the ego frame: ``center`` (3,) m, ``size`` (l, w, h) m, ``yaw`` rad,
    ``velocity`` (2,) m/s, unified ``category``, detection ``score`` in [0, 1]."""

    center: tuple[float, float, float]
    size: tuple[float, float, float]
    yaw: float
    velocity: tuple[float, float]
    category: Category
    score: float

    def to_row(self) -> dict[str, Any]:
        return {
            "center": list(self.center),
            "size": list(self.size),
            "yaw": float(self.yaw),
            "velocity": list(self.velocity),
            "category": Category(self.category).value,
            "score": float(self.score),
        }


@dataclass(frozen=True, slots=True)
class Prediction:
    """One sample's model output; ``trajectory`` (8, 3), ``candidates`` (K, 8, 3), ``candidate_scores`` (K,)."""

    token: str
    trajectory: NDArray[np.float64]
    candidates: NDArray[np.float64] | None = None
    candidate_scores: NDArray[np.float64] | None = None
    boxes: tuple[PredictedBox, ...] = ()
    bev_seg_path: str | None = None


@dataclass(frozen=True, slots=True)
class RunInfo:
    """The contents of ``run.json``."""

    model: str
    variant: str = "full"
    preset: str | None = None
    checkpoint: str | None = None
    seed: int | None = None
    steps: int | None = None
    device: str = "cpu"
    dataset: str | None = None
    options: dict[str, Any] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    bev_seg: dict[str, Any] | None = None  # classes, grid extent and resolution of the BEV arrays
    package_version: str = __version__
    prediction_format_version: str = PREDICTION_FORMAT_VERSION
    environment: dict[str, Any] = field(default_factory=environment)  # versions, git commit, interpreter
    created_utc: str = field(default_factory=lambda: _dt.datetime.now(_dt.UTC).replace(microsecond=0).isoformat())


def predictions_frame(predictions: Sequence[Prediction]) -> pl.DataFrame:
    """Build the ``predictions.parquet`` table from :class:`Prediction` objects."""
    rows = []
    for p in predictions:
        traj = np.asarray(p.trajectory, dtype=np.float64)
        cands = traj[None] if p.candidates is None else np.asarray(p.candidates, dtype=np.float64)
        scores = np.ones(len(cands)) if p.candidate_scores is None else np.asarray(p.candidate_scores, dtype=np.float64)
        rows.append(
            {
                "token": p.token,
                "trajectory": traj.tolist(),
                "candidates": cands.tolist(),
                "candidate_scores": scores.tolist(),
                "boxes": [b.to_row() for b in p.boxes],
                "bev_seg_path": p.bev_seg_path,
            }
        )
    return pl.DataFrame(rows, schema=PREDICTIONS_SCHEMA)


def frame_to_predictions(frame: pl.DataFrame) -> list[Prediction]:
    """Inverse of :func:`predictions_frame`: the rows of a predictions table as :class:`Prediction`."""
    out = []
    for row in frame.iter_rows(named=True):
        boxes = tuple(
            PredictedBox(
                tuple(b["center"]),
                tuple(b["size"]),
                b["yaw"],
                tuple(b["velocity"]),
                Category(b["category"]),
                b["score"],
            )
            for b in row["boxes"]
        )
        out.append(
            Prediction(
                token=row["token"],
                trajectory=np.asarray(row["trajectory"], dtype=np.float64),
                candidates=np.asarray(row["candidates"], dtype=np.float64).reshape(-1, FUTURE_STEPS, 3),
                candidate_scores=np.asarray(row["candidate_scores"], dtype=np.float64),
                boxes=boxes,
                bev_seg_path=row["bev_seg_path"],
            )
        )
    return out


def write_run(run_dir: str | Path, info: RunInfo, predictions: Sequence[Prediction] | pl.DataFrame) -> Path:
    """Write ``predictions.parquet`` then ``run.json`` (both atomically) into ``run_dir``."""
    run_dir = Path(run_dir)
    frame = predictions if isinstance(predictions, pl.DataFrame) else predictions_frame(predictions)
    check_predictions(frame, run_dir / PREDICTIONS_FILE)
    with atomic.atomic_path(run_dir / PREDICTIONS_FILE) as tmp:
        frame.write_parquet(tmp)
    atomic.write_json(run_dir / RUN_FILE, asdict(info))
    return run_dir


class PredictionWriter:
    """A run folder written as its predictions come, in memory set by :data:`PART_ROWS`, not by the run.

    :meth:`add` collects predictions; every :data:`PART_ROWS` of them are checked
    (:func:`check_predictions`, tokens unique across the run) and written to a temporary part
    file beside the run; :meth:`finish` joins the parts into ``predictions.parquet`` (streamed,
    in order) and writes ``run.json``, as :func:`write_run` does for a list. :attr:`rows` counts
    the predictions added. The part files of a run that fails are removed when the writer is (or
    on leaving its ``with`` block).

    Examples
    --------
    >>> import tempfile, numpy as np
    >>> run = tempfile.mkdtemp()
    >>> with PredictionWriter(run) as writer:
    ...     writer.add([Prediction(f"t{i}", np.zeros((8, 3))) for i in range(3)])
    ...     _ = writer.finish(RunInfo(model="constant-velocity"))
    >>> read_predictions(run)["token"].to_list(), writer.rows
    (['t0', 't1', 't2'], 3)
    """

    #: Predictions per part file.
    PART_ROWS = 2048

    def __init__(self, run_dir: str | Path) -> None:
        self.run_dir = Path(run_dir)
        self.rows = 0
        self._pending: list[Prediction] = []
        self._parts: list[Path] = []
        self._tokens: set[str] = set()
        self._folder: Path | None = None
        self._cleanup: Callable[[], object] | None = None  # a weakref.finalize

    def __enter__(self) -> PredictionWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self._discard()

    def add(self, predictions: Sequence[Prediction]) -> None:
        """Collect predictions (counted in :attr:`rows`); a full part is checked and written at once."""
        self._pending.extend(predictions)
        self.rows += len(predictions)  # counted when added: the run's timings read it before finish
        while len(self._pending) >= self.PART_ROWS:
            self._flush(self._pending[: self.PART_ROWS])
            self._pending = self._pending[self.PART_ROWS :]

    def finish(self, info: RunInfo) -> Path:
        """Write ``predictions.parquet`` (every prediction added, in order) then ``run.json``; returns
        the run folder."""
        if self._pending or not self._parts:
            self._flush(self._pending)
            self._pending = []
        with atomic.atomic_path(self.run_dir / PREDICTIONS_FILE) as tmp:
            pl.scan_parquet(self._parts).sink_parquet(tmp)
        atomic.write_json(self.run_dir / RUN_FILE, asdict(info))
        self._discard()
        return self.run_dir

    def _flush(self, predictions: Sequence[Prediction]) -> None:
        frame = predictions_frame(predictions)
        check_predictions(frame, self.run_dir / PREDICTIONS_FILE)
        tokens = frame["token"].to_list()
        repeated = next((t for t in tokens if t in self._tokens), None)
        if repeated is not None:
            raise InputError(
                self.run_dir / PREDICTIONS_FILE, "token", "unique tokens", record=repeated, got="a duplicate"
            )
        self._tokens.update(tokens)
        if self._folder is None:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            self._folder = Path(tempfile.mkdtemp(prefix=".predictions-", dir=self.run_dir))
            self._cleanup = weakref.finalize(self, shutil.rmtree, self._folder, ignore_errors=True)
        part = self._folder / f"part-{len(self._parts):06d}.parquet"
        frame.write_parquet(part)
        self._parts.append(part)

    def _discard(self) -> None:
        if self._cleanup is not None:
            self._cleanup()  # removes the part files, once
        self._folder, self._cleanup, self._parts = None, None, []


def check_predictions(frame: pl.DataFrame, path: str | Path) -> None:
    """Raise :class:`InputError` naming ``path``, the token and the field for malformed rows."""
    for name, dtype in PREDICTIONS_SCHEMA.items():
        if name not in frame.columns:
            raise InputError(path, name, f"a column {name!r} of type {dtype}")
        if frame.schema[name] != dtype:
            raise InputError(path, name, f"type {dtype}", got=str(frame.schema[name]))
    dup = frame["token"].is_duplicated()
    if dup.any():
        raise InputError(path, "token", "unique tokens", record=frame["token"].filter(dup)[0], got="a duplicate")
    traj = frame["trajectory"].to_numpy()
    bad = ~np.isfinite(traj.reshape(len(traj), -1)).all(axis=1) if len(traj) else np.zeros(0, bool)
    if bad.any():
        raise InputError(
            path, "trajectory", "finite (8, 3) poses", record=frame["token"][int(np.argmax(bad))], got="NaN or inf"
        )
    far = (np.abs(traj.reshape(len(traj), -1)) > MAX_TRAJECTORY_VALUE).any(axis=1) if len(traj) else np.zeros(0, bool)
    # no vehicle covers a kilometre in 4 s: such numbers are a corrupted file, and they break the roll-out's geometry
    if far.any():
        raise InputError(
            path,
            "trajectory",
            f"poses within {MAX_TRAJECTORY_VALUE:g} m (and rad) of the ego",
            record=frame["token"][int(np.argmax(far))],
            got=str(np.abs(traj[int(np.argmax(far))]).max()),
        )
    n_cand = frame["candidates"].list.len()
    n_score = frame["candidate_scores"].list.len()
    mismatch = (n_cand != n_score).to_numpy()
    if mismatch.any():
        raise InputError(
            path, "candidate_scores", "one score per candidate", record=frame["token"][int(np.argmax(mismatch))]
        )


def read_predictions(path: str | Path) -> pl.DataFrame:
    """Read and check ``predictions.parquet`` (or the run folder that holds it)."""
    path = Path(path)
    if path.is_dir():
        path = path / PREDICTIONS_FILE
    try:
        frame = pl.read_parquet(path)
    except FileNotFoundError:
        raise InputError(path, None, "an existing predictions.parquet") from None
    except Exception as exc:  # corrupt or truncated Parquet
        raise InputError(path, None, "a readable Parquet file", got=f"{type(exc).__name__}: {exc}"[:200]) from None
    check_predictions(frame, path)
    return frame


def read_run(run_dir: str | Path) -> dict[str, Any]:
    """Read ``run.json`` of a run folder."""
    path = Path(run_dir)
    if path.is_dir():
        path = path / RUN_FILE
    try:
        run: dict[str, Any] = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(path, None, "an existing run.json") from None
    except json.JSONDecodeError as exc:
        raise InputError(path, None, "valid JSON", got=str(exc)) from None
    return run
