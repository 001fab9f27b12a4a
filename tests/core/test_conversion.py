"""The conversion driver: workers, resume, skip accounting and strict mode, for any adapter."""

import dataclasses
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest
import shapely

from cmmi_bench.core.adapter import Adapter, SceneData, SensorFiles
from cmmi_bench.core.conversion import QUOTED_REASONS, NothingConverted, convert, require_samples
from cmmi_bench.core.errors import InputError
from cmmi_bench.core.schema import Box3D, EgoState, MapElement, Pose, Sample, SensorRef
from cmmi_bench.core.store import Dataset, SourceInfo, payload_path
from cmmi_bench.core.validate import validate_dataset


class CountingAdapter(Adapter):
    """Scene ``i`` has ``i % 3 + 1`` samples, a camera payload and map ``town-(i % 2)``; scenes in ``bad`` fail."""

    name = "counting"

    def __init__(self, n: int, bad: Sequence[int] = ()) -> None:
        self.n, self.bad = n, tuple(bad)

    def source_info(self) -> SourceInfo:
        return SourceInfo("synthetic", "counting-1", options={"n": self.n, "bad": list(self.bad)})

    def scenes(self) -> list[str]:
        return [f"scene-{i:02d}" for i in range(self.n)]

    def convert_scene(self, scene_id: str) -> SceneData:
        i = int(scene_id.split("-")[1])
        if i in self.bad:
            raise InputError(f"/src/{scene_id}.json", "ego_pose", "a finite pose", record=f"{scene_id}/0", got="NaN")
        map_id = f"town-{i % 2}"
        samples = [
            Sample(
                f"{scene_id}/{k}",
                "synthetic",
                "train",
                scene_id,
                "log",
                "town",
                10**15 + k,
                k,
                EgoState(Pose([i, k, 0], [1, 0, 0, 0]), (1.0, 0.0), (0.0, 0.0), 0.0),
                map_id=map_id,
                sensors=(
                    SensorRef(
                        "CAM_FRONT",
                        "camera",
                        payload_path(f"{scene_id}/{k}.jpg"),
                        "jpg",
                        10**15 + k,
                        Pose.identity(),
                        4,
                        4,
                        np.eye(3),
                    ),
                ),
            )
            for k in range(i % 3 + 1)
        ]
        elements = [MapElement(map_id, "da", "drivable_area", shapely.box(-50, -50, 50, 50))]
        payloads = {f"{scene_id}/{k}.jpg": bytes([i, k]) for k in range(len(samples))}
        return SceneData(samples, {map_id: elements}, payloads)


def _bytes(root):
    ds = Dataset(root)
    return [p.read_bytes() for t in ("samples", "boxes", "sensors", "map") for p in ds.part_paths(t)]


def test_workers_give_the_same_dataset(tmp_path, monkeypatch):
    # spawned workers unpickle CountingAdapter by importing this module as tests.core.test_conversion
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[2]))
    one = convert(CountingAdapter(9), tmp_path / "one", workers=1, progress=False)
    two = convert(CountingAdapter(9), tmp_path / "two", workers=2, progress=False)
    assert one.counts == two.counts and one.counts["samples"] == sum(i % 3 + 1 for i in range(9))
    assert one.counts["map"] == 2  # each map written once
    assert _bytes(tmp_path / "one") == _bytes(tmp_path / "two")
    assert validate_dataset(tmp_path / "two").ok
    sample = Dataset(tmp_path / "two").sample("scene-04/1")
    assert (Dataset(tmp_path / "two").sensor_root / sample.sensors[0].path).read_bytes() == bytes([4, 1])


def test_bad_scenes_are_skipped_and_listed(tmp_path):
    manifest = convert(CountingAdapter(5, bad=[1, 3]), tmp_path, progress=False)
    assert manifest.scenes == ("scene-00", "scene-02", "scene-04")
    assert manifest.counts["skipped"] == 2
    skipped = {s["scene"]: s for s in manifest.skipped}
    assert skipped["scene-01"]["record"] == "scene-01/0" and "ego_pose" in skipped["scene-01"]["reason"]


def test_strict_stops_on_the_first_bad_scene(tmp_path):
    with pytest.raises(InputError, match="scene-01"):
        convert(CountingAdapter(5, bad=[1]), tmp_path, strict=True, progress=False)
    assert not (tmp_path / "manifest.json").exists()


def test_resume_converts_only_the_rest(tmp_path, monkeypatch):
    adapter = CountingAdapter(6)
    calls: list[str] = []
    original = CountingAdapter.convert_scene

    def crash_after_three(self, scene_id):
        if len(calls) == 3:
            raise KeyboardInterrupt  # the user pressed Ctrl-C
        calls.append(scene_id)
        return original(self, scene_id)

    monkeypatch.setattr(CountingAdapter, "convert_scene", crash_after_three)
    with pytest.raises(KeyboardInterrupt):
        convert(adapter, tmp_path / "ds", progress=False)
    monkeypatch.setattr(CountingAdapter, "convert_scene", original)
    convert(adapter, tmp_path / "ds", progress=False)
    convert(CountingAdapter(6), tmp_path / "ref", progress=False)
    assert _bytes(tmp_path / "ds") == _bytes(tmp_path / "ref")


