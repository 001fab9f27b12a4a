"""Shared fixtures: the real third-party samples folder and rich synthetic records."""

from __future__ import annotations

from pathlib import Path
from typing import NoReturn

import numpy as np
import pytest
import shapely

from cmmi_bench.core.geometry import quaternion_from_yaw
from cmmi_bench.core.schema import (
    FUTURE_STEPS,
    PAST_STEPS,
    Box3D,
    EgoState,
    MapElement,
    Pose,
    Sample,
    SensorRef,
    TrafficLight,
    Trajectory,
)

REPO = Path(__file__).resolve().parents[1]
REAL_DATA = REPO.parent / "shared" / "real"
#: Fixtures that hand a test its reference (real third-party data, an official devkit venv, the
#: paper's source): a test using one is marked ``parity`` (see pyproject's markers).
REFERENCE_FIXTURES = frozenset({"real_data", "devkit_python", "paper_tex", "paper_text"})
DESELECT_HINT = "deselect the tests that need it with -m 'not parity'"


def missing_reference(what: str) -> NoReturn:
    """Fail the test whose reference cannot run: a skip would let a run pass without the check
    it exists for, on any machine. Deselecting (``-m 'not parity'``) is the explicit way out."""
    pytest.fail(f"{what}; {DESELECT_HINT}", pytrace=False)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Mark every test that needs a reference ``parity``, so that ``-m 'not parity'`` deselects them."""
    for item in items:
        if REFERENCE_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.parity)


def real_data_dir() -> Path:
    """``../shared/real``; the test fails when it is missing (deselect with ``-m 'not parity'``)."""
    if not REAL_DATA.is_dir():
        missing_reference(f"real third-party samples not found at {REAL_DATA}")
    return REAL_DATA


@pytest.fixture
def real_data() -> Path:
    return real_data_dir()


def make_scene(scene: str = "scene-0", n: int = 3, seed: int = 0, map_id: str | None = "map-a") -> list[Sample]:
    """A scene of ``n`` linked keyframes with boxes (some NaN velocities), two sensors,
    traffic lights and route lanes: every field of the schema is exercised."""
    rng = np.random.default_rng(seed)
    tokens = [f"{scene}-t{i}" for i in range(n)]
    samples = []
    for i, token in enumerate(tokens):
        boxes = []
        for j in range(int(rng.integers(0, 6))):
            velocity = rng.normal(size=2)
            if j == 1:
                velocity[:] = np.nan  # nuScenes marks unknown velocities with NaN
            future_valid = rng.random(FUTURE_STEPS) > 0.2
            boxes.append(
                Box3D(
                    token=f"{token}-b{j}",
                    track_id=f"track-{j}",
                    category=["car", "pedestrian", "traffic_cone", "bus"][j % 4],
                    source_label=[
                        "vehicle.car",
                        "human.pedestrian.adult",
                        "movable_object.trafficcone",
                        "vehicle.bus.rigid",
                    ][j % 4],
                    center=rng.uniform(-40, 40, 3),
                    size=rng.uniform(0.5, 5, 3),
                    yaw=float(rng.uniform(-np.pi, np.pi)),
                    velocity=velocity,
                    num_lidar_points=int(rng.integers(0, 300)),
                    num_radar_points=int(rng.integers(0, 5)),
                    attribute="vehicle.moving" if j % 2 == 0 else "",
                    visibility=str(int(rng.integers(1, 5))),
                    future=Trajectory(rng.normal(size=(FUTURE_STEPS, 3)), future_valid),
                )
            )
        yaw = float(rng.uniform(-np.pi, np.pi))
        samples.append(
            Sample(
                token=token,
                dataset="synthetic",
                split="train" if seed % 2 == 0 else "val",
                scene_token=scene,
                log_name=f"log-{scene}",
                map_location="synth-town",
                timestamp_us=1_600_000_000_000_000 + 500_000 * i,
                frame_index=i,
                ego=EgoState(
                    Pose(rng.uniform(-500, 500, 3), quaternion_from_yaw(yaw)),
                    rng.normal(size=2),
                    rng.normal(size=2),
                    float(rng.normal()),
                ),
                prev_token=tokens[i - 1] if i > 0 else None,
                next_token=tokens[i + 1] if i + 1 < n else None,
                map_id=map_id,
                command=["left", "straight", "right", "unknown"][i % 4],
                prompt=f"Go straight for {i} m.",
                ego_past=Trajectory(rng.normal(size=(PAST_STEPS, 3)), np.array([False, True, True, True])),
                ego_future=Trajectory(rng.normal(size=(FUTURE_STEPS, 3)), np.ones(FUTURE_STEPS, bool)),
                route_lane_ids=("lane-1", "lane-2"),
                traffic_lights=(TrafficLight("conn-1", "red"), TrafficLight("conn-2", "green")),
                boxes=tuple(boxes),
                sensors=(
                    SensorRef(
                        "CAM_FRONT",
                        "camera",
                        f"cam/{token}.jpg",
                        "jpg",
                        1_600_000_000_000_000 + 500_000 * i,
                        Pose([1.5, 0.0, 1.5], [0.5, -0.5, 0.5, -0.5]),
                        320,
                        240,
                        np.array([[200.0, 0, 160], [0, 200, 120], [0, 0, 1]]),
                        role="front_camera",
                    ),
                    SensorRef(
                        "LIDAR_TOP",
                        "lidar",
                        f"lidar/{token}.pcd.bin",
                        "pcd.bin",
                        1_600_000_000_000_000 + 500_000 * i,
                        Pose([0.9, 0.0, 1.8], [1.0, 0, 0, 0]),
                        role="reference_lidar",
                    ),
                ),
            )
        )
    return samples


def make_map(map_id: str = "map-a") -> list[MapElement]:
    """A small map with area and line layers, a lane with a centreline and graph links."""
    return [
        MapElement(map_id, "da-0", "drivable_area", shapely.box(-100, -10, 100, 10)),
        MapElement(
            map_id,
            "lane-1",
            "lane",
            shapely.box(-100, -3.5, 0, 0),
            centerline=shapely.LineString([(-100, -1.75), (0, -1.75)]),
            successors=("lane-2",),
            parent_id="rb-0",
            speed_limit_mps=13.9,
        ),
        MapElement(
            map_id,
            "lane-2",
            "lane",
            shapely.box(0, -3.5, 100, 0),
            centerline=shapely.LineString([(0, -1.75), (100, -1.75)]),
            predecessors=("lane-1",),
            parent_id="rb-0",
        ),
        MapElement(
            map_id,
            "conn-1",
            "lane_connector",
            shapely.box(-5, -3.5, 5, 0),
            centerline=shapely.LineString([(-5, -1.75), (5, -1.75)]),
        ),
        MapElement(map_id, "xing-0", "ped_crossing", shapely.Polygon([(20, -10), (24, -10), (24, 10), (20, 10)])),
        MapElement(map_id, "div-0", "lane_divider", shapely.LineString([(-100, 0), (100, 0)])),
        MapElement(map_id, "far-0", "walkway", shapely.box(900, 900, 910, 910)),
        MapElement(
            map_id, "cp-0", "carpark", shapely.MultiPolygon([shapely.box(30, 12, 40, 20), shapely.box(50, 12, 60, 20)])
        ),
    ]


@pytest.fixture
def scene_factory():
    """The :func:`make_scene` factory (fixtures, since test modules do not import each other)."""
    return make_scene


@pytest.fixture
def map_factory():
    """The :func:`make_map` factory."""
    return make_map
