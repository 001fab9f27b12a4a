"""NAVSIM's curation of a converted dataset: ``cmmi-bench convert synthetic OUT --curate navsim``.

NAVSIM builds navtrain and navtest by dropping two kinds of scenes: those a constant-velocity
agent already drives well (PDMS at or above 0.8, trivial) and those its logged human driver
does not (PDMS below 0.8). :func:`curate_navsim` applies that rule to the NAVSIM scenes of a
converted dataset (every sample with 1.5 s of history and 4 s of future,
:func:`~cmmi_bench.core.scenes.navtest_tokens`) with this toolkit's NAVSIM scorer: v1.1 PDMS,
EP normalised by PDM-Closed planned per scene, the functions ``eval navsim --data`` runs
(:func:`~cmmi_bench.metrics.navsim.dataset.load_inputs`,
:func:`~cmmi_bench.metrics.navsim.pdm_closed.plan_pdm_closed`,
:func:`~cmmi_bench.metrics.navsim.pipeline.score_trajectories`), so that ``eval navsim``
on the curated dataset scores exactly the scenes kept and gives the same per-scene scores.

The scenes are scored one log (``scene_token``: a synthetic scene's ~40 samples) at a time,
so memory stays bounded by one log whatever the dataset's size, and logs can be scored in
worker processes. The result is written into the dataset (:func:`~cmmi_bench.core.store.resplit`):

* a kept NAVSIM scene's sample gets the curated name of its split (``train`` -> ``navtrain``,
  ``val`` -> ``navtest``), every other sample that name plus ``-context``: it is still read as
  the history and future of the scenes around it, and is never a NAVSIM scene itself;
* the manifest's ``curation`` records the rule, the scorer, the counts per curated split and
  in all (NAVSIM scenes, dropped as trivial, dropped because the expert fails, kept; the
  three add up) and the mean PDMS of constant velocity, the logged expert and PDM-Closed on
  the kept scenes.

Examples
--------
>>> import tempfile
>>> from cmmi_bench.synth.adapter import generate_dataset
>>> from cmmi_bench.synth.world import SynthConfig
>>> root = tempfile.mkdtemp()
>>> _ = generate_dataset(root, 1, seed=2, config=SynthConfig(duration_s=3.0, sensors=False), progress=False)
>>> record = curate_navsim(root)
>>> counts = record["counts"]["all"]
>>> counts["scenes"] == counts["dropped_trivial"] + counts["dropped_expert_fails"] + counts["kept"]
True
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np
import polars as pl
from numpy.typing import NDArray
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from cmmi_bench.core.errors import InputError
from cmmi_bench.core.executors import Executor, LocalExecutor
from cmmi_bench.core.geometry import se2_to_frame
from cmmi_bench.core.scenes import navtest_tokens
from cmmi_bench.core.schema import CONTEXT_SPLIT_SUFFIX, FUTURE_TIMES_S
from cmmi_bench.core.store import MANIFEST_FILE, Dataset, resplit
from cmmi_bench.metrics.navsim.dataset import load_inputs
from cmmi_bench.metrics.navsim.pdm_closed import PlannerInputs, plan_pdm_closed
from cmmi_bench.metrics.navsim.pipeline import score_trajectories
from cmmi_bench.metrics.navsim.state import NUM_STATES, StateIndex
from cmmi_bench.metrics.protocols import NavsimVersion

#: Version of the curation rule and its record: bump it when the same dataset would be curated differently.
CURATION_VERSION = "1.0.0"
#: The planners scored on every NAVSIM scene, in the record's order.
PLANNERS = ("constant_velocity", "expert", "pdm_closed")
#: Every this many 10 Hz states of PDM-Closed's plan is one of its 8 poses at 0.5 ... 4.0 s.
_POSE_STRIDE = (NUM_STATES - 1) // len(FUTURE_TIMES_S)


@dataclass(frozen=True, slots=True)
class CurationRule:
    """NAVSIM's rule: keep a scene where constant velocity scores below ``threshold`` and the logged expert at or above
    it.

    Attributes
    ----------
    threshold : PDMS (a fraction, 0 ... 1) both planners are held to; NAVSIM's is 0.8.
    splits : source split -> curated split, as ``(source, curated)`` pairs; samples of other
        splits keep their split's name (and get ``-context`` when not kept).

    Examples
    --------
    >>> CurationRule().curated_split("val"), CurationRule().curated_split("val", kept=False)
    ('navtest', 'navtest-context')
    """

    threshold: float = 0.8
    splits: tuple[tuple[str, str], ...] = (("train", "navtrain"), ("val", "navtest"))

    def __post_init__(self) -> None:
        if not 0.0 <= self.threshold <= 1.0:
            raise ValueError(f"threshold is a PDMS fraction in [0, 1], got {self.threshold}")

    def curated_split(self, split: str, *, kept: bool = True) -> str:
        """The split of a sample of ``split``: its curated name, plus ``-context`` when the sample is not a kept
        scene."""
        name = dict(self.splits).get(split, split)
        return name if kept else name + CONTEXT_SPLIT_SUFFIX

    def to_json(self) -> dict[str, Any]:
        return {
            "rule": f"keep a NAVSIM scene where constant velocity scores PDMS < {self.threshold} and the logged "
            f"expert PDMS >= {self.threshold}",
            "threshold": self.threshold,
            "scorer": "cmmi-bench NAVSIM v1.1 PDMS (eval navsim --data), EP against PDM-Closed planned per scene",
            "splits": dict(self.splits),
        }


@dataclass(frozen=True, slots=True)
class SceneScores:
    """PDMS (fractions) of the planners on some NAVSIM scenes: ``tokens`` (B,), each planner's (B,) scores."""

    tokens: tuple[str, ...]
    constant_velocity: NDArray[np.float64]
    expert: NDArray[np.float64]
    pdm_closed: NDArray[np.float64]

    def kept(self, rule: CurationRule) -> NDArray[np.bool_]:
        """(B,) whether each scene is kept: not trivial for constant velocity, and driven well by the expert."""
        return (self.constant_velocity < rule.threshold) & (self.expert >= rule.threshold)


