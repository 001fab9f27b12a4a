"""Benchmark the NAVSIM scorer on synthetic random scenes.

Usage: ``python tests/tools/bench_navsim_scorer.py [SCENES] [AGENTS] [CHUNK]`` (defaults 2000,
50, 2000). Scenes are generated (untimed) and scored CHUNK at a time; prints seconds and
scenes/s for interpolation + simulation and for the v1.1 scoring of 2 proposals per scene.
"""

from __future__ import annotations

import sys
import time

import numpy as np
import shapely

from cmmi_bench.metrics.navsim import DrivableMap, NavsimVersion, SceneBatch, initial_state_array, interpolate_keyframes, score_proposals
from cmmi_bench.metrics.navsim.interpolation import reference_poses
from cmmi_bench.metrics.navsim.simulation import simulate


def synthetic(scenes: int, agents: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    origin = np.column_stack([rng.uniform(-1e4, 1e4, scenes), rng.uniform(-1e4, 1e4, scenes), rng.uniform(-np.pi, np.pi, scenes)])
    speed = rng.uniform(0, 15, scenes)
    init = initial_state_array(origin, np.column_stack([speed, np.zeros(scenes)]), rng.normal(0, 0.5, (scenes, 2)))
    t = np.arange(1, 9) * 0.5
    trajectories = np.zeros((scenes, 2, 8, 3))
    trajectories[..., 0] = (speed[:, None, None] + rng.normal(0, 2, (scenes, 2, 1))) * t
    trajectories[..., 1] = rng.normal(0, 0.3, (scenes, 2, 1)) * t**2
    trajectories[..., 2] = np.arctan2(2 * trajectories[..., 1], trajectories[..., 0].clip(1e-3))
    # agents around the ego, moving roughly along the road, 11 keyframes
    local = np.column_stack([rng.uniform(-40, 60, (scenes * agents)), rng.uniform(-8, 8, scenes * agents)]).reshape(scenes, agents, 2)
    c, s = np.cos(origin[:, 2]), np.sin(origin[:, 2])
    v = rng.uniform(0, 12, (scenes, agents))
    key_t = np.arange(11) * 0.5
    boxes = np.zeros((scenes, 11, agents, 5))
    along = local[:, None, :, 0] + v[:, None, :] * key_t[None, :, None]
    boxes[..., 0] = origin[:, None, None, 0] + c[:, None, None] * along - s[:, None, None] * local[:, None, :, 1]
    boxes[..., 1] = origin[:, None, None, 1] + s[:, None, None] * along + c[:, None, None] * local[:, None, :, 1]
    boxes[..., 2] = origin[:, None, None, 2]
    boxes[..., 3], boxes[..., 4] = 4.5, 1.9
    velocity = np.stack([v * c[:, None], v * s[:, None]], axis=-1)[:, None].repeat(11, axis=1)
    present = rng.uniform(size=(scenes, 11, agents)) > 0.1
    observation = interpolate_keyframes(boxes, velocity, present, np.ones((scenes, agents), bool), 5.0)
    polygons, layers, scene_idx, route = [], [], [], []
    for b in range(scenes):
        def to_global(x0, y0, x1, y1):
            box = shapely.box(x0, y0, x1, y1)
            return shapely.affinity.affine_transform(box, [c[b], -s[b], s[b], c[b], origin[b, 0], origin[b, 1]])
        for geom, layer, on_route in ((to_global(-50, -6, 100, 6), "roadblock", False), (to_global(-50, -2, 100, 2), "lane", True),
                                      (to_global(-50, 2, 100, 6), "lane", False), (to_global(30, -15, 45, 15), "intersection", False)):
            polygons.append(geom); layers.append(layer); scene_idx.append(b); route.append(on_route)
    drivable = DrivableMap.from_polygons(polygons, layers, scene_idx, route)
    lines = np.array([shapely.LineString([(o[0] - 50 * np.cos(o[2]), o[1] - 50 * np.sin(o[2])), (o[0] + 100 * np.cos(o[2]), o[1] + 100 * np.sin(o[2]))]) for o in origin])
    return init, trajectories, SceneBatch(observation, drivable, lines)


def main() -> None:
    scenes = int(sys.argv[1]) if len(sys.argv) > 1 else 2000
    agents = int(sys.argv[2]) if len(sys.argv) > 2 else 50
    chunk = int(sys.argv[3]) if len(sys.argv) > 3 else 2000
    simulate_s = score_s = 0.0
    pdms = []
    for start in range(0, scenes, chunk):
        n = min(chunk, scenes - start)
        init, trajectories, batch = synthetic(n, agents, seed=start)
        t0 = time.perf_counter()
        states = simulate(init, reference_poses(init[:, :3], trajectories, np.zeros(n, dtype=np.int64)))
        t1 = time.perf_counter()
        result = score_proposals(states, batch, NavsimVersion.V1)
        t2 = time.perf_counter()
        simulate_s, score_s = simulate_s + t1 - t0, score_s + t2 - t1
        pdms.append(result.score[:, 1])
    total = simulate_s + score_s
    print(f"{scenes} scenes x 2 proposals, {agents} agents (chunks of {chunk}): interpolate+simulate {simulate_s:.2f}s, "
          f"score {score_s:.2f}s, total {total:.2f}s = {scenes / total:.0f} scenes/s; mean PDMS {100 * np.concatenate(pdms).mean():.2f}")


if __name__ == "__main__":
    main()
