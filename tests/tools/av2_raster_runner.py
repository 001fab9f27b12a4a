"""Rasterise with av2's own code; runs inside ``.venv-av2``.

Usage::

    .venv-av2/bin/python tests/tools/av2_raster_runner.py CASE_DIR [LOG_DIR]

Reads ``CASE_DIR/polygons.npz`` (``vertices_<i>`` (N, 2) int arrays and ``size`` (H, W)) and
writes ``CASE_DIR/pillow_masks.npz`` with ``mask_<i>``: each polygon alone, drawn by av2's
``get_mask_from_polygons`` (Pillow). With LOG_DIR it also writes ``CASE_DIR/roi.npz``: the
log's ROI raster (``array``) and its Sim(2) translation, as ``ArgoverseStaticMap`` builds them.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from av2.map.map_api import ArgoverseStaticMap
from av2.utils.raster import get_mask_from_polygons


def main(case: Path, log_dir: Path | None) -> None:
    polygons = np.load(case / "polygons.npz")
    height, width = (int(v) for v in polygons["size"])
    masks = {}
    for name in polygons.files:
        if name.startswith("vertices_"):
            masks["mask_" + name.removeprefix("vertices_")] = get_mask_from_polygons([polygons[name]], height, width)
    np.savez(case / "pillow_masks.npz", **masks)
    if log_dir is not None:
        avm = ArgoverseStaticMap.from_map_dir(log_dir / "map", build_raster=True)
        layer = avm.raster_roi_layer
        np.savez(case / "roi.npz", array=layer.array, t=layer.array_Sim2_city.t, s=layer.array_Sim2_city.s)


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]) if len(sys.argv) > 2 else None)