def constant_velocity_poses(velocity: NDArray[np.float64]) -> NDArray[np.float64]:
    """(B, 8, 3) poses at ``FUTURE_TIMES_S`` of an ego holding its (B, 2) ego-frame velocity (m/s).

    x = vx t, y = vy t and heading atan2(vy, vx) (0 when standing still), ego rear-axle frame,
    computed in float32: the trajectory of the ``constant-velocity`` model
    (:func:`cmmi_bench.models.baselines.constant_velocity`, on float32 ego status), so that a
    scene dropped as trivial here is one that ``cmmi-bench run --model constant-velocity`` scores
    at or above the threshold (float64 poses differ by a few micrometres at 4 s, enough to flip a
    scene whose replayed box grazes the road's edge).

    Examples
    --------
    >>> constant_velocity_poses(np.array([[10.0, 0.0]]))[0, [0, -1]].tolist()
    [[5.0, 0.0, 0.0], [40.0, 0.0, 0.0]]
    """
    v = np.asarray(velocity, dtype=np.float32).reshape(-1, 2)
    heading = np.where(np.hypot(v[:, 0], v[:, 1]) > 1e-3, np.arctan2(v[:, 1], v[:, 0]), np.float32(0.0))
    xy = v[:, None, :] * FUTURE_TIMES_S.astype(np.float32)[None, :, None]
    poses = np.concatenate([xy, np.broadcast_to(heading[:, None, None], (len(v), len(FUTURE_TIMES_S), 1))], axis=-1)
    return poses.astype(np.float64)


def score_scenes(dataset: Dataset, tokens: Sequence[str]) -> SceneScores:
    """v1.1 PDMS of constant velocity, the logged expert and PDM-Closed on the NAVSIM scenes ``tokens``.

    PDM-Closed is planned once (its 10 Hz plan is EP's reference for all three, as ``eval navsim``
    plans it) and scored as an agent with its 8 poses at 0.5 ... 4.0 s, as NAVSIM scores its
    PDM-Closed agent.
    """
    version = NavsimVersion.V1  # NAVSIM curated navtrain and navtest with PDMS
    inputs = load_inputs(dataset, tokens, version)
    plan = plan_pdm_closed(
        PlannerInputs(
            inputs.initial_states, inputs.scenes, inputs.object_velocity, inputs.speed_limit_mps, inputs.red_lights
        ),
        version,
    )
    origin = inputs.initial_states[:, :3]
    pdm = np.stack(
        [se2_to_frame(poses[_POSE_STRIDE::_POSE_STRIDE], o) for poses, o in zip(plan.poses, origin)]
    ).reshape(-1, len(FUTURE_TIMES_S), 3)
    velocity = inputs.initial_states[:, StateIndex.VELOCITY_X : StateIndex.VELOCITY_Y + 1]
    agents = {"constant_velocity": constant_velocity_poses(velocity), "expert": inputs.expert, "pdm_closed": pdm}
    scores = {
        name: score_trajectories(
            inputs.initial_states, inputs.timestamp_us, poses, plan.poses, inputs.scenes, version
        ).score
        for name, poses in agents.items()
    }
    return SceneScores(tuple(tokens), **scores)


