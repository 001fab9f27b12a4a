"""Which evaluator input is a model run: ``RUN/`` or its ``predictions.parquet``.

The detection evaluators read their devkits' own files (a nuScenes results JSON, av2 feather or
Parquet tables) and, with a converted dataset as the ground truth, a run of this toolkit. This
module tells the two apart without the run format's readers (they load the sample schema and
shapely), so that an evaluator given its own files starts without them.
"""

from __future__ import annotations

from pathlib import Path

import polars as pl

#: The columns that make a Parquet file a run's predictions (:mod:`cmmi_bench.core.predictions`).
RUN_COLUMNS = frozenset({"token", "boxes"})


def run_predictions_file(pred: Path) -> Path | None:
    """The run predictions ``pred`` names, or ``None`` when it is an evaluator's own file.

    A folder is a run folder: its ``predictions.parquet`` (which need not exist: reading it then
    says what is missing). A ``.parquet`` file is a run's predictions unless its schema lacks the
    run format's ``token`` and ``boxes`` columns (av2's detection tables have neither); one whose
    schema cannot be read is taken for a run's, so that the run reader names what is wrong with
    it. Any other file is ``None``.

    Examples
    --------
    >>> import tempfile
    >>> folder = Path(tempfile.mkdtemp())
    >>> run_predictions_file(folder).name, run_predictions_file(folder / "results.json")
    ('predictions.parquet', None)
    >>> pl.DataFrame({"log_id": ["log"], "score": [0.5]}).write_parquet(folder / "dts.parquet")
    >>> run_predictions_file(folder / "dts.parquet") is None
    True
    """
    if pred.is_dir():
        from cmmi_bench.core.predictions import PREDICTIONS_FILE  # a run: its readers are needed next anyway

        return pred / PREDICTIONS_FILE
    if pred.suffix != ".parquet":
        return None
    try:
        columns = pl.read_parquet_schema(pred)
    except Exception:  # missing, truncated or not Parquet: the run reader names the problem
        return pred
    return pred if RUN_COLUMNS <= set(columns) else None
