"""BEV and frame pictures (cmmi_bench.render.viz) and the `cmmi-bench viz` command."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import shapely
from typer.testing import CliRunner

from cmmi_bench.cli.app import app
from cmmi_bench.core.errors import InputError
from cmmi_bench.core.geometry import quaternion_from_yaw, se2_from_frame
from cmmi_bench.core.palette import (
    BEV_CANDIDATE_RGB,
    BEV_EGO_FUTURE_RGB,
    BEV_EGO_RGB,
    BEV_LAYER_RGB,
    BEV_PREDICTION_RGB,
    BEV_ROUTE_RGB,
    CATEGORY_RGB,
    TRAFFIC_LIGHT_RGB,
)
from cmmi_bench.core.predictions import PredictedBox, Prediction, RunInfo, write_run
from cmmi_bench.core.schema import (
    Box3D,
    EgoState,
    MapElement,
    MapLayer,
    Pose,
    Sample,
    TrafficLight,
    TrafficLightState,
    Trajectory,
)
from cmmi_bench.core.store import Dataset, DatasetWriter, SourceInfo
from cmmi_bench.core.taxonomy import Category
from cmmi_bench.models.config import ModelConfig, preset
from cmmi_bench.render.viz import HeatLayer, render_bev, render_frame
from cmmi_bench.sensors.image import decode_image, encode_jpeg
from cmmi_bench.synth.camera import default_front_camera, render_camera

EGO_GLOBAL = np.array([100.0, 50.0, 0.6])  # x, y, heading of the ego in the map frame


def _map_ego() -> list[MapElement]:
    return [
        MapElement("m", "da", MapLayer.drivable_area, shapely.box(-40, -7, 80, 7)),
        MapElement("m", "wk", MapLayer.walkway, shapely.box(-40, 7, 80, 10)),
        MapElement(
            "m",
            "lane0",
            MapLayer.lane,
            shapely.box(-40, -3.5, 20, 0),
            centerline=shapely.LineString([(-40, -1.75), (20, -1.75)]),
        ),
        MapElement(
            "m",
            "lc0",
            MapLayer.lane_connector,
            shapely.box(20, -3.5, 40, 0),
            centerline=shapely.LineString([(20, -1.75), (40, -1.75)]),
        ),
        MapElement("m", "pc", MapLayer.ped_crossing, shapely.box(22, -7, 26, 7)),
        MapElement("m", "sl", MapLayer.stop_line, shapely.box(20, -3.5, 20.5, 0)),
        MapElement("m", "ld", MapLayer.lane_divider, shapely.LineString([(-40, 3.5), (20, 3.5)])),
        MapElement("m", "rd", MapLayer.road_divider, shapely.LineString([(-40, 0), (20, 0)])),
        MapElement("m", "rb", MapLayer.road_boundary, shapely.LineString([(-40, -7), (80, -7)])),
    ]


def _boxes() -> tuple[Box3D, ...]:
    return (
        Box3D("b0", "t0", Category.car, "car", (10.0, 5.25, 0.8), (4.5, 1.9, 1.6), 0.0, (5.0, 0.0)),
        Box3D("b1", "t1", Category.pedestrian, "pedestrian", (24.0, -8.0, 0.9), (0.6, 0.6, 1.8), 1.5, (0.0, 1.0)),
        Box3D("b2", "t2", Category.truck, "truck", (-15.0, -1.75, 1.6), (8.0, 2.5, 3.2), 0.0, (5.0, 0.0)),
    )


def _sample(sensors: tuple = ()) -> Sample:
    future = np.column_stack([np.arange(1, 9) * 2.0, np.full(8, -1.75) * np.linspace(0, 1, 8), np.zeros(8)])
    past = np.column_stack([np.arange(-4, 0) * 2.0, np.zeros(4), np.zeros(4)])
    return Sample(
        "tok0",
        "synthetic",
        "train",
        "scene0",
        "log0",
        "town",
        0,
        0,
        EgoState(
            Pose([EGO_GLOBAL[0], EGO_GLOBAL[1], 0.0], quaternion_from_yaw(EGO_GLOBAL[2])), (4.0, 0.0), (0.5, 0.0), 0.0
        ),
        map_id="m",
        command="straight",
        prompt="Go straight through the next intersection at 4.0 m/s.",
        ego_past=Trajectory(past, np.ones(4, bool)),
        ego_future=Trajectory(future, np.ones(8, bool)),
        route_lane_ids=("lane0", "lc0"),
        traffic_lights=(TrafficLight("lc0", "red"),),
        boxes=_boxes(),
        sensors=sensors,
    )


def _prediction() -> Prediction:
    trajectory = np.column_stack([np.arange(1, 9) * 1.8, np.full(8, 1.0), np.zeros(8)])
    candidates = np.stack([trajectory + [0.0, dy, 0.0] for dy in (-2.0, 0.0, 2.0)])
    box = PredictedBox((10.2, 5.0, 0.8), (4.4, 1.9, 1.6), 0.05, (5.0, 0.0), Category.car, 0.9)
    return Prediction("tok0", trajectory, candidates, np.array([0.2, 0.6, 0.2]), (box,))


def _to_global(geometry: shapely.Geometry) -> shapely.Geometry:
    return shapely.transform(
        geometry, lambda xy: se2_from_frame(np.column_stack([xy, np.zeros(len(xy))]), EGO_GLOBAL)[:, :2]
    )


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Dataset:
    root = tmp_path_factory.mktemp("viz_ds")
    camera = default_front_camera(128, 128)
    image = render_camera(camera, _map_ego(), _boxes())
    with DatasetWriter(root, SourceInfo("synthetic", "test")) as writer:
        writer.write_map(
            "m",
            [
                MapElement(
                    e.map_id,
                    e.element_id,
                    e.layer,
                    _to_global(e.geometry),
                    None if e.centerline is None else _to_global(e.centerline),
                )
                for e in _map_ego()
            ],
        )
        ref = camera.to_sensor_ref(writer.add_payload("scene0/cam_front_0.jpg", encode_jpeg(image)), 0)
        writer.write_scene("scene0", [_sample((ref,))])
    write_run(root / "run", RunInfo(model="test"), [_prediction()])
    return Dataset(root)


def _pixel(img: np.ndarray, xy: tuple[float, float], extent_m: float, px_per_m: float) -> np.ndarray:
    """The BEV pixel of ego point (x, y): u = W/2 - y * ppm, v = H/2 - x * ppm."""
    half = extent_m * px_per_m
    return img[int(half - xy[0] * px_per_m), int(half - xy[1] * px_per_m)]


def _has(img: np.ndarray, rgb: tuple[int, int, int]) -> bool:
    return bool((img == np.asarray(rgb, dtype=np.uint8)).all(axis=-1).any())


def test_bev_size_content_and_conventions() -> None:
    img = render_bev(_sample(), _map_ego(), extent_m=30.0, px_per_m=6.0)
    assert img.shape == (360, 360, 3) and img.dtype == np.uint8
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 20
    # Ahead-left car lands up and to the left; the truck behind lands below; the ego sits at the centre.
    assert tuple(_pixel(img, (9.0, 5.6), 30.0, 6.0)) == CATEGORY_RGB[Category.car]  # beside the heading tick
    assert tuple(_pixel(img, (-15.0, -1.0), 30.0, 6.0)) == CATEGORY_RGB[Category.truck]
    assert tuple(_pixel(img, (1.0, 0.5), 30.0, 6.0)) == BEV_EGO_RGB
    assert tuple(_pixel(img, (-5.0, -2.5), 30.0, 6.0)) == BEV_ROUTE_RGB  # route lane behind the ego, right of it
    assert tuple(_pixel(img, (-5.0, 5.0), 30.0, 6.0)) == BEV_LAYER_RGB[MapLayer.drivable_area]
    assert tuple(_pixel(img, (-5.0, 8.5), 30.0, 6.0)) == BEV_LAYER_RGB[MapLayer.walkway]
    assert _has(img, TRAFFIC_LIGHT_RGB[TrafficLightState.red]) and _has(img, CATEGORY_RGB[Category.pedestrian])


def test_bev_is_deterministic_and_draws_predictions() -> None:
    plain = render_bev(_sample(), _map_ego())
    assert np.array_equal(plain, render_bev(_sample(), _map_ego()))
    with_pred = render_bev(_sample(), _map_ego(), predictions=_prediction())
    assert plain.shape == with_pred.shape == (512, 512, 3)
    assert _has(with_pred, BEV_PREDICTION_RGB) and not _has(plain, BEV_PREDICTION_RGB)


def test_frame_puts_bev_beside_the_camera_image(dataset: Dataset) -> None:
    sample = next(dataset.iter_samples())
    img = render_frame(dataset, sample, extent_m=16.0, px_per_m=8.0)
    bev = render_bev(sample, dataset.local_map(sample, radius=30.0), extent_m=16.0, px_per_m=8.0)
    assert img.shape[1] == 256 + 4 + 256 and img.shape[0] > 256  # BEV, gap, camera scaled to 256, caption below
    assert np.array_equal(img[:256, :256], bev)
    camera_panel = img[:256, 260:]
    assert (camera_panel[:40, :, 2] > camera_panel[:40, :, 0]).mean() > 0.95  # sky on top
    caption = img[256:]
    assert (caption > 200).any()  # text


def test_frame_without_camera_has_a_placeholder(dataset: Dataset) -> None:
    img = render_frame(dataset, _sample(), extent_m=8.0, px_per_m=8.0)
    assert img.shape[1] == 128 + 4 + 128


def test_frame_with_missing_payload_names_the_file(dataset: Dataset) -> None:
    sample = next(dataset.iter_samples())
    ref = sample.sensors[0]
    broken = _sample(
        (
            type(ref)(
                ref.channel,
                ref.modality,
                "nowhere.jpg",
                ref.format,
                0,
                ref.sensor_to_ego,
                ref.width,
                ref.height,
                ref.intrinsics,
            ),
        )
    )
    with pytest.raises(InputError, match="nowhere.jpg"):
        render_frame(dataset, broken)


def test_cli_viz_writes_a_png(dataset: Dataset, tmp_path: Path) -> None:
    out = tmp_path / "frame.png"
    result = CliRunner().invoke(
        app, ["viz", str(dataset.root), "--index", "0", "--out", str(out), "--pred", str(dataset.root / "run")]
    )
    assert result.exit_code == 0, result.output
    img = decode_image(out.read_bytes())
    assert img.shape[1] == 512 + 4 + 512
    assert _has(img[:512, :512], BEV_PREDICTION_RGB)
    by_token = tmp_path / "by_token.png"
    assert CliRunner().invoke(app, ["viz", str(dataset.root), "--token", "tok0", "--out", str(by_token)]).exit_code == 0
    assert by_token.stat().st_size > 1000


def test_cli_viz_rejects_unknown_samples(dataset: Dataset, tmp_path: Path) -> None:
    for args in (["--token", "nope"], ["--index", "3"]):
        result = CliRunner().invoke(app, ["viz", str(dataset.root), *args, "--out", str(tmp_path / "x.png")])
        assert isinstance(result.exception, InputError)
        assert result.exception.exit_code == 2
    assert not (tmp_path / "x.png").exists()


# --------------------------------------------------------------------------------------
# a run's risk cost map as a heat layer (POTR's SRCM + DRCM from the stored BEV segmentation)
# --------------------------------------------------------------------------------------

RISK_RANGE_M = 16.0  # the test run's BEV grid: +-16 m at 1 m, 32 x 32
WALKWAY_X, WALKWAY_Y = (4.0, 8.0), (-12.0, -8.0)  # the hot cells of the stored segmentation, metres


def _risk_config() -> ModelConfig:
    """The tiny preset on the test run's grid."""
    return replace(preset("tiny"), bev_range=RISK_RANGE_M, bev_resolution=1.0)