def _score_log(root: Path, tokens: Sequence[str]) -> SceneScores:
    """One log's scenes (a module-level function: executors' workers import it)."""
    return score_scenes(Dataset(root), tokens)


def curate_navsim(
    root: str | Path, rule: CurationRule = CurationRule(), *, executor: Executor | None = None, progress: bool = False
) -> dict[str, Any]:
    """Curate the NAVSIM scenes of the dataset at ``root`` by NAVSIM's rule, in place.

    Parameters
    ----------
    root
        A converted dataset (map, routes and 2 Hz samples, as ``eval navsim --data`` needs).
    rule
        The threshold and the curated split names.
    executor
        Where the logs are scored (default: here, in order); the result does not depend on it.
    progress
        Show a progress bar on stderr (when it is a terminal).

    Returns
    -------
    The manifest's new ``curation`` record (see the module notes).

    Raises :class:`~cmmi_bench.core.errors.InputError` for a dataset curated already.
    """
    root = Path(root)
    dataset = Dataset(root)
    if dataset.manifest.curation is not None:
        # its dropped scenes are context frames now, no longer NAVSIM scenes to score
        raise InputError(
            root / MANIFEST_FILE,
            "curation",
            "a dataset not curated yet (convert it again)",
            got=f"curated by {dataset.manifest.curation.get('name')}",
        )
    samples = dataset.scan("samples").select("token", "scene_token", "split").collect()
    scenes = set(navtest_tokens(dataset))
    logs = [
        sorted(group["token"].to_list())
        for _, group in samples.filter(pl.col("token").is_in(list(scenes))).group_by("scene_token", maintain_order=True)
    ]
    console = Console(stderr=True)
    columns = (
        TextColumn("curate navsim"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
    )
    results: list[SceneScores] = []
    with Progress(*columns, console=console, disable=not progress or not console.is_terminal, transient=True) as bar:
        task = bar.add_task("logs", total=len(logs))
        for scores in (executor or LocalExecutor()).imap_unordered(_score_log, root, logs):
            results.append(scores)
            bar.advance(task)
    splits, record = apply_rule(results, dict(zip(samples["token"].to_list(), samples["split"].to_list())), rule)
    resplit(root, splits, record)
    return record


def apply_rule(
    scores: Sequence[SceneScores], split_of: Mapping[str, str], rule: CurationRule = CurationRule()
) -> tuple[dict[str, str], dict[str, Any]]:
    """The curated split of every sample and the manifest's ``curation`` record.

    Parameters
    ----------
    scores
        The planners' PDMS on every NAVSIM scene (in any grouping and order).
    split_of
        Every sample's token -> its split now (scenes and the samples around them).
    rule
        The rule.

    Returns
    -------
    ``(splits, record)``: token -> curated split for every sample of ``split_of``, and the
    record (see the module notes). A scene is dropped as trivial when constant velocity scores
    at or above the threshold, else as a failure of the expert when the expert scores below it.

    Examples
    --------
    >>> cv, expert, pdm_closed = np.array([0.9, 0.1, 0.2]), np.array([1.0, 0.95, 0.5]), np.array([1.0, 0.9, 0.9])
    >>> scores = SceneScores(("a", "b", "c"), cv, expert, pdm_closed)
    >>> splits, record = apply_rule([scores], {"a": "train", "b": "train", "c": "val", "d": "val"})
    >>> splits
    {'a': 'navtrain-context', 'b': 'navtrain', 'c': 'navtest-context', 'd': 'navtest-context'}
    >>> record["counts"]["all"]
    {'scenes': 3, 'dropped_trivial': 1, 'dropped_expert_fails': 1, 'kept': 1}
    >>> record["pdms_on_kept"]
    {'constant_velocity': 10.0, 'expert': 95.0, 'pdm_closed': 90.0}
    """
    scored = _scores_frame(scores, rule)
    kept = set(scored.filter("kept")["token"].to_list())
    splits = {token: rule.curated_split(split, kept=token in kept) for token, split in split_of.items()}
    return splits, _record(scored.with_columns(pl.col("token").replace_strict(splits).alias("split")), rule)


def _scores_frame(results: Sequence[SceneScores], rule: CurationRule) -> pl.DataFrame:
    """One row per NAVSIM scene, sorted by token: the planners' PDMS and the rule's verdict."""
    frame = pl.DataFrame(
        {
            "token": [t for r in results for t in r.tokens],
            **{name: np.concatenate([getattr(r, name) for r in results] or [np.zeros(0)]) for name in PLANNERS},
            "kept": np.concatenate([r.kept(rule) for r in results] or [np.zeros(0, dtype=bool)]),
        },
        schema={"token": pl.String, **{name: pl.Float64 for name in PLANNERS}, "kept": pl.Boolean},
    )
    return frame.sort("token")


def _record(scored: pl.DataFrame, rule: CurationRule) -> dict[str, Any]:
    """The manifest's ``curation``: the rule, counts per curated split and in all, PDMS on the kept scenes.

    ``scored`` has one row per NAVSIM scene with its planners' PDMS, ``kept`` and its curated ``split``.
    """

    def counts(rows: pl.DataFrame) -> dict[str, int]:
        trivial = rows["constant_velocity"] >= rule.threshold
        fails = ~trivial & (rows["expert"] < rule.threshold)
        return {
            "scenes": rows.height,
            "dropped_trivial": int(trivial.sum()),
            "dropped_expert_fails": int(fails.sum()),
            "kept": int(rows["kept"].sum()),
        }

    kept = scored.filter("kept")
    by_split = {
        split: counts(scored.filter(pl.col("split").str.strip_suffix(CONTEXT_SPLIT_SUFFIX) == split))
        for split in sorted(scored["split"].str.strip_suffix(CONTEXT_SPLIT_SUFFIX).unique().to_list())
    }
    # (cast: polars types a column's mean as any literal; these float columns' are floats)
    pdms = {
        name: None if kept.is_empty() else round(100.0 * float(cast(float, kept[name].mean())), 4) for name in PLANNERS
    }
    return {
        "name": "navsim",
        "version": CURATION_VERSION,
        **rule.to_json(),
        "counts": {"all": counts(scored), **by_split},
        "pdms_on_kept": pdms,
    }


def curation_summary(record: Mapping[str, Any]) -> str:
    """One line for the command line: the counts and the planners' PDMS on the kept scenes.

    Examples
    --------
    >>> counts = {"scenes": 10, "dropped_trivial": 6, "dropped_expert_fails": 1, "kept": 3}
    >>> pdms = {"constant_velocity": 12.5, "expert": 97.0, "pdm_closed": 90.0}
    >>> print(curation_summary({"threshold": 0.8, "counts": {"all": counts}, "pdms_on_kept": pdms}))
    curated 10 NAVSIM scenes: 6 trivial for constant velocity (PDMS >= 0.8), 1 where the expert scores < 0.8,
    3 kept (30.0%); PDMS on them: constant velocity 12.5, expert 97.0, PDM-Closed 90.0
    """
    c = record["counts"]["all"]
    share = 100.0 * c["kept"] / c["scenes"] if c["scenes"] else 0.0
    t = record["threshold"]
    head = (
        f"curated {c['scenes']} NAVSIM scenes: {c['dropped_trivial']} trivial for constant velocity (PDMS >= {t}), "
        f"{c['dropped_expert_fails']} where the expert scores < {t}, {c['kept']} kept ({share:.1f}%)"
    )
    p = record["pdms_on_kept"]
    if p["expert"] is None:
        return head
    return (
        f"{head}; PDMS on them: constant velocity {p['constant_velocity']:.1f}, expert {p['expert']:.1f}, "
        f"PDM-Closed {p['pdm_closed']:.1f}"
    )
