"""The opt-in on-disk item cache: a cached item is the freshly built one, the key follows exactly
the inputs an item depends on (a changed preset never reads another's tensors), and files are
whole (written to a temporary name and renamed)."""

from __future__ import annotations

import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from cmmi_bench.core.store import Dataset
from cmmi_bench.models.config import preset
from cmmi_bench.models.data import INPUT_FIELDS, DrivingDataset, input_key

SAMPLES = Path(__file__).resolve().parents[2] / "data_samples" / "synthetic"


def _same(a: dict, b: dict) -> bool:
    return (
        a.keys() == b.keys()
        and a["token"] == b["token"]
        and all(
            a[k].dtype == b[k].dtype and torch.equal(a[k].nan_to_num(-1.0), b[k].nan_to_num(-1.0))
            for k in a
            if k != "token"
        )
    )


@pytest.mark.parametrize("name", ["tiny", "paper"])
def test_a_cached_item_is_the_built_item(tmp_path, name):
    fresh = DrivingDataset(SAMPLES, preset(name), limit=3)
    cached = DrivingDataset(SAMPLES, preset(name), limit=3, cache_dir=tmp_path)
    first = [cached[i] for i in range(3)]  # built and written
    files = sorted((tmp_path / cached.cache.key).glob("*.npz"))
    assert len(files) == 3 and not list(tmp_path.rglob(".*tmp*"))  # whole files only, no temporary left behind
    cached.build = None  # a second read must not build: it comes from the files
    again = [cached[i] for i in range(3)]
    for i in range(3):
        assert _same(first[i], fresh[i]) and _same(again[i], fresh[i])


def test_the_key_follows_the_item_inputs_only():
    ds = Dataset(SAMPLES)
    tiny = preset("tiny")
    key = input_key(tiny, ds, False)
    assert input_key(replace(tiny, lr=0.5, steps=3, dim=64, refine=False), ds, False) == key  # model-only fields
    changed = {
        "image_size": 32,
        "max_points": 100,
        "bev_range": 16.0,
        "bev_resolution": 0.5,
        "pillar_resolution": 0.5,
        "bev_stride": 4,
        "text_len": 8,
        "text_vocab": 99,
        "use_camera": False,
        "use_lidar": False,
        "detection_classes": tiny.detection_classes[:2],
        "seg_classes": tiny.seg_classes[::-1],
    }
    assert set(changed) == set(INPUT_FIELDS)
    for name, value in changed.items():
        assert input_key(replace(tiny, **{name: value}), ds, False) != key, name
    assert input_key(tiny, ds, True) != key  # zeros for a missing sensor are another item
    assert input_key(preset("paper"), ds, False) != key


def test_a_rewritten_dataset_gets_a_new_key(tmp_path):
    shutil.copytree(SAMPLES, tmp_path / "ds")
    before = input_key(preset("tiny"), Dataset(tmp_path / "ds"), False)
    manifest = tmp_path / "ds" / "manifest.json"
    manifest.write_text(manifest.read_text().replace('"generation": 0', '"generation": 1'))
    assert input_key(preset("tiny"), Dataset(tmp_path / "ds"), False) != before


def test_an_unreadable_file_is_rebuilt(tmp_path):
    ds = DrivingDataset(SAMPLES, preset("tiny"), limit=1, cache_dir=tmp_path)
    want = ds[0]
    path = ds.cache.path(ds.tokens[0])
    path.write_bytes(b"not a zip")
    assert _same(ds[0], want)
    with np.load(path) as z:  # and written again whole
        assert "heatmap" in z.files
