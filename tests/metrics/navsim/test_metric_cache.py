"""Official NAVSIM metric caches and submission pickles, read without navsim or nuplan-devkit.

The caches are written by ``navsim_cache_standins.py`` in a separate process, with classes
named and pickled as navsim's and nuPlan's are; this process never has those modules.
"""

from __future__ import annotations

import importlib.util
import json
import lzma
import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import shapely
from typer.testing import CliRunner

from cmmi_bench.cli.app import app
from cmmi_bench.core.errors import InputError
from cmmi_bench.core.geometry import quaternion_from_yaw
from cmmi_bench.core.predictions import Prediction, RunInfo, write_run
from cmmi_bench.core.schema import Box3D, EgoState, MapElement, Pose, Sample, TrafficLight, Trajectory
from cmmi_bench.core.store import Dataset, DatasetWriter, SourceInfo
from cmmi_bench.metrics.navsim import dataset as navsim_dataset
from cmmi_bench.metrics.navsim.drivable import DrivableLayer
from cmmi_bench.metrics.navsim.metric_cache import evaluate_metric_cache, metric_cache_index, read_metric_cache
from cmmi_bench.metrics.navsim.pdm_closed import PlannerInputs, plan_pdm_closed
from cmmi_bench.metrics.navsim.trajectory_inputs import read_trajectories
from cmmi_bench.metrics.protocols import NavsimVersion

WRITER = Path(__file__).with_name("navsim_cache_standins.py")
SPEED = 5.0
N_SAMPLES = 16
#: nuPlan TrackedObjectType values used for our categories (tracked_objects_types.py).
VEHICLE, TRAFFIC_CONE = 0, 3
#: Scored tokens: v1 needs 10 later samples (5 s), v2 3 earlier (1.5 s history) and 8 later.
TOKENS = {NavsimVersion.V1: ["s2", "s3", "s4", "s5", "s6"], NavsimVersion.V2: ["s3", "s4", "s5", "s6", "s7"]}


def _road() -> list[MapElement]:
    lanes = [
        MapElement(
            "m",
            f"lane-{i}",
            "lane",
            shapely.box(x0, -2, x1, 2),
            centerline=shapely.LineString([(x0, 0), (x1, 0)]),
            successors=(f"lane-{i + 1}",) if i < 2 else (),
            parent_id="rb",
        )
        for i, (x0, x1) in enumerate([(-100, 0), (0, 100), (100, 200)])
    ]
    lanes.append(
        MapElement(
            "m", "left", "lane", shapely.box(-100, 2, 200, 6), centerline=shapely.LineString([(-100, 4), (200, 4)])
        )
    )
    connector = MapElement(
        "m", "conn", "lane_connector", shapely.box(45, -2, 50, 2), centerline=shapely.LineString([(45, 0), (50, 0)])
    )
    crossing = MapElement("m", "x", "intersection", shapely.box(40, -6, 55, 6))
    return [MapElement("m", "rb", "roadblock", shapely.box(-100, -6, 200, 6)), *lanes, connector, crossing]


