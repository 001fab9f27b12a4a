"""The segmentation target from the per-process map cache equals the shapely rasteriser run the
way the loader ran it before the cache: ``rasterize_map(Dataset.local_map(sample, 1.5 r))``,
pixel for pixel, on every sample of the embedded dataset at both presets' grids."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cmmi_bench.core.rasterize import BevGrid, rasterize_map
from cmmi_bench.core.store import Dataset
from cmmi_bench.models.config import preset
from cmmi_bench.models.data import MAPS_KEPT, DrivingDataset

SAMPLES = Path(__file__).resolve().parents[2] / "data_samples" / "synthetic"


def _reference(raw: Dataset, token: str, r: float, res: float) -> np.ndarray:
    sample = raw.sample(token)
    grid = BevGrid(xbound=(-r + res / 2, r + res / 2, res), ybound=(-r + res / 2, r + res / 2, res))
    return rasterize_map(raw.local_map(sample, radius=r * 1.5), grid)


@pytest.mark.parametrize("name", ["tiny", "paper"])
def test_cached_map_rasterises_like_the_per_sample_read(name):
    config = preset(name)
    ds = DrivingDataset(SAMPLES, config)
    raw = Dataset(SAMPLES)
    drawn = 0
    for i, token in enumerate(ds.tokens):
        want = _reference(raw, token, config.bev_range, config.bev_resolution)
        got = ds._segmentation(raw.sample(token))
        assert got.dtype == bool and got.shape == want.shape == (
            len(config.seg_classes),
            config.seg_cells,
            config.seg_cells,
        )
        np.testing.assert_array_equal(got, want, err_msg=f"sample {i} ({token})")
        drawn += int(want.sum())
    assert drawn > 1000  # the samples are on mapped roads: the comparison is not of empty rasters
    assert 0 < len(ds._maps) <= MAPS_KEPT  # decoded maps are kept per process, a bounded number


def test_the_map_cache_does_not_travel_to_workers():
    import pickle

    ds = DrivingDataset(SAMPLES, preset("tiny"), limit=2)
    ds[0]
    assert ds._maps and not pickle.loads(pickle.dumps(ds))._maps
