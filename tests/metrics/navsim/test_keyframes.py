"""A batch's keyframes read as columns agree with the dataset's Sample objects."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cmmi_bench.core.errors import InputError
from cmmi_bench.core.geometry import se2_from_frame
from cmmi_bench.core.scenes import navtest_tokens
from cmmi_bench.core.store import Dataset
from cmmi_bench.metrics.navsim.keyframes import is_agent_category, read_keyframes

DATA = Path(__file__).resolve().parents[3] / "data_samples" / "synthetic"
FORWARD, BACKWARD = 8, 3


@pytest.fixture(scope="module")
def dataset() -> Dataset:
    return Dataset(DATA)


def _walk(dataset, token, steps, link):
    chain = [token]
    for _ in range(steps):
        chain.append(None if chain[-1] is None else getattr(dataset.sample(chain[-1]), link))
    return chain


def test_chains_and_sample_columns_match_the_samples(dataset):
    tokens = navtest_tokens(dataset)
    frames = read_keyframes(dataset, tokens, forward=FORWARD, backward=BACKWARD)
    for i, token in enumerate(tokens):
        for rows, steps, link in ((frames.forward, FORWARD, "next_token"), (frames.backward, BACKWARD, "prev_token")):
            expected = _walk(dataset, token, steps, link)
            assert [frames.tokens[r] if r >= 0 else None for r in rows[i]] == expected
    for row, sample in zip(range(len(frames.tokens)), dataset.samples(frames.tokens)):
        pose = sample.ego.pose
        np.testing.assert_allclose(frames.pose[row], [*pose.translation[:2], pose.yaw], rtol=0, atol=1e-12)
        assert frames.timestamp_us[row] == sample.timestamp_us
        np.testing.assert_array_equal(frames.velocity[row], sample.ego.velocity)
        np.testing.assert_array_equal(frames.acceleration[row], sample.ego.acceleration)
        np.testing.assert_array_equal(frames.future[row], sample.ego_future.poses)
        np.testing.assert_array_equal(frames.future_valid[row], sample.ego_future.valid)
        assert frames.map_id[row] == sample.map_id
        assert frames.route_lane_ids[row] == sample.route_lane_ids
        assert frames.traffic_lights[row] == tuple((t.lane_connector_id, t.state.value) for t in sample.traffic_lights)


def test_boxes_are_the_samples_boxes_in_the_global_frame(dataset):
    tokens = navtest_tokens(dataset)
    frames = read_keyframes(dataset, tokens, forward=FORWARD, backward=BACKWARD)
    on_forward = set(frames.forward[frames.forward >= 0].tolist())
    boxes = frames.boxes
    seen_tracks: dict[str, int] = {}
    for row, sample in zip(range(len(frames.tokens)), dataset.samples(frames.tokens)):
        mine = slice(boxes.start[row], boxes.start[row + 1])
        if row not in on_forward:
            assert boxes.start[row] == boxes.start[row + 1]  # boxes are read for forward samples only
            continue
        assert boxes.start[row + 1] - boxes.start[row] == len(sample.boxes)
        origin = (*sample.ego.pose.translation[:2], sample.ego.pose.yaw)
        for box, track, moved, velocity, agent, future, valid in zip(
            sample.boxes,
            boxes.track[mine],
            boxes.boxes[mine],
            boxes.velocity[mine],
            boxes.is_agent[mine],
            boxes.future[mine],
            boxes.future_valid[mine],
        ):
            assert seen_tracks.setdefault(box.track_id, int(track)) == track  # equal ids, equal codes
            centre = se2_from_frame(np.array([*box.center[:2], box.yaw]), origin)
            np.testing.assert_allclose(moved[:2], centre[:2], rtol=0, atol=1e-9)
            np.testing.assert_allclose(np.cos(moved[2] - centre[2]), 1.0, rtol=0, atol=1e-12)
            np.testing.assert_array_equal(moved[3:], box.size[:2])
            c, s = np.cos(origin[2]), np.sin(origin[2])
            vx, vy = np.nan_to_num(box.velocity)
            np.testing.assert_allclose(velocity, [c * vx - s * vy, s * vx + c * vy], rtol=0, atol=1e-12)
            assert agent == is_agent_category(box.category)
            np.testing.assert_allclose(future[:, :3], se2_from_frame(box.future.poses, origin), rtol=0, atol=1e-9)
            np.testing.assert_array_equal(valid, box.future.valid)
    assert len(set(seen_tracks.values())) == len(seen_tracks)  # distinct ids, distinct codes


def test_reading_parts_answers_as_the_whole_dataset(dataset):
    tokens = navtest_tokens(dataset)
    parts = dataset.sample_parts()
    part_of = dict(zip(parts["token"].to_list(), parts["part"].to_list()))
    whole = read_keyframes(dataset, tokens, forward=FORWARD, backward=BACKWARD)
    for chosen in (sorted({part_of[t] for t in tokens}), [part_of[tokens[0]]], []):  # right, too few, none
        read = read_keyframes(dataset, tokens, forward=FORWARD, backward=BACKWARD, parts=chosen)
        for name in ("tokens", "forward", "backward", "pose", "future", "map_id", "traffic_lights"):
            np.testing.assert_array_equal(
                np.asarray(getattr(read, name), dtype=object), np.asarray(getattr(whole, name), dtype=object)
            )
        np.testing.assert_array_equal(read.boxes.boxes, whole.boxes.boxes)
        np.testing.assert_array_equal(read.boxes.start, whole.boxes.start)


def test_unknown_tokens_are_an_input_error(dataset):
    with pytest.raises(InputError, match="token"):
        read_keyframes(dataset, ["no-such-token"], forward=FORWARD, backward=BACKWARD)
    with pytest.raises(InputError, match="token"):
        read_keyframes(dataset, ["no-such-token"], forward=FORWARD, backward=BACKWARD, parts=[])