class SharedMapAdapter(CountingAdapter):
    """Like CountingAdapter, but the two town maps are shared: scenes ship none, load_map gives them."""

    name = "shared-map"

    def __init__(self, n: int, bad: Sequence[int] = ()) -> None:
        super().__init__(n, bad)
        self.loaded: list[str] = []

    def convert_scene(self, scene_id: str) -> SceneData:
        data = super().convert_scene(scene_id)
        return SceneData(data.samples, {}, data.payloads)

    def load_map(self, map_id: str) -> list[MapElement]:
        self.loaded.append(map_id)
        return [MapElement(map_id, "da", "drivable_area", shapely.box(-50, -50, 50, 50))]


def test_shared_maps_are_loaded_once_and_survive_a_skipped_first_scene(tmp_path):
    # scene-00 (the first to use town-0) is bad: its map must still be written for scene-02
    adapter = SharedMapAdapter(4, bad=[0])
    manifest = convert(adapter, tmp_path / "ds", progress=False)
    assert manifest.counts["skipped"] == 1 and sorted(adapter.loaded) == ["town-0", "town-1"]
    ds = Dataset(tmp_path / "ds")
    assert set(ds.scan("map").select("map_id").collect()["map_id"].to_list()) == {"town-0", "town-1"}
    assert validate_dataset(tmp_path / "ds").ok


def test_an_adapter_without_shared_maps_names_the_missing_map(tmp_path):
    class Forgetful(SharedMapAdapter):
        def load_map(self, map_id: str) -> list[MapElement]:
            return Adapter.load_map(self, map_id)

    manifest = convert(Forgetful(2), tmp_path / "ds", progress=False)
    assert manifest.counts["skipped"] == 2 and "town-0" in manifest.skipped[0]["reason"]
    with pytest.raises(InputError, match="town-0"):
        convert(Forgetful(2), tmp_path / "strict", strict=True, progress=False)


class OutOfRangeAdapter(CountingAdapter):
    """Like CountingAdapter, but scene ``bad_value_scene`` holds one box whose point count is ``points``."""

    name = "out-of-range"

    def __init__(self, n: int, points: int, bad_value_scene: int = 1) -> None:
        super().__init__(n)
        self.points, self.bad_value_scene = points, bad_value_scene

    def source_info(self) -> SourceInfo:
        return SourceInfo("synthetic", "out-of-range-1", path="/src/out-of-range", options={"points": self.points})

    def convert_scene(self, scene_id: str) -> SceneData:
        data = super().convert_scene(scene_id)
        if int(scene_id.split("-")[1]) != self.bad_value_scene:
            return data
        first = data.samples[0]
        box = Box3D(
            f"{first.token}-b0",
            "track-0",
            "car",
            "car",
            (5.0, 0.0, 0.0),
            (4.0, 2.0, 1.5),
            0.0,
            (0.0, 0.0),
            num_lidar_points=self.points,
        )
        return SceneData([dataclasses.replace(first, boxes=(box,)), *data.samples[1:]], data.maps, data.payloads)


@pytest.mark.parametrize("points", [2**31, -(2**31) - 1, 2**40])
def test_a_value_its_column_cannot_hold_skips_the_scene_naming_the_field_and_the_record(tmp_path, points):
    manifest = convert(OutOfRangeAdapter(3, points), tmp_path / "ds", progress=False)
    assert manifest.scenes == ("scene-00", "scene-02") and manifest.counts["skipped"] == 1
    skipped = manifest.skipped[0]
    assert skipped["scene"] == "scene-01" and skipped["record"] == "scene-01/0-b0"
    assert (
        "/src/out-of-range" in skipped["reason"]
        and "boxes.num_lidar_points" in skipped["reason"]
        and str(points) in skipped["reason"]
    )
    with pytest.raises(InputError) as err:
        convert(OutOfRangeAdapter(3, points), tmp_path / "strict", strict=True, progress=False)
    assert (
        err.value.field == "boxes.num_lidar_points"
        and err.value.record == "scene-01/0-b0"
        and err.value.path == "/src/out-of-range"
    )
    # stopped before any part of scene-01 was written (boxes go first): only scene-00's parts are there
    assert [len(list((tmp_path / "strict" / t).glob("*.parquet"))) for t in ("boxes", "sensors", "samples")] == [
        1,
        1,
        1,
    ]


