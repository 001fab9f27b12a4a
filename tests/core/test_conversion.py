"""The conversion driver: workers, resume, skip accounting and strict mode, for any adapter."""

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest
import shapely

from cmmi_bench.core.adapter import Adapter, SceneData
from cmmi_bench.core.conversion import convert
from cmmi_bench.core.errors import InputError
from cmmi_bench.core.schema import EgoState, MapElement, Pose, Sample, SensorRef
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
            Sample(f"{scene_id}/{k}", "synthetic", "train", scene_id, "log", "town", 10**15 + k, k,
                   EgoState(Pose([i, k, 0], [1, 0, 0, 0]), (1.0, 0.0), (0.0, 0.0), 0.0), map_id=map_id,
                   sensors=(SensorRef("CAM_FRONT", "camera", payload_path(f"{scene_id}/{k}.jpg"), "jpg", 10**15 + k,
                                      Pose.identity(), 4, 4, np.eye(3)),))
            for k in range(i % 3 + 1)
        ]  # fmt: skip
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
