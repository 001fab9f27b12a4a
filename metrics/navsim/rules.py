"""Which official NAVSIM rules a report reproduces, as recorded in its ``metrics.json``.

A leaderboard entrant comparing a local number with the official one needs to know the
version of the scorer, how the v2 frames were paired for EC and what EP was normalised by;
:func:`official_rules` states it for one evaluation, in words and with the official code's
names, and says what the scorer was checked against.

Examples
--------
>>> rules = official_rules(NavsimVersion.V2, InputPath.METRIC_CACHE)
>>> rules["navsim"]
'v2 (autonomousvision/navsim 0a380a9, with the human-penalty-filter fix 359c7f7)'
>>> rules["traffic"]
'log replay (LogReplayTrafficAgents): one stage, no reactive agents'
"""

from __future__ import annotations

from enum import Enum
from typing import Any

from cmmi_bench.metrics.protocols import NavsimVersion

#: The official code the rules come from (tags and commits of github.com/autonomousvision/navsim).
NAVSIM_V1 = "v1.1 (autonomousvision/navsim tag v1.1)"
NAVSIM_V2 = "v2 (autonomousvision/navsim 0a380a9, with the human-penalty-filter fix 359c7f7)"
NUPLAN_DEVKIT = "nuplan-devkit-v1.2 (what navsim's requirements.txt pins)"
#: What the scorer reproduces to the last digit: the official scorer's per-token outputs on
#: official metric caches (tests/metrics/navsim/test_official_fixture.py).
PARITY = (
    "every sub-score and score of every token equal (|difference| <= 1e-6; largest measured 2.8e-14) to navsim's own "
    "scorer on 200 official metric caches of each version (../shared/reference/navsim_official_fixture)"
)


class InputPath(str, Enum):
    """Where the scorer's inputs came from."""

    METRIC_CACHE = "metric_cache"  # official metric caches (--metric-cache)
    DATA = "data"  # a converted dataset (--data)


def official_rules(version: NavsimVersion, inputs: InputPath, *, reference: str = "pdm-closed") -> dict[str, Any]:
    """The rules of one NAVSIM evaluation, JSON-ready.

    Parameters
    ----------
    version : v1 (PDMS) or v2 (EPDMS).
    inputs : metric caches or a converted dataset.
    reference : for ``--data``: ``pdm-closed`` (planned here) or the ``--reference`` file EP was normalised by.
    """
    version, inputs = NavsimVersion(version), InputPath(inputs)
    if version is NavsimVersion.V1:
        rules: dict[str, Any] = {
            "navsim": NAVSIM_V1,
            "pipeline": "navsim/evaluate/pdm_score.py pdm_score: PDMSimulator (LQR + kinematic bicycle, 40 x 0.1 s) "
            "and PDMScorer(PDMScorerConfig()) on the batch [PDM-Closed, agent], the agent's row reported",
            "score": "NC * DAC * (5 EP + 5 TTC + 2 C) / 12 per scene (DDC reported, weight 0), the mean over scenes",
            "observation": "51 frames at 10 Hz (0 ... 5 s); TTC at t = 0 ... 4 s",
        }
    else:
        rules = {
            "navsim": NAVSIM_V2,
            "pipeline": "run_pdm_score_one_stage.py: pdm_score with PDMScorerConfig(human_penalty_filter=True), then "
            "infer_start_adjacent_mapping, create_scene_aggregators and compute_final_scores",
            "traffic": "log replay (LogReplayTrafficAgents): one stage, no reactive agents",
            "log_replay": "objects whose box meets the ego's at t0 are removed from every frame",
            "human_filter": "the logged human trajectory scored alone; each of NC, DAC, DDC, TLC, EP, TTC, LK, HC the "
            "human scores exactly 0 is set to 1 for the agent, and the score recomputed (original scenes)",
            "ec_pairing": (
                "the previous ORIGINAL frame of the same log if its start is at most 0.55 s earlier "
                "(infer_start_adjacent_mapping); "
                if inputs is InputPath.METRIC_CACHE
                else "the prev_token frame if at most 0.55 s earlier and its trajectory is known (predicted, or the "
                "logged expert's); "
            )
            + "its agent trajectory is simulated from its own start and compared over the 0.5 s overlap; without one "
            "EC is NaN and its weight dropped",
            "score": "NC * DAC * DDC * TLC * (5 EP + 5 TTC + 2 LK + 2 HC + 2 EC) / 16 per scene (/ 14 where EC is "
            "NaN), the mean over scenes",
            "observation": "41 frames at 10 Hz (0 ... 4 s); TTC at t = 0 ... 3.1 s",
        }
    rules["nuplan_devkit"] = NUPLAN_DEVKIT
    if inputs is InputPath.METRIC_CACHE:
        rules["ep_reference"] = "the PDM-Closed trajectory stored in each metric cache, sampled at 10 Hz"
        rules["checked_against"] = PARITY
    else:
        rules["ep_reference"] = (
            "PDM-Closed planned here per scene (10 Hz poses)"
            if reference == "pdm-closed"
            else f"the 8-pose reference trajectories of {reference}, interpolated like the agent's (not NAVSIM's "
            "PDM-Closed)"
        )
        rules["checked_against"] = (
            "the same scorer as --metric-cache ("
            + PARITY
            + "); --data builds the metric cache's contents from the converted "
            "dataset, and scores equal to metric caches written from the same scenes in the official pickle layout"
        )
    return rules