def _samples() -> list[Sample]:
    tokens = [f"s{i}" for i in range(N_SAMPLES)]
    out = []
    for i, token in enumerate(tokens):
        x = SPEED * 0.5 * i
        boxes = (
            Box3D(
                f"{token}-car", "car-1", "car", "vehicle", [40.0 - x, 4.0, 0.8], [4.5, 2.0, 1.6], 0.0, [0.0, 0.0]
            ),  # parked, left lane
            Box3D(
                f"{token}-van",
                "van-1",
                "car",
                "vehicle",
                [8.0 + 1.0 * 0.5 * i - x, 4.0, 0.8],
                [4.8, 2.0, 1.8],
                0.05,
                [6.0, 0.0],
            ),
            Box3D(
                f"{token}-cone",
                "cone-1",
                "traffic_cone",
                "traffic_cone",
                [30.0 - x, -3.0, 0.3],
                [0.4, 0.4, 0.6],
                0.3,
                [0.0, 0.0],
            ),
        )
        future = np.stack([SPEED * np.arange(1, 9) * 0.5, np.zeros(8), np.zeros(8)], axis=-1)
        out.append(
            Sample(
                token=token,
                dataset="synthetic",
                split="test",
                scene_token="scene",
                log_name="log-a",
                map_location="town",
                timestamp_us=1_630_000_000_700_000 + 500_000 * i,
                frame_index=i,
                ego=EgoState(Pose([x, 0.0, 0.0], quaternion_from_yaw(0.0)), [SPEED, 0.0], [0.2, 0.0], 0.0),
                prev_token=tokens[i - 1] if i else None,
                next_token=tokens[i + 1] if i + 1 < N_SAMPLES else None,
                map_id="m",
                ego_future=Trajectory(future, np.ones(8, bool)),
                route_lane_ids=("lane-0", "lane-1", "lane-2", "conn"),
                boxes=boxes,
                traffic_lights=(TrafficLight("conn", "red" if i >= 6 else "green"),),
            )
        )
    return out


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Dataset:
    root = tmp_path_factory.mktemp("navsim-ds") / "ds"
    with DatasetWriter(root, SourceInfo("synthetic", "navsim-cache-test")) as writer:
        writer.write_map("m", _road())
        writer.write_scene("scene", _samples())
    return Dataset(root)


def _trajectories(tokens: list[str]) -> dict[str, np.ndarray]:
    """Varied agent plans (float32-exact, so a submission's float32 poses lose nothing)."""
    k = np.arange(1, 9) * 0.5
    plans = [
        np.stack([SPEED * k, np.zeros(8), np.zeros(8)], axis=-1),  # keep lane
        np.zeros((8, 3)),  # stop
        np.stack([SPEED * k, 0.75 * k**2, 0.25 * k], axis=-1),  # swerve left, off the road
        np.stack([10.0 * k, np.zeros(8), np.zeros(8)], axis=-1),  # faster, through the red light
        np.stack([SPEED * k, np.minimum(2.0 * k, 4.0), np.zeros(8)], axis=-1),  # merge left, beside the van
    ]
    return {t: plans[i % len(plans)].astype(np.float32).astype(np.float64) for i, t in enumerate(tokens)}


def _scene_spec(ds: Dataset, tokens: list[str], version: NavsimVersion) -> list[dict]:
    """What the metric cache stores, from the same converted data the `--data` path scores."""
    inputs = navsim_dataset.load_inputs(ds, tokens, version)
    planner = PlannerInputs(
        inputs.initial_states, inputs.scenes, inputs.object_velocity, inputs.speed_limit_mps, inputs.red_lights
    )
    plan = plan_pdm_closed(planner, version).poses  # what `--data` normalises EP by
    obs, drivable = inputs.scenes.observation, inputs.scenes.drivable
    layer_names = [layer.value for layer in DrivableLayer]
    by_token = {s.token: s for s in ds.samples([f"s{i}" for i in range(N_SAMPLES)])}
    scenes = []
    for b, token in enumerate(tokens):
        t0 = int(inputs.timestamp_us[b])
        # PDM-Closed's 10 Hz states, at the µs get_trajectory_as_array samples
        times = np.trunc((np.arange(0.0, 4.1, 0.1) + t0 * 1e-6) * 1e6).astype(np.int64)
        states = np.zeros((41, 11))
        states[:, :3] = plan[b]
        frames = []
        for t in range(obs.num_frames):
            objects = []
            for n in np.flatnonzero(obs.present[b, t]):
                speed, heading = obs.first_speed[b, n], obs.first_heading[b, n]
                objects.append(
                    (
                        f"obj-{n}",
                        obs.boxes[b, t, n].tolist(),
                        VEHICLE if obs.is_agent[b, n] else TRAFFIC_CONE,
                        (speed * np.cos(heading), speed * np.sin(heading)),
                    )
                )
            frames.append(objects)
        red = [[] for _ in range(obs.num_frames)]
        if version is NavsimVersion.V2:
            lights = inputs.scenes.red_lights
            for k in np.flatnonzero(lights.scene == b):
                for t in np.flatnonzero(lights.red[k]):
                    red[t].append((f"red_light_{k}", lights.polygons[k]))
        mine = np.flatnonzero(drivable.scene == b)
        elements = [(f"e{m}", layer_names[drivable.layer[m]], drivable.polygons[m]) for m in mine]
        route = [f"e{m}" for m in mine if drivable.on_route[m]]
        line = shapely.get_coordinates(inputs.scenes.centerlines[b])
        heading = np.arctan2(*np.diff(line, axis=0)[:, ::-1].T)
        centerline = np.column_stack([line, np.append(heading, heading[-1])])
        scene = dict(
            token=token,
            version=version.value,
            log_name="log-a",
            timestamp_us=t0,
            initial=inputs.initial_states[b],
            reference_times_us=times,
            reference_states=states,
            frames=frames,
            red=red,
            drivable=elements,
            route_lane_ids=route,
            centerline=centerline,
            scene_type=0,
            human=inputs.expert[b],
        )
        if version is NavsimVersion.V2:  # the logged 2 Hz ego states of -1.5 ... 0 s
            past = [by_token[f"s{int(token[1:]) - j}"] for j in (3, 2, 1, 0)]
            history = np.zeros((4, 11))
            for j, s in enumerate(past):
                history[j, :7] = [*s.ego.pose.translation[:2], s.ego.pose.yaw, *s.ego.velocity, *s.ego.acceleration]
            scene |= dict(history_times_us=np.array([s.timestamp_us for s in past]), history_states=history)
        scenes.append(scene)
    return scenes