def _segmentation(config: ModelConfig) -> np.ndarray:
    """(C, 32, 32): walkway probability 1 on the WALKWAY cells, drivable area 1 everywhere else
    (row along +x from -16 m, column along +y): off the road only on the walkway."""
    seg = np.zeros((len(config.seg_classes), 32, 32), dtype=np.float16)
    rows = slice(int(WALKWAY_X[0] + RISK_RANGE_M), int(WALKWAY_X[1] + RISK_RANGE_M))
    cols = slice(int(WALKWAY_Y[0] + RISK_RANGE_M), int(WALKWAY_Y[1] + RISK_RANGE_M))
    seg[config.seg_classes.index("drivable_area")] = 1.0
    seg[config.seg_classes.index("drivable_area"), rows, cols] = 0.0
    seg[config.seg_classes.index("walkway"), rows, cols] = 1.0
    return seg


@pytest.fixture(scope="module")
def risk_run(dataset: Dataset) -> Path:
    from cmmi_bench.models.inference import bev_seg_info

    config = _risk_config()
    run = dataset.root / "risk_run"
    base = _prediction()
    prediction = Prediction(
        base.token, base.trajectory, base.candidates, base.candidate_scores, base.boxes, "bev_seg/tok0.npy"
    )
    write_run(
        run,
        RunInfo(
            model="cmmi",
            steps=3,
            dataset=str(dataset.root),
            options={"config": config.to_json()},
            bev_seg=bev_seg_info(config),
        ),
        [prediction],
    )
    (run / "bev_seg").mkdir(exist_ok=True)
    np.save(run / "bev_seg" / "tok0.npy", _segmentation(config))
    return run


