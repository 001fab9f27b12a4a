"""End-to-end NAVSIM scoring of 8-pose trajectories (``navsim/evaluate/pdm_score.py``).

Per scene: the agent's trajectory is interpolated to the 41 reference poses, stacked after
the reference planner's poses (index 0 = PDM-Closed, index 1 = agent), both are simulated
with the LQR tracker and bicycle model, the two proposals are scored together (EP is
normalised by the better one) and the agent's row is reported. In v2 the logged human
trajectory is scored alone and its zeros switch the agent's corresponding sub-scores to 1.

Examples
--------
>>> import numpy as np, shapely
>>> from cmmi_bench.metrics.navsim.drivable import DrivableMap
>>> from cmmi_bench.metrics.navsim.observation import Observation
>>> from cmmi_bench.metrics.navsim.state import initial_state_array
>>> init = initial_state_array(np.zeros((1, 3)), np.array([[5.0, 0.0]]), np.zeros((1, 2)))
>>> straight = np.stack([np.arange(1, 9) * 2.5, np.zeros(8), np.zeros(8)], axis=-1)[None]
>>> scenes = SceneBatch(
...     Observation(np.zeros((1, 51, 0, 5)), np.zeros((1, 51, 0), bool), np.zeros((1, 0), bool),
...                 np.zeros((1, 0)), np.zeros((1, 0))),
...     DrivableMap.from_polygons([shapely.box(-20, -5, 100, 5)] * 2, ["roadblock", "lane"], [0, 0], [False, True]),
...     np.array([shapely.LineString([(-20, 0), (100, 0)])]))
>>> ref = reference_poses(init[:, :3], straight[:, None], np.array([0]))[:, 0]
>>> out = score_trajectories(init, np.array([0]), straight, ref, scenes, NavsimVersion.V1)
>>> round(float(out.score[0]), 6), float(out.sub_scores["ego_progress"][0])
(1.0, 1.0)
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cmmi_bench.metrics.navsim.interpolation import reference_poses
from cmmi_bench.metrics.navsim.scorer import SceneBatch, aggregate, apply_human_filter, score_proposals
from cmmi_bench.metrics.navsim.simulation import simulate
from cmmi_bench.metrics.navsim.state import NUM_STATES, STATE_SIZE
from cmmi_bench.metrics.protocols import NavsimVersion

#: Row of the agent in the two-proposal batch (``pdm_score``'s ``pred_idx``).
AGENT_INDEX = 1


def previous_frame_states(
    start_states: NDArray[np.float64], trajectories: NDArray[np.float64], timestamp_us: NDArray[np.int64]
) -> NDArray[np.float64]:
    """(B, 41, 11) the v2 extended-comfort input: each previous frame's 8-pose trajectory tracked
    and rolled out from that frame's (B, 11) start state at its ``timestamp_us`` (B,).

    Rows whose trajectory or start state is not finite (no previous frame, or its trajectory
    unknown) stay NaN, which ``score_trajectories`` reads as "no EC for this scene".
    """
    out = np.full((len(start_states), NUM_STATES, STATE_SIZE), np.nan)
    known = np.isfinite(trajectories).all(axis=(1, 2)) & np.isfinite(start_states).all(axis=1)
    if known.any():
        start = start_states[known]
        out[known] = simulate(start, reference_poses(start[:, :3], trajectories[known][:, None], timestamp_us[known]))[
            :, 0
        ]
    return out


@dataclass(frozen=True, slots=True)
class TrajectoryScores:
    """One score per scene: ``sub_scores[column]`` (B,) and ``score`` (B,), fractions."""

    version: NavsimVersion
    sub_scores: Mapping[str, NDArray[np.float64]]
    score: NDArray[np.float64]


def score_trajectories(
    initial_states: NDArray[np.float64],
    timestamp_us: NDArray[np.int64],
    trajectories: NDArray[np.float64],
    reference: NDArray[np.float64],
    scenes: SceneBatch,
    version: NavsimVersion,
    human_trajectories: NDArray[np.float64] | None = None,
    previous_states: NDArray[np.float64] | None = None,
) -> TrajectoryScores:
    """NAVSIM scores of agent trajectories.

    Parameters
    ----------
    initial_states : (B, 11) logged ego state at t0 (rear axle, global frame).
    timestamp_us : (B,) t0 in integer µs.
    trajectories : (B, 8, 3) agent poses at 0.5 ... 4.0 s, ego rear-axle frame at t0.
    reference : (B, 41, 3) the reference planner's poses at 0.0 ... 4.0 s, global frame
        (PDM-Closed in NAVSIM; e.g. :func:`reference_poses` of a stored 8-pose trajectory).
    scenes : observation, map and centrelines of the B scenes.
    version : v1 (PDMS) or v2 (EPDMS).
    human_trajectories : (B, 8, 3) logged human poses, same frame; v2 applies the human
        filter with them (``None``: no filter).
    previous_states : (B, 41, 11) the agent's simulated states of the frame 0.5 s earlier
        (v2 EC; NaN rows where a scene has none, ``None`` for none at all).
    """
    version = NavsimVersion(version)
    agent = reference_poses(initial_states[:, :3], trajectories[:, None], timestamp_us)
    proposals = np.concatenate([np.asarray(reference, dtype=np.float64)[:, None], agent], axis=1)
    previous = (
        None if previous_states is None else np.repeat(np.asarray(previous_states)[:, None], proposals.shape[1], axis=1)
    )
    result = score_proposals(simulate(initial_states, proposals), scenes, version, previous).proposal(AGENT_INDEX)
    result.pop("score")
    if version is NavsimVersion.V2 and human_trajectories is not None:
        human_poses = reference_poses(initial_states[:, :3], human_trajectories[:, None], timestamp_us)
        # the human row is scored alone and without history (HC = 1), as pdm_score.py does
        alone = SceneBatch(scenes.observation, scenes.drivable, scenes.centerlines, scenes.red_lights)
        human = score_proposals(simulate(initial_states, human_poses), alone, version).proposal(0)
        result = apply_human_filter(result, human)
    return TrajectoryScores(version, result, aggregate(result, version))