def test_the_int32_edges_are_held(tmp_path):
    for points in (2**31 - 1, -(2**31)):
        manifest = convert(OutOfRangeAdapter(2, points), tmp_path / str(points), progress=False)
        assert manifest.counts["skipped"] == 0
        assert Dataset(tmp_path / str(points)).sample("scene-01/0").boxes[0].num_lidar_points == points


class AbsentCameraAdapter(CountingAdapter):
    """Like CountingAdapter, but odd scenes' keyframes lack their camera file: kept without it, listed as absent."""

    name = "absent-camera"

    def convert_scene(self, scene_id: str) -> SceneData:
        data = super().convert_scene(scene_id)
        if int(scene_id.split("-")[1]) % 2 == 0:
            return data
        files = SensorFiles(require=False)
        samples = [
            dataclasses.replace(s, sensors=())
            for s in data.samples
            if not files.present(
                Path("/nowhere") / f"{s.token}.jpg", sample_token=s.token, channel="CAM_FRONT", rel=f"{s.token}.jpg"
            )
        ]
        return SceneData(samples, data.maps, {}, absent_sensors=tuple(files.absent))


def test_absent_sensors_are_counted_per_scene_and_channel_and_survive_a_resume(tmp_path, monkeypatch):
    expected = [
        {"scene": f"scene-{i:02d}", "channel": "CAM_FRONT", "keyframes": i % 3 + 1, "example": f"scene-{i:02d}/0.jpg"}
        for i in (1, 3)
    ]
    manifest = convert(AbsentCameraAdapter(5), tmp_path / "ref", progress=False)
    assert list(manifest.absent_sensors) == expected and manifest.counts["absent_sensors"] == sum(
        e["keyframes"] for e in expected
    )
    assert manifest.counts["samples"] == sum(i % 3 + 1 for i in range(5))  # no keyframe lost
    assert list(Dataset(tmp_path / "ref").manifest.absent_sensors) == expected  # as written to manifest.json

    original = AbsentCameraAdapter.convert_scene
    calls: list[str] = []

    def crash_after_two(self, scene_id):
        if len(calls) == 2:
            raise KeyboardInterrupt
        calls.append(scene_id)
        return original(self, scene_id)

    monkeypatch.setattr(AbsentCameraAdapter, "convert_scene", crash_after_two)
    with pytest.raises(KeyboardInterrupt):
        convert(AbsentCameraAdapter(5), tmp_path / "ds", progress=False)
    monkeypatch.setattr(AbsentCameraAdapter, "convert_scene", original)
    assert list(convert(AbsentCameraAdapter(5), tmp_path / "ds", progress=False).absent_sensors) == expected


def test_require_sensors_turns_an_absent_file_into_bad_input():
    with pytest.raises(InputError) as err:
        SensorFiles(require=True).present(Path("/nowhere/x.jpg"), sample_token="t0", channel="CAM_FRONT", rel="x.jpg")
    assert err.value.path == "/nowhere/x.jpg" and err.value.record == "t0/CAM_FRONT" and err.value.got == "no such file"


def test_a_conversion_without_samples_is_an_error_quoting_the_reasons(tmp_path):
    manifest = convert(CountingAdapter(5, bad=range(5)), tmp_path / "ds", progress=False)
    with pytest.raises(NothingConverted) as err:
        require_samples(tmp_path / "ds", manifest)
    message = str(err.value)
    assert err.value.exit_code == 2 and "wrote 0 samples" in message and "5 skipped as bad input" in message
    assert message.count("ego_pose") == QUOTED_REASONS and f"and {5 - QUOTED_REASONS} more" in message
    assert (
        require_samples(tmp_path / "ok", convert(CountingAdapter(1), tmp_path / "ok", progress=False)).counts["samples"]
        == 1
    )


def test_a_record_validate_would_flag_never_enters_the_store(tmp_path):
    """An absurd box (1e6 m long) is caught by the validator's record checks before its scene is written."""

    class Absurd(OutOfRangeAdapter):
        def convert_scene(self, scene_id: str) -> SceneData:
            data = super().convert_scene(scene_id)
            if scene_id != "scene-01":
                return data
            first = data.samples[0]
            box = dataclasses.replace(first.boxes[0], size=np.array([1e6, 2.0, 1.5]))
            return SceneData([dataclasses.replace(first, boxes=(box,)), *data.samples[1:]], data.maps, data.payloads)

    manifest = convert(Absurd(3, 10), tmp_path / "ds", progress=False)
    assert manifest.scenes == ("scene-00", "scene-02") and manifest.skipped[0]["record"] == "scene-01/0#0"
    assert (
        "size not in (0, 60] m" in manifest.skipped[0]["reason"]
        and "/src/out-of-range" in manifest.skipped[0]["reason"]
    )
    assert validate_dataset(tmp_path / "ds").ok
    with pytest.raises(InputError) as err:
        convert(Absurd(3, 10), tmp_path / "strict", strict=True, progress=False)
    assert err.value.field == "boxes" and err.value.record == "scene-01/0#0"