def test_heat_layer_is_drawn_where_its_cells_are() -> None:
    values = np.zeros((32, 32))
    values[20:24, 4:8] = 1.0  # x in [4, 8), y in [-12, -8) on a +-16 m grid at 1 m
    layer = HeatLayer(values, x_min=-16.0, y_min=-16.0, resolution=1.0)
    plain = render_bev(_sample(), [], extent_m=16.0, px_per_m=8.0)
    heated = render_bev(_sample(), [], extent_m=16.0, px_per_m=8.0, heat=layer)
    hot, cold = _pixel(heated, (6.0, -10.0), 16.0, 8.0).astype(int), _pixel(heated, (-10.0, 10.0), 16.0, 8.0)
    assert (np.abs(hot - _pixel(plain, (6.0, -10.0), 16.0, 8.0).astype(int)).max() > 60) and hot[0] > hot[
        2
    ] + 60  # red over grey
    assert np.array_equal(cold, _pixel(plain, (-10.0, 10.0), 16.0, 8.0))  # zero risk is transparent


def test_risk_cost_map_is_the_weighted_segmentation_plus_the_box_risk() -> None:
    from cmmi_bench.models.refine import BevGridSpec
    from cmmi_bench.models.risk_map import risk_config, risk_cost_map

    config = _risk_config()
    rng = np.random.default_rng(0)
    seg = rng.uniform(size=(len(config.seg_classes), 32, 32))
    box = PredictedBox((3.0, -2.0, 0.8), (4.0, 2.0, 1.6), 0.0, (0.0, 0.0), Category.car, 0.9)
    refine = risk_config(config)
    risk = risk_cost_map(seg, [box], BevGridSpec(-16.0, 16.0, -16.0, 16.0, 1.0), refine)
    # independently: pixel centres at -15.5 .. 15.5; signed distance to the axis-aligned footprint
    x, y = np.meshgrid(np.arange(32) - 15.5, np.arange(32) - 15.5, indexing="ij")
    ax, ay = np.abs(x - 3.0) - 2.0, np.abs(y + 2.0) - 1.0
    distance = np.hypot(np.maximum(ax, 0.0), np.maximum(ay, 0.0)) + np.minimum(np.maximum(ax, ay), 0.0)
    # SRCM: the class-weighted probabilities plus the off-road risk omega_off (1 - P(drivable))
    off_road = refine.offroad_weight * (1.0 - seg[list(config.seg_classes).index(refine.drivable_class)])
    expected = (
        np.tensordot(np.asarray(config.seg_class_weights), seg, axes=1)
        + off_road
        + refine.drcm_weight * np.exp(-distance / refine.drcm_decay)
    )
    np.testing.assert_allclose(risk.values, expected, rtol=1e-6, atol=1e-9)
    assert risk.terms == ("srcm", "drcm")


