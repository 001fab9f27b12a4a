"""NAVSIM's own scoring of a metric cache folder and a predictions file; runs inside a navsim oracle venv.

Usage (from the repository root)::

    .venv-navsim-v1-oracle/bin/python tests/tools/navsim_official_runner.py \
        submission PREDICTIONS SUBMISSION
    .venv-navsim-v2-oracle/bin/python tests/tools/navsim_official_runner.py \
        one-stage CACHE PREDICTIONS OUT [OVERRIDE ...]

``PREDICTIONS`` is ``{token: [[x, y, heading] x 8]}`` (ego rear-axle frame, 0.5 ... 4.0 s), the
file ``cmmi-bench eval navsim --pred`` reads.

``submission`` writes what navsim v1.1's ``run_pdm_score_from_submission.py`` reads: a pickle of
``{"predictions": [{token: Trajectory}]}`` (float64 poses), so that script runs as released::

    python <navsim>/navsim/planning/script/run_pdm_score_from_submission.py train_test_split=navtest \\
        metric_cache_path=CACHE submission_file_path=SUBMISSION output_dir=OUT

``one-stage`` runs navsim v2's ``run_pdm_score_one_stage.main`` (its ``@hydra.main``, its config
``default_run_pdm_score``) on the command line's overrides: start-up, logging, the worker, the token
dispatch, per-log ``run_pdm_score`` (simulator, scorer, log-replay traffic agents, each metric cache
loaded and scored by ``pdm_score``), ``infer_start_adjacent_mapping``, ``create_scene_aggregators``,
``compute_final_scores`` and its CSV. Two things of that script need inputs a metric cache and a
predictions file do not have, and are stood in for: its ``SceneLoader`` (OpenScene logs, absent for
scenes that exist only as metric caches) by :class:`MetricCacheScenes`, which lists the tokens of the
metric cache folder by log folder, and the agent by :class:`PredictionsAgent`, which returns the
predictions file's trajectory of each token. Overrides given: ``worker=sequential`` (one process; the
default is a Ray cluster), the ``navtest`` split with its scene filter's token and log lists cleared
(the stand-in scene loader serves every cached scene), and ``OUT`` as ``output_dir``; more
``OVERRIDE`` arguments are passed on. The environment variables navsim's configs read
(``OPENSCENE_DATA_ROOT``, ``NUPLAN_MAPS_ROOT``, ``NAVSIM_EXP_ROOT``) must be set, to any folder.

Both scripts write ``OUT/<timestamp>.csv``: one row per token (the official column names) and an
average row.
"""

from __future__ import annotations

import json
import pickle
import sys
from pathlib import Path
from typing import Any

import numpy as np


def _predictions(path: str) -> dict[str, np.ndarray]:
    return {token: np.asarray(poses, dtype=np.float64) for token, poses in json.loads(Path(path).read_text()).items()}


def write_submission(predictions: str, submission: str) -> None:
    from navsim.common.dataclasses import Trajectory

    trajectories = {token: Trajectory(poses) for token, poses in _predictions(predictions).items()}
    with open(submission, "wb") as f:
        pickle.dump({"predictions": [trajectories]}, f)


class MetricCacheScenes:
    """Stands in for navsim's ``SceneLoader``: the scenes of the metric cache folder given as ``data_path``.

    Tokens are grouped by their log folder (``<log>/<type>/<token>/metric_cache.pkl``, as
    ``MetricCacheLoader`` lists them from the folder's metadata CSV); a scene filter's token list
    (set by ``run_pdm_score`` per worker) keeps only those. The agent input of a token is the token.
    """

    def __init__(self, data_path: Path, scene_filter: Any, sensor_config: Any, **_: Any) -> None:
        from navsim.common.dataloader import MetricCacheLoader

        wanted = None if scene_filter.tokens is None else set(scene_filter.tokens)
        self._logs: dict[str, list[str]] = {}
        for token, path in MetricCacheLoader(Path(data_path)).metric_cache_paths.items():
            if wanted is None or token in wanted:
                self._logs.setdefault(Path(path).parts[-4], []).append(token)

    @property
    def tokens(self) -> list[str]:
        return [token for tokens in self._logs.values() for token in tokens]

    def get_tokens_list_per_log(self) -> dict[str, list[str]]:
        return {log: list(tokens) for log, tokens in self._logs.items()}

    def get_agent_input_from_token(self, token: str) -> str:
        return token


def _predictions_agent() -> type:
    from navsim.agents.abstract_agent import AbstractAgent
    from navsim.common.dataclasses import SensorConfig, Trajectory

    class PredictionsAgent(AbstractAgent):
        """The trajectory of each token read from a predictions file (stands in for a driving agent)."""

        requires_scene = False

        def __init__(self, predictions_file: str, trajectory_sampling: Any) -> None:
            super().__init__(trajectory_sampling)
            self._predictions = _predictions(predictions_file)

        def name(self) -> str:
            return "predictions-file"

        def initialize(self) -> None:
            pass

        def get_sensor_config(self) -> Any:
            return SensorConfig.build_no_sensors()

        def compute_trajectory(self, agent_input: Any) -> Any:
            return Trajectory(self._predictions[agent_input], self._trajectory_sampling)

    return PredictionsAgent


def run_one_stage(cache: str, predictions: str, out: str, overrides: list[str]) -> None:
    import navsim.planning.script.run_pdm_score_one_stage as one_stage

    global PredictionsAgent
    PredictionsAgent = _predictions_agent()
    one_stage.SceneLoader = MetricCacheScenes
    sys.argv = [
        one_stage.__file__,
        "worker=sequential",
        "train_test_split=navtest",
        "train_test_split.scene_filter.tokens=null",
        "train_test_split.scene_filter.log_names=null",
        f"metric_cache_path={cache}",
        f"navsim_log_path={cache}",
        f"agent._target_={__name__}.PredictionsAgent",
        f"+agent.predictions_file={predictions}",
        f"output_dir={out}",
        *overrides,
    ]
    one_stage.main()


#: Set by :func:`run_one_stage` (the class derives from navsim's agent interface, importable only
#: there); Hydra instantiates it by this module's name.
PredictionsAgent: type | None = None


def main(argv: list[str]) -> None:
    command, *args = argv
    if command == "submission" and len(args) == 2:
        write_submission(*args)
    elif command == "one-stage" and len(args) >= 3:
        run_one_stage(args[0], args[1], args[2], args[3:])
    else:
        sys.exit(__doc__)


if __name__ == "__main__":
    main(sys.argv[1:])
