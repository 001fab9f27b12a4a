"""Oriented-box collision checks: the scorer's vectorised SAT next to shapely's STRtree.

The NAVSIM scorer asks, at every one of 41 simulation steps, which agents overlap the ego.
The official code builds one shapely STRtree of the agent polygons per step and queries the
ego polygon with the ``intersects`` predicate; ours tests every (ego, agent) pair of a batch
of scenes at once with :func:`cmmi_bench.metrics.navsim.geometry.rectangles_intersect`.
Input: 1,000 scenes (200 with ``--quick``) x 41 steps x 50 agents around the ego, random
positions, headings and sizes, with many touching and near-touching pairs.
"""

from __future__ import annotations

import numpy as np
import shapely

from cmmi_bench.bench.harness import Anchor, Case, CaseResult, repeats, speedup, time_call
from cmmi_bench.core.geometry import box_corners_2d
from cmmi_bench.metrics.navsim.geometry import rectangles_intersect

TARGET_SPEEDUP = 5.0
STEPS, AGENTS = 41, 50


def boxes(scenes: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(S, T, 5) ego and (S, T, A, 5) agent boxes: centre x, y, heading, length, width (m, rad)."""
    rng = np.random.default_rng(seed)
    ego = np.zeros((scenes, STEPS, 5))
    ego[..., 0] = np.linspace(0, 40, STEPS)
    ego[..., 2] = rng.normal(0, 0.1, (scenes, STEPS))
    ego[..., 3], ego[..., 4] = 5.176, 2.297  # the Pacifica
    agents = np.zeros((scenes, STEPS, AGENTS, 5))
    agents[..., 0] = rng.uniform(-10, 50, (scenes, 1, AGENTS)) + rng.normal(0, 0.5, (scenes, STEPS, AGENTS))
    agents[..., 1] = rng.uniform(-8, 8, (scenes, 1, AGENTS))
    agents[..., 2] = rng.uniform(-np.pi, np.pi, (scenes, 1, AGENTS))
    agents[..., 3] = rng.uniform(0.5, 12, (scenes, 1, AGENTS))
    agents[..., 4] = rng.uniform(0.5, 3, (scenes, 1, AGENTS))
    return ego, agents


def ours(ego: np.ndarray, agents: np.ndarray) -> np.ndarray:
    """(P, 3) sorted (scene, step, agent) index triples of overlapping pairs."""
    a = np.broadcast_to(ego[:, :, None], agents.shape).reshape(-1, 5)
    hit = rectangles_intersect(a, agents.reshape(-1, 5)).reshape(agents.shape[:3])
    return np.argwhere(hit)


def _polygons(b: np.ndarray) -> np.ndarray:
    flat = b.reshape(-1, 5)
    corners = box_corners_2d(flat[:, :2], flat[:, 3], flat[:, 4], flat[:, 2])  # (N, 4, 2)
    polygons: np.ndarray = shapely.polygons(corners).reshape(b.shape[:-1])
    return polygons


def shapely_strtree(ego: np.ndarray, agents: np.ndarray) -> np.ndarray:
    """The official structure: one STRtree per scene and step, queried with the ego polygon."""
    ego_polygons, agent_polygons = _polygons(ego), _polygons(agents)
    pairs = []
    for s in range(ego.shape[0]):
        for t in range(STEPS):
            tree = shapely.STRtree(agent_polygons[s, t])
            for a in np.sort(tree.query(ego_polygons[s, t], predicate="intersects")):
                pairs.append((s, t, int(a)))
    return np.array(pairs, dtype=np.int64).reshape(-1, 3)


def run(quick: bool) -> CaseResult:
    scenes = 200 if quick else 1000
    repeat = repeats(quick)
    ego, agents = boxes(scenes)
    ours_timing, ours_pairs = time_call(lambda: ours(ego, agents), repeat)
    anchor_timing, anchor_pairs = time_call(lambda: shapely_strtree(ego, agents), repeat)
    agree = ours_pairs.shape == anchor_pairs.shape and bool((ours_pairs == anchor_pairs).all())
    difference = float(abs(len(ours_pairs) - len(anchor_pairs)))
    anchors = (
        Anchor(
            f"shapely {shapely.__version__} STRtree.query(predicate='intersects') per step", anchor_timing, difference
        ),
    )
    ratio = speedup(ours_timing, anchors)
    assert ratio is not None
    return CaseResult(
        name="box-collision",
        description="oriented-box overlap pairs (ego vs agents, every step)",
        size=f"{scenes} scenes x {STEPS} steps x {AGENTS} agents = {scenes * STEPS * AGENTS:,} pairs tested",
        ours=ours_timing,
        target=f">= {TARGET_SPEEDUP:g}x faster, identical pairs",
        met=agree and ratio >= TARGET_SPEEDUP,
        anchors=anchors,
        agree=agree,
        difference=difference,
        details={"overlapping_pairs": int(len(ours_pairs))},
    )


CASE = Case("box-collision", "vectorised SAT vs shapely STRtree", f">= {TARGET_SPEEDUP:g}x, identical pairs", run)