def _write_caches(tmp: Path, scenes: list[dict], submission: dict | None = None) -> Path:
    spec = tmp / "spec.pkl"
    spec.write_bytes(pickle.dumps({"scenes": scenes, "submission": submission}))
    out = tmp / "cache"
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    done = subprocess.run(
        [sys.executable, str(WRITER), str(spec), str(out)], capture_output=True, text=True, env=env, timeout=120
    )
    assert done.returncode == 0, done.stderr
    return out


@pytest.fixture(scope="module")
def caches(dataset, tmp_path_factory) -> dict[NavsimVersion, Path]:
    out = {}
    for version in NavsimVersion:
        tmp = tmp_path_factory.mktemp(f"cache-{version.value}")
        out[version] = _write_caches(
            tmp, _scene_spec(dataset, TOKENS[version], version), _trajectories(TOKENS[version])
        )
    return out


def test_loader_process_has_no_navsim_or_nuplan():
    assert importlib.util.find_spec("navsim") is None and importlib.util.find_spec("nuplan") is None


@pytest.mark.parametrize("version", list(NavsimVersion))
def test_cache_scores_equal_the_converted_dataset(dataset, caches, version):
    trajectories = _trajectories(TOKENS[version])
    expected = navsim_dataset.evaluate(dataset, trajectories, None, version).per_scene()
    got = evaluate_metric_cache(caches[version], trajectories, version).per_scene()
    assert got["token"].to_list() == expected["token"].to_list() == TOKENS[version]
    for column in expected.columns[1:]:
        np.testing.assert_allclose(
            got[column].to_numpy(), expected[column].to_numpy(), rtol=0, atol=1e-9, err_msg=column
        )
    # the scenes are not trivial: scores differ between plans, and some sub-scores fail
    assert expected["score"].n_unique() > 1 and (expected.select(expected.columns[1:]).to_numpy() < 1).any()
    if version is NavsimVersion.V2:  # s4, s5 compare with the frame 0.5 s earlier; s3's predecessor is not scored
        ec = got["two_frame_extended_comfort"].to_numpy()
        assert np.isnan(ec[0]) and np.isfinite(ec[1:]).all()


