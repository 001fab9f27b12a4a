"""NAVSIM PDMS (v1.1) and EPDMS (v2) without navsim or nuplan-devkit.

One concept per module:

* :mod:`.state` -- the 11-column ego state array;
* :mod:`.footprint` -- the Pacifica footprint and its corner order;
* :mod:`.interpolation` -- an 8-pose 2 Hz trajectory as 41 reference poses at 10 Hz;
* :mod:`.simulation` -- the batched LQR tracker and kinematic bicycle model;
* :mod:`.observation` -- object boxes at 10 Hz from 2 Hz keyframes;
* :mod:`.drivable` -- drivable-area polygons and the ego-area flags;
* :mod:`.polygon_grid` -- strict point-in-polygon tests of many points, decided per grid cell where it can;
* :mod:`.scene_index` -- a bounding-box index that never pairs two scenes;
* :mod:`.geometry` -- vectorised box predicates with shapely's semantics;
* :mod:`.savitzky_golay` -- scipy's Savitzky-Golay filter (``mode='interp'``) in NumPy, for the comfort signals;
* :mod:`.comfort` -- C, HC and EC;
* :mod:`.scorer` -- every sub-metric and the per-proposal aggregate;
* :mod:`.pipeline` -- trajectories in, per-scene scores out;
* :mod:`.pdm_closed` -- the PDM-Closed reference planner that normalises EP;
* :mod:`.accumulator` -- per-scene collection and the summary;
* :mod:`.keyframes` -- a batch's keyframe samples and boxes read from a converted dataset as columns;
* :mod:`.dataset` -- scorer inputs from a converted dataset;
* :mod:`.metric_cache_pickle` -- the restricted unpickler of NAVSIM metric caches and submissions;
* :mod:`.metric_cache` -- scorer inputs from official NAVSIM metric caches;
* :mod:`.trajectory_inputs` -- predicted trajectories from a run, a JSON file or a submission pickle;
* :mod:`.rules` -- which official rules a report reproduces (its ``metrics.json`` ``extra``).

Versions are :class:`cmmi_bench.metrics.protocols.NavsimVersion` (``v1`` = NAVSIM v1.1
PDMS, ``v2`` = EPDMS), shared with the score-CSV checker.
"""

from cmmi_bench.metrics.navsim.accumulator import NavsimAccumulator
from cmmi_bench.metrics.navsim.drivable import DrivableLayer, DrivableMap, EgoAreas, ego_areas
from cmmi_bench.metrics.navsim.footprint import PACIFICA, Corner, VehicleParameters, ego_corners
from cmmi_bench.metrics.navsim.interpolation import reference_poses
from cmmi_bench.metrics.navsim.observation import Observation, interpolate_keyframes
from cmmi_bench.metrics.navsim.pipeline import TrajectoryScores, score_trajectories
from cmmi_bench.metrics.navsim.scorer import ProposalScores, RedLights, SceneBatch, aggregate, score_proposals
from cmmi_bench.metrics.navsim.simulation import simulate
from cmmi_bench.metrics.navsim.state import StateIndex, initial_state_array
from cmmi_bench.metrics.protocols import NavsimVersion

__all__ = [
    "PACIFICA",
    "Corner",
    "DrivableLayer",
    "DrivableMap",
    "EgoAreas",
    "NavsimAccumulator",
    "NavsimVersion",
    "Observation",
    "ProposalScores",
    "RedLights",
    "SceneBatch",
    "StateIndex",
    "TrajectoryScores",
    "VehicleParameters",
    "aggregate",
    "ego_areas",
    "ego_corners",
    "initial_state_array",
    "interpolate_keyframes",
    "reference_poses",
    "score_proposals",
    "score_trajectories",
    "simulate",
]
