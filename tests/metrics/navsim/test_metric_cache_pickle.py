"""Pickled shapely geometries: kept as views of their WKB, parsed in bulk, box corners read straight from the bytes."""

from __future__ import annotations

import io
import lzma
import pickle

import numpy as np
import pytest
import shapely

from cmmi_bench.core.errors import InputError
from cmmi_bench.metrics.navsim.metric_cache import metric_cache_index, read_metric_cache
from cmmi_bench.metrics.navsim.metric_cache_pickle import NavsimUnpickler, parse_geometries, polygon_rings, unpickle
from cmmi_bench.metrics.protocols import NavsimVersion


def _loaded(value: object) -> object:
    return NavsimUnpickler(io.BytesIO(pickle.dumps(value, protocol=pickle.HIGHEST_PROTOCOL)), "x.pkl").load()


def _boxes(count: int, seed: int) -> list[shapely.Polygon]:
    """Oriented boxes as nuPlan's ``OrientedBox.geometry`` builds them: corners FL, RL, RR, FR."""
    rng = np.random.default_rng(seed)
    boxes = []
    for x, y, heading, length, width in zip(
        *rng.uniform(-5e5, 5e5, (2, count)), rng.uniform(-np.pi, np.pi, count), *rng.uniform(0.3, 20, (2, count))
    ):
        along, across = np.array([np.cos(heading), np.sin(heading)]), np.array([-np.sin(heading), np.cos(heading)])
        corners = [
            np.array([x, y]) + along * a * length / 2 + across * c * width / 2
            for a, c in ((1, 1), (-1, 1), (-1, -1), (1, -1))
        ]
        boxes.append(shapely.Polygon(corners))
    return boxes


def test_pickled_geometries_are_views_of_their_wkb_and_parse_back_equal():
    shapes = [*_boxes(3, 0), shapely.Point(1, 2), shapely.box(0, 0, 4, 4).difference(shapely.box(1, 1, 2, 2))]
    loaded = _loaded(shapes)
    assert all(type(value) is memoryview for value in loaded)
    parsed = parse_geometries(loaded)
    assert [shapely.to_wkb(g) for g in parsed] == [shapely.to_wkb(g) for g in shapes]


def test_box_corners_from_the_wkb_are_shapely_coordinates_bit_for_bit():
    boxes = _boxes(200, 1)
    rings = polygon_rings(_loaded(boxes))
    assert rings is not None and rings.dtype == np.float64
    expected = shapely.get_coordinates(shapely.get_exterior_ring(np.array(boxes, dtype=object))).reshape(-1, 5, 2)
    np.testing.assert_array_equal(rings, expected)


@pytest.mark.parametrize(
    "wkb",
    [
        shapely.to_wkb(shapely.box(0, 0, 1, 1), byte_order=0),  # big-endian
        shapely.to_wkb(shapely.set_srid(shapely.box(0, 0, 1, 1), 4326), include_srid=True),
        shapely.to_wkb(shapely.Polygon([(0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)])),  # 3-D
        shapely.to_wkb(shapely.Polygon([(0, 0), (1, 0), (1, 1), (0.5, 2), (0, 1)])),  # 6 points
        shapely.to_wkb(shapely.Point(0, 0)),
        shapely.to_wkb(shapely.box(0, 0, 1, 1))[:-8] + np.float64(7.0).tobytes(),  # ring not closed
    ],
)
def test_anything_but_a_plain_box_is_left_to_shapely(wkb):
    box = shapely.to_wkb(shapely.box(0, 0, 1, 1))
    assert polygon_rings([memoryview(box)]) is not None
    assert polygon_rings([memoryview(box), memoryview(wkb)]) is None
    assert polygon_rings([memoryview(box), None]) is None
    assert polygon_rings([]) is None


def test_values_that_are_no_geometry_or_wkb_that_geos_cannot_read_are_refused():
    with pytest.raises(ValueError, match="not a pickled shapely geometry"):
        parse_geometries([memoryview(shapely.to_wkb(shapely.Point(0, 0))), None])
    with pytest.raises(ValueError, match="GEOS cannot read"):
        parse_geometries([memoryview(b"\x01\x03\x00\x00\x00garbage")])


class _WkbOfAnInteger:
    def __reduce__(self):
        return shapely.from_wkb, (10**12,)  # memoryview(10**12) raises: nothing allocated


def test_a_geometry_of_something_other_than_bytes_is_refused():
    with pytest.raises(InputError, match="valid pickle"):
        unpickle(pickle.dumps(_WkbOfAnInteger()), "x.pkl")


@pytest.mark.parametrize(("occurrence", "field"), [(0, "observation._occupancy_maps"), (-1, "drivable_area_map")])
def test_a_corrupt_polygon_of_an_official_cache_names_its_field(navsim_fixture, tmp_path, occurrence, field):
    """The first WKB of a v1.1 cache is an occupancy-map box, the last one a drivable-map polygon."""
    source = sorted(metric_cache_index(navsim_fixture / "metric_cache_v1").values())[0]
    data = bytearray(lzma.decompress(source.read_bytes()))
    header = bytes([1, 3, 0, 0, 0, 1, 0, 0, 0])
    at = [i for i in range(len(data)) if data.startswith(header, i)][occurrence]
    data[at + 1] = 0x63  # an unknown geometry type
    path = tmp_path / "log" / "unknown" / source.parent.name / "metric_cache.pkl"
    path.parent.mkdir(parents=True)
    path.write_bytes(lzma.compress(bytes(data), preset=0))
    with pytest.raises(InputError, match=field):
        read_metric_cache(path, NavsimVersion.V1)