def test_cache_fields(caches):
    index = metric_cache_index(caches[NavsimVersion.V2])
    scene = read_metric_cache(index["s4"], NavsimVersion.V2)
    assert scene.layout is NavsimVersion.V2 and scene.log_name == "log-a" and scene.original
    assert scene.boxes.shape == (41, 3, 5) and scene.present.all()
    assert scene.is_agent.tolist() == [True, True, False]  # cone: a static object
    assert scene.red.shape[0] == 1 and scene.red[0, -1] and scene.history.shape == (14, 11)
    with pytest.raises(InputError, match="past_human_trajectory"):  # a v1.1 cache has no history for v2
        read_metric_cache(metric_cache_index(caches[NavsimVersion.V1])["s2"], NavsimVersion.V2)
    with pytest.raises(InputError, match="_occupancy_maps"):  # a v2 cache's 4 s observation is too short for v1.1
        read_metric_cache(index["s4"], NavsimVersion.V1)


class _Shell:
    def __reduce__(self):
        return os.system, ("echo pwned > /dev/null",)


def _compressed(obj, tmp: Path, name: str = "metric_cache.pkl") -> Path:
    path = tmp / "log" / "unknown" / "tok" / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(lzma.compress(pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL), preset=0))
    return path


def test_malicious_and_unknown_classes_are_refused(tmp_path, monkeypatch):
    shell = _compressed(_Shell(), tmp_path)
    calls = []
    monkeypatch.setattr(os, "system", lambda *a: calls.append(a))
    with pytest.raises(InputError, match=r"global (posix|os|nt)\.system, refused"):
        read_metric_cache(shell, NavsimVersion.V1)
    assert calls == []
    # a class nothing maps: named in the error, never imported
    payload = pickle.dumps(pl.DataFrame({"a": [1]}), protocol=pickle.HIGHEST_PROTOCOL)
    path = tmp_path / "x" / "unknown" / "tok" / "metric_cache.pkl"
    path.parent.mkdir(parents=True)
    path.write_bytes(lzma.compress(payload, preset=0))
    with pytest.raises(InputError, match=r"polars\..*DataFrame"):
        read_metric_cache(path, NavsimVersion.V1)


def test_truncated_and_wrong_files(caches, tmp_path):
    data = metric_cache_index(caches[NavsimVersion.V1])["s2"].read_bytes()
    cut = tmp_path / "l" / "unknown" / "s2" / "metric_cache.pkl"
    cut.parent.mkdir(parents=True)
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="lzma"):
        read_metric_cache(cut, NavsimVersion.V1)
    with pytest.raises(InputError, match="MetricCache"):  # a valid pickle of something else
        read_metric_cache(_compressed({"not": "a cache"}, tmp_path / "d"), NavsimVersion.V1)
    with pytest.raises(InputError, match="no such folder"):
        evaluate_metric_cache(tmp_path / "nothing", None, NavsimVersion.V1)
    with pytest.raises(InputError, match="nope"):
        evaluate_metric_cache(caches[NavsimVersion.V1], {"nope": np.zeros((8, 3))}, NavsimVersion.V1)


@pytest.mark.parametrize("version", list(NavsimVersion))
def test_submission_json_and_parquet_agree(dataset, caches, version, tmp_path):
    trajectories = _trajectories(TOKENS[version])
    write_run(tmp_path / "run", RunInfo(model="m"), [Prediction(t, p) for t, p in trajectories.items()])
    (tmp_path / "preds.json").write_text(json.dumps({t: p.tolist() for t, p in trajectories.items()}))
    tables = []
    for pred in (tmp_path / "run", tmp_path / "preds.json", caches[version] / "submission.pkl"):
        read = read_trajectories(pred)
        assert sorted(read) == TOKENS[version]
        tables.append(evaluate_metric_cache(caches[version], read, version).per_scene())
    for table in tables[1:]:
        assert table.equals(tables[0], null_equal=True)


