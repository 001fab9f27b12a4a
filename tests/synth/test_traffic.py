"""Scripted road users: a vehicle's halts, and a cut-in by a slower vehicle the ego catches up with."""

from __future__ import annotations

import numpy as np
import pytest

from cmmi_bench.core.taxonomy import Category
from cmmi_bench.synth import polyline
from cmmi_bench.synth.roads import Topology, build_road_network
from cmmi_bench.synth.traffic import (
    HALT_DECEL_MPS2,
    SIM_DT_S,
    CutIn,
    EgoState2D,
    Halt,
    SignalPlan,
    Traffic,
    Vehicle,
    route_path,
)

CAR = (4.5, 1.9, 1.6)


def _road(lanes_per_direction: int):
    """A straight road with the given number of lanes each way (the first seed that draws it)."""
    for seed in range(50):
        net = build_road_network("m", Topology.straight, np.random.default_rng(seed), min_arm_length_m=300.0)
        first = next(lane for lane in net.lanes.values() if not lane.predecessors and lane.left_id is None)
        count = 1
        while net.lanes[first.lane_id].right_id is not None and count < 3:
            first = net.lanes[first.right_id]
            count += 1
        if count == lanes_per_direction:
            return net
    raise AssertionError("no such road")


def _chain(net, lane_id):
    route = [lane_id]
    while net.lanes[route[-1]].successors:
        route.append(net.lanes[route[-1]].successors[0])
    return route


def _far_ego():
    return EgoState2D(np.full((4, 2), 1e4), -1e4, 0.0, 0.0)


def test_a_halting_vehicle_stops_at_its_halt_waits_and_drives_on():
    net = _road(1)
    route = _chain(net, next(lane.lane_id for lane in net.lanes.values() if not lane.predecessors))
    car = Vehicle("car-1", Category.car, CAR, tuple(route), 20.0, 10.0, 10.0, halts=(Halt(80.0, 3.0),))
    traffic = Traffic(net, SignalPlan(0), [car], [], [], {}, np.zeros((2, 2)))
    path, _, _ = route_path(net, route)
    speeds, fronts = [], []
    for k in range(200):
        traffic.step(k * SIM_DT_S, _far_ego())
        snap = traffic.snapshot()
        speeds.append(float(np.hypot(*snap.velocity[0])))
        s, _ = polyline.project(path, snap.pose[:1, :2])
        fronts.append(float(s[0]) + 0.5 * CAR[0])
    speeds, fronts = np.array(speeds), np.array(fronts)
    stopped = np.flatnonzero(speeds < 0.05)
    assert len(stopped), "never stops"
    assert 78.5 < fronts[stopped[0]] <= 80.0  # at the halt, front bumper first
    braking = np.diff(speeds)[speeds[1:] > 1.0] / SIM_DT_S
    assert braking.min() == pytest.approx(-HALT_DECEL_MPS2, abs=0.4)  # a firm stop, not an emergency one
    standing = int(np.argmax(speeds[stopped[0] :] > 0.05))
    assert standing * SIM_DT_S == pytest.approx(3.0, abs=0.45)  # waits (decisions every 0.2 s)
    assert speeds[-1] > 5.0  # and drives on


def test_a_slower_car_cuts_in_only_once_the_ego_has_closed_to_the_gap():
    net = _road(2)
    ego_lane = next(lane for lane in net.lanes.values() if not lane.predecessors and lane.left_id is not None)
    ego_route, beside = _chain(net, ego_lane.lane_id), _chain(net, ego_lane.left_id)
    path, _, starts = route_path(net, ego_route)
    gap_m = 12.0
    car = Vehicle(
        "event-car",
        Category.car,
        CAR,
        tuple(beside),
        60.0,
        5.0,
        5.0,
        cut_in=CutIn(tuple(ego_route), gap_m, 25.0, closing=True),
    )
    traffic = Traffic(net, SignalPlan(0), [car], [], [], starts, path)
    heading = polyline.headings(path)
    ego_front, ego_speed = 10.0, 10.0
    rows = []
    for k in range(150):
        i = int(ego_front / polyline.STEP_M)
        corners = np.repeat(path[i][None], 4, axis=0)  # the ego's position is all the trigger needs
        traffic.step(k * SIM_DT_S, EgoState2D(corners, ego_front, ego_speed, float(heading[i])))
        pose = traffic.snapshot().pose[0]
        s, lateral = polyline.project(path, pose[None, :2])
        rows.append((float(s[0]) - 0.5 * CAR[0] - ego_front, abs(float(lateral[0]))))
        ego_front += ego_speed * SIM_DT_S
        if float(s[0]) - 0.5 * CAR[0] - ego_front < 4.0:
            ego_speed = 5.0  # the ego has braked to the car's speed
    gaps, laterals = np.array(rows).T
    moving = np.flatnonzero(laterals < 3.3)
    assert len(moving), "never changes lane"
    assert (laterals[gaps > gap_m + 1.5] > 3.4).all()  # keeps its lane while the ego is still far
    assert gaps[moving[0]] <= gap_m + 1.0 and laterals[-1] < 0.5  # then changes into the ego's lane
