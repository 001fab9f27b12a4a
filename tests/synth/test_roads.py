"""Road networks: winding roads and bent junction arms, roadblocks that meet without a sliver, the shoulder."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from cmmi_bench.core.schema import MapLayer
from cmmi_bench.synth import polyline
from cmmi_bench.synth.roads import LANE_WIDTH_M, SHOULDER_M, Topology, build_road_network


@pytest.mark.parametrize("seed", range(4))
def test_a_winding_road_curves_both_ways_within_60_degrees_of_its_start(seed):
    net = build_road_network("m", Topology.curve, np.random.default_rng(seed), min_arm_length_m=300.0)
    lane = next(lane for lane in net.lanes.values() if not lane.predecessors)
    route = [lane.lane_id]
    while net.lanes[route[-1]].successors:
        route.append(net.lanes[route[-1]].successors[0])
    path = np.concatenate([net.lanes[x].centerline for x in route])
    heading = np.degrees(np.unwrap(polyline.headings(path)))
    kappa = polyline.curvature(polyline.resample(path))
    assert np.ptp(heading) > 40.0 and np.abs(heading - heading[0]).max() < 60.0 + 1.0
    assert (kappa > 1 / 150.0).any() and (kappa < -1 / 150.0).any()  # left and right
    assert float((np.abs(kappa) > 1 / 300.0).mean()) > 0.4  # curved more often than not


@pytest.mark.parametrize("topology", [Topology.four_way, Topology.t_junction])
def test_junction_arms_run_straight_out_of_the_junction_then_bend(topology):
    net = build_road_network("m", topology, np.random.default_rng(3), min_arm_length_m=300.0)
    bent = 0
    for lane in net.lanes.values():
        if lane.is_connector or not lane.lane_id.endswith("-0-f0"):
            continue  # an arm's first outgoing lane starts at the junction mouth
        route = [lane.lane_id]
        while net.lanes[route[-1]].successors:
            route.append(net.lanes[route[-1]].successors[0])
        path = polyline.resample(np.concatenate([net.lanes[x].centerline for x in route]))
        heading = np.degrees(np.unwrap(polyline.headings(path)))
        near = polyline.arc_length(path) < 50.0
        assert np.ptp(heading[near]) < 0.5  # straight past the stop line and the crossing
        assert np.abs(heading - heading[0]).max() < 25.0 + 1.0
        bent += np.ptp(heading) > 5.0
    assert bent >= 2


@pytest.mark.parametrize("seed", range(3))
def test_consecutive_roadblocks_meet_without_a_sliver(seed):
    """Every point of the seam between two sections' roadblocks lies inside their union (NAVSIM's drivable area)."""
    net = build_road_network("m", Topology.curve, np.random.default_rng(seed), min_arm_length_m=300.0)
    blocks = {e.element_id: e.geometry for e in net.elements if e.layer is MapLayer.roadblock}
    union = shapely.union_all(list(blocks.values()))
    seams = 0
    for lane in net.lanes.values():
        for nxt in lane.successors:
            a, b = blocks[lane.roadblock_id], blocks[net.lanes[nxt].roadblock_id]
            seam = shapely.intersection(a.boundary, b.boundary)
            points = shapely.line_interpolate_point(
                shapely.line_merge(seam), np.linspace(0.02, 0.98, 25), normalized=True
            )
            assert shapely.contains(union, points).all(), (lane.lane_id, nxt)
            seams += 1
    assert seams > 0


def test_the_kerb_is_a_shoulder_beyond_the_kerbside_lane():
    net = build_road_network("m", Topology.straight, np.random.default_rng(0), min_arm_length_m=200.0)
    kerbs = shapely.union_all([e.geometry for e in net.elements if e.layer is MapLayer.road_boundary])
    for lane in net.lanes.values():
        if lane.kerbside:
            middle = shapely.Point(polyline.interpolate(lane.centerline, 0.5 * lane.length_m))
            assert shapely.distance(middle, kerbs) == pytest.approx(0.5 * LANE_WIDTH_M + SHOULDER_M, abs=0.02)