def test_bad_prediction_files(tmp_path):
    (tmp_path / "short.json").write_text(json.dumps({"tok": [[0.0, 0.0, 0.0]] * 7}))
    with pytest.raises(InputError, match=r"short\.json: record 'tok': field 'trajectory'.*shape \(7, 3\)"):
        read_trajectories(tmp_path / "short.json")
    (tmp_path / "sub.pkl").write_bytes(pickle.dumps({"predictions": [{"tok": _Shell()}]}))
    with pytest.raises(InputError, match="system, refused"):
        read_trajectories(tmp_path / "sub.pkl")
    (tmp_path / "bad.pkl").write_bytes(pickle.dumps({"team_name": "t"}))
    with pytest.raises(InputError, match="predictions"):
        read_trajectories(tmp_path / "bad.pkl")


def test_cli_eval_navsim_metric_cache(caches, tmp_path):
    trajectories = _trajectories(TOKENS[NavsimVersion.V2])
    (tmp_path / "preds.json").write_text(json.dumps({t: p.tolist() for t, p in trajectories.items()}))
    runner = CliRunner()
    args = [
        "eval",
        "navsim",
        "--metric-cache",
        str(caches[NavsimVersion.V2]),
        "--pred",
        str(tmp_path / "preds.json"),
        "--version",
        "v2",
        "--out",
        str(tmp_path / "out"),
    ]
    done = runner.invoke(app, args)
    assert done.exit_code == 0, done.output
    report = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert report["protocol_version"] == "v2" and report["summary"]["scenes"] == len(TOKENS[NavsimVersion.V2])
    rules = report["extra"]["official_rules"]
    assert "infer_start_adjacent_mapping" in rules["ec_pairing"] and "human_penalty_filter=True" in rules["pipeline"]
    assert "the PDM-Closed trajectory stored in each metric cache" in rules["ep_reference"]
    table = pl.read_parquet(tmp_path / "out" / "per_sample.parquet")
    expected = evaluate_metric_cache(caches[NavsimVersion.V2], trajectories, NavsimVersion.V2).per_scene()
    assert table.equals(expected, null_equal=True)
    both = runner.invoke(app, [*args, "--data", str(tmp_path)])
    assert both.exit_code != 0
    expert = runner.invoke(app, [*args[:4], "--pred", "expert", *args[6:]])
    assert expert.exit_code == 0, expert.output


def test_moved_cache_and_cache_without_metadata(caches, tmp_path):
    import shutil

    original = caches[NavsimVersion.V1]
    moved = tmp_path / "moved"
    shutil.copytree(original, moved)
    csv = moved / "metadata" / "metric_cache.csv"
    csv.write_text(
        csv.read_text().replace(str(original), "/data/where/it/was/written")
    )  # absolute paths of another machine
    index = metric_cache_index(moved)
    assert sorted(index) == TOKENS[NavsimVersion.V1] and all(moved in p.parents for p in index.values())
    shutil.rmtree(moved / "metadata")
    assert metric_cache_index(moved) == index  # found by the folder layout
    csv.parent.mkdir()
    csv.write_text("file_name\n/elsewhere/log-a/unknown/gone/metric_cache.pkl\n")
    with pytest.raises(InputError, match="line 2"):
        metric_cache_index(moved)


def _layout(value, out: dict | None = None) -> dict[str, tuple[frozenset[str], frozenset[int]]]:
    """Class name -> (attribute names, constructor-argument counts) of every pickled record under ``value``."""
    from cmmi_bench.metrics.navsim.metric_cache_pickle import PickledObject

    out = {} if out is None else out  # merged over calls
    if isinstance(value, PickledObject):
        names, counts = out.get(value.type_name, (frozenset(), frozenset()))
        out[value.type_name] = (names | set(value.state), counts | {len(value.args)})
        children = [*value.state.values(), *value.args]
    elif isinstance(value, dict):
        children = list(value.values())
    elif isinstance(value, (list, tuple)):
        children = list(value)
    else:
        children = []
    for child in children:
        _layout(child, out)
    return out


