"""The synthetic world: valid data, a safe, lawful and comfortable expert, every
connector lit at every keyframe, events that happen, and byte-identical, resumable output.

Safety is checked here with shapely on boxes built in this file from the stored samples (and
from the 10 Hz simulation), independently of the metric code.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
import shapely

from cmmi_bench.core.geometry import points_from_frame
from cmmi_bench.core.schema import FUTURE_STEPS, DrivingCommand, MapLayer, Sample, TrafficLightState
from cmmi_bench.core.store import Dataset
from cmmi_bench.core.validate import validate_dataset
from cmmi_bench.sensors.image import decode_image
from cmmi_bench.sensors.point_cloud import decode_pcd_bin
from cmmi_bench.synth import adapter as synthetic_adapter
from cmmi_bench.synth import world
from cmmi_bench.synth.adapter import generate_dataset
from cmmi_bench.synth.events import EventKind
from cmmi_bench.synth.ground import AREA_REFLECTIVITY, OFF_ROAD_REFLECTIVITY
from cmmi_bench.synth.roads import Topology
from cmmi_bench.synth.world import SynthConfig, simulate_scene

# NAVSIM's Pacifica: rear axle (the ego frame's origin) 1.461 m behind the box centre.
EGO_LENGTH, EGO_WIDTH, REAR_AXLE_TO_CENTRE = 5.176, 2.297, 1.461
# nuPlan comfort bounds (strict), see shared/reference/navsim_pdms_epdms.md
LON_ACC, LAT_ACC, LON_JERK, YAW_RATE, YAW_ACC = (-4.05, 2.40), 4.89, 4.13, 0.95, 1.93

#: Every event once, plus an ordinary scene; short scenes, tiny images.
FULL_SCENES = 7
FULL = SynthConfig(duration_s=6.0, event_share=6 / 7, image_width=64, image_height=64)
TABLES_ONLY = SynthConfig(duration_s=3.0, event_share=0.5, sensors=False)


def rectangle(x, y, yaw, length, width):
    """Shapely polygons of oriented boxes (centre x, y, yaw; arrays) built here, not by the toolkit."""
    x, y, yaw, length, width = np.broadcast_arrays(*map(np.asarray, (x, y, yaw, length, width)))
    local = np.array([[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]])
    lx, ly = local[None, :, 0] * length[..., None], local[None, :, 1] * width[..., None]
    c, s = np.cos(yaw)[..., None], np.sin(yaw)[..., None]
    corners = np.stack([x[..., None] + c * lx - s * ly, y[..., None] + s * lx + c * ly], axis=-1)
    return shapely.polygons(corners)


def ego_box(pose_xy_yaw):
    """The ego footprint of (…, 3) rear-axle poses (x, y, yaw)."""
    p = np.asarray(pose_xy_yaw, dtype=float)
    cx = p[..., 0] + REAR_AXLE_TO_CENTRE * np.cos(p[..., 2])
    cy = p[..., 1] + REAR_AXLE_TO_CENTRE * np.sin(p[..., 2])
    return rectangle(cx, cy, p[..., 2], EGO_LENGTH, EGO_WIDTH)


def to_global(sample: Sample, xy_yaw):
    """Ego-frame (…, 3) poses of ``sample`` into the map frame."""
    p = np.asarray(xy_yaw, dtype=float)
    ox, oy = sample.ego.pose.translation[:2]
    oh = sample.ego.pose.yaw
    c, s = np.cos(oh), np.sin(oh)
    return np.stack([ox + c * p[..., 0] - s * p[..., 1], oy + s * p[..., 0] + c * p[..., 1], p[..., 2] + oh], axis=-1)


def part_digests(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.glob("*/part-*.parquet"))
    }


@pytest.fixture(scope="module")
def full(tmp_path_factory) -> Dataset:
    root = tmp_path_factory.mktemp("synthetic-full")
    generate_dataset(root, FULL_SCENES, seed=11, config=FULL, progress=False)
    return Dataset(root)


@pytest.fixture(scope="module")
def scenes(full) -> dict[str, list[Sample]]:
    out: dict[str, list[Sample]] = {}
    for sample in full.iter_samples():
        out.setdefault(sample.scene_token, []).append(sample)
    return out


@pytest.fixture(scope="module")
def runs() -> list[world.SceneRun]:
    """The 10 Hz simulations of a dozen scenes: every topology and every event (the odd indices)."""
    return [simulate_scene(3, i, SynthConfig(duration_s=10.0, event_share=0.5)) for i in range(12)]


def test_generated_dataset_validates(full):
    report = validate_dataset(full.root)
    assert report.ok, [str(p) for p in report.problems]
    counts = full.manifest.counts
    assert counts["scenes"] == FULL_SCENES and counts["samples"] == FULL_SCENES * FULL.keyframes


def test_sensor_payloads_are_stored_and_readable(full, scenes):
    sample = scenes[sorted(scenes)[0]][3]
    by_channel = {ref.channel: ref for ref in sample.sensors}
    image = decode_image((full.sensor_root / by_channel["CAM_FRONT"].path).read_bytes())
    points = decode_pcd_bin((full.sensor_root / by_channel["LIDAR_TOP"].path).read_bytes())
    assert image.shape == (64, 64, 3) and points.shape[1] == 5 and len(points) > 100
    assert any(box.num_lidar_points > 0 for box in sample.boxes)


def test_the_lidar_sees_the_road_where_the_map_has_it(full, scenes):
    """Ground returns read asphalt on the drivable area and the verge's reflectivity off every
    mapped surface, placed with shapely on the stored map, away from edges, paint and boxes."""
    asphalt = verge = 0
    for samples in scenes.values():
        sample = samples[len(samples) // 2]
        by_layer = {
            layer: shapely.union_all([e.geometry for e in full.map_elements(sample.map_id, layers=[layer])])
            for layer in (MapLayer.drivable_area, MapLayer.walkway, MapLayer.carpark)
        }
        paint = shapely.union_all(
            [
                e.geometry
                for e in full.map_elements(
                    sample.map_id,
                    layers=[
                        MapLayer.lane_divider,
                        MapLayer.road_divider,
                        MapLayer.road_boundary,
                        MapLayer.ped_crossing,
                        MapLayer.stop_line,
                    ],
                )
            ]
        )
        ref = next(r for r in sample.sensors if r.channel == "LIDAR_TOP")
        points = decode_pcd_bin((full.sensor_root / ref.path).read_bytes())
        ego = points_from_frame(
            points[:, :3].astype(np.float64), ref.sensor_to_ego.translation, ref.sensor_to_ego.rotation
        )
        ground = np.abs(ego[:, 2]) < 0.05  # on the ground plane, and not on the foot of a box standing on it
        if sample.boxes:
            feet = rectangle(
                *np.array([(*b.center[:2], b.yaw, b.size[0] + 0.5, b.size[1] + 0.5) for b in sample.boxes]).T
            )
            ground &= ~shapely.intersects(shapely.union_all(feet), shapely.points(ego[:, :2]))
        xy = to_global(sample, np.column_stack([ego[ground, :2], np.zeros(ground.sum())]))[:, :2]
        where = shapely.points(xy)
        cosine = -points[ground, 2] / np.linalg.norm(points[ground, :3], axis=1)  # the mount has no rotation
        reflectivity = points[ground, 3] / cosine
        far_from_paint = shapely.distance(paint, where) > 0.5
        road = shapely.contains(by_layer[MapLayer.drivable_area], where) & far_from_paint
        road &= shapely.distance(by_layer[MapLayer.drivable_area].boundary, where) > 0.5
        off = np.ones(len(xy), dtype=bool)
        for geometry in by_layer.values():
            off &= shapely.distance(geometry, where) > 0.5
        off &= far_from_paint
        np.testing.assert_allclose(reflectivity[road], AREA_REFLECTIVITY[MapLayer.drivable_area], rtol=1e-4)
        np.testing.assert_allclose(reflectivity[off], OFF_ROAD_REFLECTIVITY, rtol=1e-4)
        asphalt, verge = asphalt + road.sum(), verge + off.sum()
    assert asphalt > 1000 and verge > 1000


def test_samples_are_linked_and_trajectories_consistent(scenes):
    for samples in scenes.values():
        assert [s.frame_index for s in samples] == list(range(len(samples)))
        assert samples[0].prev_token is None and samples[-1].next_token is None
        for a, b in zip(samples, samples[1:]):
            assert a.next_token == b.token and b.prev_token == a.token
            assert b.timestamp_us - a.timestamp_us == 500_000
            # the first future pose of a keyframe is where the next keyframe is
            nxt = to_global(a, a.ego_future.poses[0])
            assert np.allclose(nxt[:2], b.ego.pose.translation[:2], atol=1e-6)
        for s in samples:
            assert s.ego_past.valid.all() and s.ego_future.valid.all() and s.route_lane_ids


def test_tokens_are_globally_unique(full):
    tokens = full.scan("samples").select("token").collect()["token"]
    assert tokens.n_unique() == len(tokens)
    boxes = full.scan("boxes").select("token").collect()["token"]
    assert boxes.n_unique() == len(boxes)


def test_expert_never_collides_at_keyframes_and_future_steps(scenes):
    for samples in scenes.values():
        for s in samples:
            if not s.boxes:
                continue
            centre = np.array([b.center for b in s.boxes])
            size = np.array([b.size for b in s.boxes])
            yaw = np.array([b.yaw for b in s.boxes])
            now = rectangle(centre[:, 0], centre[:, 1], yaw, size[:, 0], size[:, 1])
            assert not shapely.intersects(ego_box([0.0, 0.0, 0.0]), now).any(), s.token
            for step in range(FUTURE_STEPS):
                valid = np.array([b.future.valid[step] for b in s.boxes])
                future = np.array([b.future.poses[step] for b in s.boxes])[valid]
                boxes = rectangle(future[:, 0], future[:, 1], future[:, 2], size[valid, 0], size[valid, 1])
                assert not shapely.intersects(ego_box(s.ego_future.poses[step]), boxes).any(), (s.token, step)


def test_expert_never_collides_at_10hz(runs):
    for run in runs:
        ego = ego_box(run.ego_pose)  # (T,)
        pose = run.actor_pose
        others = rectangle(
            pose[..., 0], pose[..., 1], pose[..., 2], run.sizes[None, :, 0], run.sizes[None, :, 1]
        )  # (T, N)
        hits = shapely.intersects(ego[:, None], others) & run.actor_active
        assert not hits.any(), (
            run.scene_id,
            [(run.times_s[t], run.track_ids[n]) for t, n in zip(*np.nonzero(hits))][:3],
        )


def test_expert_stays_on_the_drivable_area(runs, full, scenes):
    for run in runs:
        outside = ~shapely.contains(run.network.drivable_area, ego_box(run.ego_pose))
        assert not outside.any(), (run.scene_id, run.times_s[outside][:3])
    for samples in scenes.values():
        parts = full.map_elements(samples[0].map_id, layers=[MapLayer.drivable_area])
        drivable = shapely.union_all([e.geometry for e in parts])
        for s in samples:
            poses = to_global(s, np.vstack([[0.0, 0.0, 0.0], s.ego_future.poses]))
            assert shapely.contains(drivable, ego_box(poses)).all(), s.token


def test_expert_is_comfortable_and_stops_at_red(runs):
    for run in runs:
        dt = np.diff(run.times_s)
        assert LON_ACC[0] < run.ego_accel.min() and run.ego_accel.max() < LON_ACC[1], run.scene_id
        assert np.abs(run.ego_lat_accel).max() < LAT_ACC and np.abs(run.ego_yaw_rate).max() < YAW_RATE, run.scene_id
        assert np.abs(np.diff(run.ego_accel) / dt).max() < LON_JERK, run.scene_id
        assert np.abs(np.diff(run.ego_yaw_rate) / dt).max() < YAW_ACC, run.scene_id
        assert (run.ego_speed >= 0.0).all()
        if run.route.stop_s is not None:
            front = run.ego_s + REAR_AXLE_TO_CENTRE + 0.5 * EGO_LENGTH
            crossing = np.flatnonzero((front[:-1] <= run.route.stop_s) & (front[1:] > run.route.stop_s))
            for k in crossing:
                assert run.signal_codes[k, run.route.signal_group] != 2, (run.scene_id, "crossed the stop line on red")


def test_every_connector_has_a_light_at_every_keyframe(full, scenes):
    for samples in scenes.values():
        connectors = {e.element_id for e in full.map_elements(samples[0].map_id, layers=[MapLayer.lane_connector])}
        for s in samples:
            lights = {t.lane_connector_id: t.state for t in s.traffic_lights}
            assert set(lights) == connectors, s.token
            assert all(state is not TrafficLightState.unknown for state in lights.values())


def test_command_and_prompt_follow_the_route(scenes):
    seen = set()
    for samples in scenes.values():
        for s in samples:
            seen.add(s.command)
            assert s.command is not DrivingCommand.unknown
            if s.command in (DrivingCommand.left, DrivingCommand.right):
                assert f"turn {s.command.value} at the next intersection" in s.prompt
            assert f"Current velocity is: ({s.ego.velocity[0]:.2f},{s.ego.velocity[1]:.2f})" in s.prompt
    assert DrivingCommand.straight in seen


def _on_lanes(full, sample) -> shapely.Geometry:
    lanes = full.map_elements(sample.map_id, layers=[MapLayer.lane])
    return shapely.union_all([e.geometry for e in lanes])


def test_event_scenes_contain_their_event(full, scenes):
    kinds = {}
    for scene_id, samples in scenes.items():
        kind = EventKind(samples[0].log_name.rsplit(".", 1)[1])
        kinds[kind] = scene_id
        lanes = _on_lanes(full, samples[0])
        crossings = shapely.union_all(
            [e.geometry for e in full.map_elements(samples[0].map_id, layers=[MapLayer.ped_crossing])]
        )

        def located(category, s):
            boxes = [b for b in s.boxes if b.category.value == category]
            xy = to_global(s, np.array([[*b.center[:2], b.yaw] for b in boxes]).reshape(-1, 3))
            return boxes, shapely.points(xy[:, :2])

        if kind is EventKind.stopped_vehicle:
            stopped = [
                b
                for s in samples
                for b in s.boxes
                if b.attribute == "vehicle.stopped" and b.track_id.startswith("event")
            ]
            assert stopped and all(np.hypot(*b.velocity) == 0.0 for b in stopped)
            s = next(s for s in samples if any(b.track_id == stopped[0].track_id for b in s.boxes))
            box = next(b for b in s.boxes if b.track_id == stopped[0].track_id)
            assert shapely.contains_xy(lanes, *to_global(s, [*box.center[:2], box.yaw])[:2])
        elif kind is EventKind.cone_closure:
            best = max(int(shapely.contains(lanes, located("traffic_cone", s)[1]).sum()) for s in samples)
            assert best >= 5
        elif kind is EventKind.pedestrian_step_out:
            on_road = [
                bool((shapely.contains(lanes, pts) & ~shapely.contains(crossings, pts)).any())
                for s in samples
                for pts in [located("pedestrian", s)[1]]
                if len(pts)
            ]
            assert any(on_road)
        elif kind is EventKind.cut_in:
            lateral = {}
            for s in samples:
                for b in s.boxes:
                    if b.track_id.startswith("event") and b.center[0] > 0:
                        lateral.setdefault(b.track_id, []).append(abs(b.center[1]))
            assert any(max(v) > 2.5 and min(v) < 1.0 for v in lateral.values())
        elif kind is EventKind.lead_stops:
            ahead = [
                b
                for s in samples
                for b in s.boxes
                if b.track_id.startswith("event") and b.center[0] > 0 and abs(b.center[1]) < 1.0
            ]
            assert ahead and min(np.hypot(*b.velocity) for b in ahead) < 0.05  # in the ego's lane ahead, and it stops
        elif kind is EventKind.red_light:
            junction = shapely.union_all(
                [e.geometry for e in full.map_elements(samples[0].map_id, layers=[MapLayer.intersection])]
            )
            connector = next(lane for lane in samples[0].route_lane_ids if lane.startswith("conn-"))
            assert (
                next(t.state for t in samples[0].traffic_lights if t.lane_connector_id == connector)
                is TrafficLightState.red
            )
            crossing = [
                bool(shapely.contains(junction, located("car", s)[1]).any())
                for s in samples
                if any(b.track_id.startswith("event") for b in s.boxes)
            ]
            assert any(crossing)  # cross traffic in the junction ahead
    assert set(kinds) == set(EventKind)


def test_red_light_scenes_stop_the_ego_at_the_line_while_cross_traffic_passes(runs):
    run = next(r for r in runs if r.event is EventKind.red_light)
    front = run.ego_s + REAR_AXLE_TO_CENTRE + 0.5 * EGO_LENGTH
    red = run.signal_codes[:, run.route.signal_group] == 2
    waiting = red & (run.ego_speed < 0.05) & (np.abs(run.route.stop_s - front) < 3.0)
    assert waiting.any(), "the ego never waits at the stop line on red"
    junction = shapely.union_all([e.geometry for e in run.network.elements if e.layer is MapLayer.intersection])
    cross = [run.track_ids.index(a) for a in run.event_actor_ids]
    assert cross
    pose, speed = run.actor_pose[:, cross], np.hypot(run.actor_velocity[:, cross, 0], run.actor_velocity[:, cross, 1])
    passing = shapely.contains_xy(junction, pose[..., 0], pose[..., 1]) & (speed > 3.0) & red[:, None]
    assert passing.any(), "no cross traffic drives through the junction while the ego's light is red"


def test_lead_stops_scenes_stop_the_lead_and_the_ego_behind_it(runs):
    run = next(r for r in runs if r.event is EventKind.lead_stops)
    lead = run.track_ids.index(run.event_actor_ids[0])
    speed = np.hypot(run.actor_velocity[:, lead, 0], run.actor_velocity[:, lead, 1])
    stopped = speed < 0.05
    starts = np.flatnonzero(stopped[1:] & ~stopped[:-1])  # comes to a stand
    assert len(starts) >= 1 and (speed[starts[0] :] > 1.0).any(), "the lead does not stop and drive on"
    assert run.ego_speed[starts[0] :].min() < 0.3 * run.ego_speed[: starts[0]].max(), (
        "the ego does not slow behind the stopped lead"
    )


def test_winding_roads_and_bent_arms_are_rarely_straight(runs):
    for run in runs:
        driven = (np.arange(len(run.route.curvature)) * run.route.step >= run.ego_s[0]) & (
            np.arange(len(run.route.curvature)) * run.route.step <= run.ego_s[-1]
        )
        curved = float((np.abs(run.route.curvature[driven]) > 1.0 / 300.0).mean())
        if run.network.topology is Topology.curve:
            assert curved > 0.4, (run.scene_id, curved)
        if run.network.topology is Topology.straight and run.event is EventKind.none:
            assert curved == 0.0, (run.scene_id, curved)


def test_same_seed_same_bytes_any_workers_and_resume(tmp_path, monkeypatch):
    a, b, c, d = (tmp_path / name for name in "abcd")
    generate_dataset(a, 3, seed=5, config=TABLES_ONLY, progress=False)
    generate_dataset(b, 3, seed=5, config=TABLES_ONLY, workers=2, progress=False)
    assert part_digests(a) == part_digests(b)

    generate_dataset(c, 3, seed=6, config=TABLES_ONLY, progress=False)
    with_content = {
        k: v for k, v in part_digests(a).items() if not k.startswith("sensors/")
    }  # sensor tables are empty here
    assert set(with_content.values()).isdisjoint(part_digests(c).values())

    real = world.generate_scene

    def interrupted(seed, index, config):
        if index == 2:
            raise KeyboardInterrupt
        return real(seed, index, config)

    monkeypatch.setattr(synthetic_adapter, "generate_scene", interrupted)
    with pytest.raises(KeyboardInterrupt):
        generate_dataset(d, 3, seed=5, config=TABLES_ONLY, progress=False)
    assert (d / ".journal.json").exists() and not (d / "manifest.json").exists()
    monkeypatch.setattr(synthetic_adapter, "generate_scene", real)
    generate_dataset(d, 3, seed=5, config=TABLES_ONLY, progress=False)
    assert part_digests(d) == part_digests(a)


def test_cli_defaults_match_the_config():
    import inspect

    from cmmi_bench.cli.convert import synthetic

    defaults = {
        name: p.default.default
        for name, p in inspect.signature(synthetic).parameters.items()
        if hasattr(p.default, "default")
    }
    config = SynthConfig()
    assert defaults["duration"] == config.duration_s and defaults["event_share"] == config.event_share
    assert defaults["image_size"] == f"{config.image_width}x{config.image_height}"


def test_cli_generates_a_valid_dataset(tmp_path):
    import subprocess
    import sys

    out = tmp_path / "cli"
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "cmmi_bench",
            "convert",
            "synthetic",
            str(out),
            "--scenes",
            "2",
            "--duration",
            "1",
            "--image-size",
            "32x24",
            "--seed",
            "3",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, run.stderr
    assert "2 scenes" in run.stdout
    assert validate_dataset(out).ok
    ref = next(Dataset(out).iter_samples()).sensors[0]
    assert (ref.width, ref.height) == (32, 24)
    bad = subprocess.run(
        [sys.executable, "-m", "cmmi_bench", "convert", "synthetic", str(out), "--image-size", "big"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert bad.returncode == 2 and "WIDTHxHEIGHT" in bad.stderr