def test_cli_viz_of_a_run_draws_every_layer(risk_run: Path, tmp_path: Path) -> None:
    with_risk, without = tmp_path / "risk.png", tmp_path / "plain.png"
    for out, extra in ((with_risk, []), (without, ["--no-risk"])):
        result = CliRunner().invoke(
            app, ["viz", str(risk_run), "--token", "tok0", "--extent", "16", "--out", str(out), *extra]
        )
        assert result.exit_code == 0, result.output
    img, plain = decode_image(with_risk.read_bytes()), decode_image(without.read_bytes())
    bev, plain_bev = img[:256, :256].astype(int), plain[:256, :256].astype(int)
    assert _has(img[:256, :256], BEV_PREDICTION_RGB) and _has(
        img[:256, :256], BEV_EGO_FUTURE_RGB
    )  # refined plan and GT future
    # every candidate (thin anti-aliased lines, so the colour within a tolerance) at y = -1 and 3 m, beside the plan at
    # y = 1 m
    for y in (-1.0, 3.0):
        u, v = int(128 - y * 8.0), int(128 - 9.0 * 8.0)
        near = bev[v - 2 : v + 3, u - 2 : u + 3]
        assert (np.abs(near - np.array(BEV_CANDIDATE_RGB)).max(-1) <= 40).any(), y
    hot = _pixel(bev, (6.0, -10.0), 16.0, 8.0)  # the walkway cells (SRCM 1.0)
    assert np.abs(hot - _pixel(plain_bev, (6.0, -10.0), 16.0, 8.0)).max() > 40 and hot[0] > hot[2] + 40
    assert (
        np.abs(_pixel(bev, (-14.0, 14.0), 16.0, 8.0) - _pixel(plain_bev, (-14.0, 14.0), 16.0, 8.0)).max() <= 3
    )  # far from both risks
    assert (
        img.shape[1] == 256 + 4 + 256 and img.shape[0] > plain.shape[0] - 1
    )  # the camera panel and the caption with its key


def test_cli_viz_of_a_run_needs_its_dataset(risk_run: Path, tmp_path: Path) -> None:
    moved = tmp_path / "run"
    write_run(moved, RunInfo(model="cmmi", dataset=str(tmp_path / "gone")), [_prediction()])
    result = CliRunner().invoke(app, ["viz", str(moved), "--out", str(tmp_path / "x.png")])
    assert isinstance(result.exception, InputError) and result.exception.field == "dataset"
    ok = CliRunner().invoke(app, ["viz", str(moved), "--data", str(risk_run.parent), "--out", str(tmp_path / "x.png")])
    assert ok.exit_code == 0, ok.output