@pytest.mark.parametrize("version", list(NavsimVersion))
def test_cache_writer_uses_the_official_pickle_layout(caches, navsim_fixture, version):
    """The caches the tests above score equal to `--data` pickle like navsim's own: every class
    they name is in a cache navsim wrote (the fixture's), with the same attributes and
    constructor arguments, so `--data` and `--metric-cache` agree on caches of navsim's layout."""
    from cmmi_bench.metrics.navsim.metric_cache_pickle import unpickle

    def layout(paths) -> dict[str, tuple[frozenset[str], frozenset[int]]]:
        out: dict[str, tuple[frozenset[str], frozenset[int]]] = {}
        for path in paths:
            _layout(unpickle(lzma.decompress(path.read_bytes()), str(path)), out)
        return out

    official = layout(sorted(metric_cache_index(navsim_fixture / f"metric_cache_{version.value}").values())[:40])
    ours = layout(metric_cache_index(caches[version]).values())
    assert ours, "no records read"
    unknown = sorted(set(ours) - set(official))
    assert not unknown, f"not in navsim's {version.value} caches: {unknown}"
    differ = {
        name: (sorted(attributes ^ official[name][0]), sorted(counts - official[name][1]))
        for name, (attributes, counts) in ours.items()
        if attributes != official[name][0] or not counts <= official[name][1]
    }
    assert not differ, f"(attributes in one layout only, argument counts navsim never pickles) per class: {differ}"


def _checked_states(points: list) -> tuple[np.ndarray, np.ndarray]:
    from cmmi_bench.metrics.navsim.metric_cache import _ego_state, _Fields

    parsed = [_ego_state(_Fields("x", "t"), point, f"trajectory[{i}]") for i, point in enumerate(points)]
    return np.array([t for _, t in parsed], dtype=np.float64), np.stack([s for s, _ in parsed])


@pytest.mark.parametrize("version", list(NavsimVersion))
def test_states_read_at_once_equal_the_field_by_field_reads(caches, navsim_fixture, version):
    """The one-pass reading of navsim-pickled ego states and centreline poses gives the very bits of the
    field-by-field reading, on caches navsim wrote and on ours; a field it does not take (an int where
    navsim pickles a float) leaves the reading to the field-by-field path, with its result or error."""
    from cmmi_bench.metrics.navsim.metric_cache import _centerline, _Fields, _plain_ego_states
    from cmmi_bench.metrics.navsim.metric_cache_pickle import unpickle

    official = sorted(metric_cache_index(navsim_fixture / f"metric_cache_{version.value}").values())[:30]
    for path in [*official, *metric_cache_index(caches[version]).values()]:
        cache = unpickle(lzma.decompress(path.read_bytes()), str(path)).state
        histories = [cache["past_human_trajectory"]] if "past_human_trajectory" in cache else []
        for trajectory in [cache["trajectory"], *histories]:
            plain = _plain_ego_states(trajectory.args[0])
            if plain is None:  # ours may pickle what navsim never does (no cached rear axle): read field by field
                assert path not in official, f"{path}: navsim's ego states not read at once"
                continue
            for fast, checked in zip(plain, _checked_states(trajectory.args[0])):
                assert fast.dtype == checked.dtype and np.array_equal(fast, checked), path
        poses = cache["centerline"].args[0]
        checked = [[p.state["x"], p.state["y"]] for p in poses]
        assert shapely.get_coordinates(_centerline(_Fields("x", "t"), cache["centerline"])).tolist() == checked

    points = cache["trajectory"].args[0]
    points[3].state["_tire_steering_angle"] = 1  # an int: the checked path takes it as 1.0
    assert _plain_ego_states(points) is None
    times, states = _checked_states(points)
    assert states[3, 7] == 1.0 and states.dtype == np.float64
    poses[1].state["x"] = 7
    assert shapely.get_coordinates(_centerline(_Fields("x", "t"), cache["centerline"]))[1, 0] == 7.0
    poses[1].state["x"] = float("nan")
    with pytest.raises(InputError, match=r"centerline\[1\]\.x"):
        _centerline(_Fields("x", "t"), cache["centerline"])
