"""``cmmi_bench.metrics.open_loop`` against hand-worked cases of each reference's indexing.

Every expected value below is worked by hand from the reference code's rules (cited per test),
not by running the code under test. Inputs are x forward / y left (m).

Worked constants
----------------
* 0.5 m grids (UniAD / ST-P3 / VAD): ``bx = -49.75``. Footprint length -4.084/2 + 0.5 .. 4.084/2 + 0.5
  = -1.542 .. 2.542 m → (p + 49.75) / 0.5 = 96.416 .. 104.584 → rr = 97..104; width ±0.925 m →
  97.65 .. 101.35 → cc = 98..101 (32 cells). UniAD: row = trunc(2 x_fwd + rr), col = trunc(2 x_right + cc)
  with x_right = -y_left; VAD: row = trunc(200 - (2 x_fwd + rr)).
* 0.1 m grids (BEV-Planner / OmniDrive): ``bx = -49.95``. Length -2.042 + 1.485793 .. 2.042 + 1.485793
  = -0.556207 .. 3.527793 → 493.94 .. 534.78 → 494..534 along x; width → 490.25 .. 508.75 → 491..508
  along y. occupancy[n, t, y cell, x cell].
"""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest
from typer.testing import CliRunner

from cmmi_bench.cli.eval import app as eval_app
from cmmi_bench.core.metric_report import read_report
from cmmi_bench.metrics import open_loop as ol


def straight(n: int = 1, step_m: float = 1.0) -> np.ndarray:
    """(n, 6, 2) waypoints driving straight ahead, ``step_m`` per 0.5 s."""
    return np.tile(np.arange(1, 7, dtype=float)[None, :, None] * [step_m, 0.0], (n, 1, 1))


def grid(size: int, n: int = 1, steps: int = 6) -> np.ndarray:
    return np.zeros((n, steps, size, size), dtype=bool)


# --------------------------------------------------------------------------------------------
# constants


def test_conventions_constants():
    uniad, bev = ol.convention_spec("uniad"), ol.convention_spec("bev-planner")
    assert (uniad.grid_size, uniad.resolution_m, uniad.ego_length_m, uniad.ego_width_m, uniad.ego_offset_m) == (
        200,
        0.5,
        4.084,
        1.85,
        0.5,
    )
    assert (bev.grid_size, bev.resolution_m, bev.ego_offset_m) == (1000, 0.1, 0.5 + 0.985793)
    assert [c.value for c in ol.Convention] == ["uniad", "stp3", "vad", "bev-planner", "omnidrive"]
    with pytest.raises(ValueError):
        ol.convention_spec("navsim")


@pytest.mark.parametrize(
    ("convention", "rows", "cols"),
    [
        ("uniad", range(97, 105), range(98, 102)),
        ("vad", range(97, 105), range(98, 102)),
        ("bev-planner", range(494, 535), range(491, 509)),
    ],
)
def test_footprint_cells(convention, rows, cols):
    cells = ol.ego_footprint_cells(ol.convention_spec(convention))
    assert {tuple(c) for c in cells.tolist()} == {(a, b) for a in rows for b in cols}


# --------------------------------------------------------------------------------------------
# the ego-box raster of each layout


def test_uniad_box_at_origin_and_layout():
    rows, cols = ol.ego_box_cells(np.zeros((1, 1, 2)), ol.convention_spec("uniad"))
    assert set(rows.ravel().tolist()) == set(range(97, 105)) and set(cols.ravel().tolist()) == set(range(98, 102))
    # 1 m to the LEFT = lidar x -1 → cols 98-2 .. 101-2.
    _, cols = ol.ego_box_cells(np.array([[[0.0, 1.0]]]), ol.convention_spec("uniad"))
    assert set(cols.ravel().tolist()) == set(range(96, 100))


def test_uniad_truncates_the_forward_position():
    occ = grid(200, steps=1)
    occ[0, 0, 105, 99] = True  # one row beyond the box at the origin (rows 97..104)
    spec = ol.convention_spec("uniad")
    # x = 0.49 → trunc(0.98 + rr) = rr: rows 97..104, no hit; x = 0.5 → rows 98..105, hit.
    assert ol.box_hits(np.array([[[0.49, 0.0]]]), occ, spec).tolist() == [[False]]
    assert ol.box_hits(np.array([[[0.5, 0.0]]]), occ, spec).tolist() == [[True]]


def test_vad_rows_are_flipped_and_round_the_forward_position_up():
    spec = ol.convention_spec("vad")
    rows, _ = ol.ego_box_cells(np.zeros((1, 1, 2)), spec)
    assert set(rows.ravel().tolist()) == set(range(96, 104))  # 200 - (97..104)
    # x = 0.4: trunc(200 - 0.8 - rr) = 199 - rr → rows 95..102: one row ahead already.
    occ = grid(200, steps=1)
    occ[0, 0, 95, 99] = True
    assert ol.box_hits(np.zeros((1, 1, 2)), occ, spec).tolist() == [[False]]
    assert ol.box_hits(np.array([[[0.4, 0.0]]]), occ, spec).tolist() == [[True]]


def test_out_of_grid_indices_clip_to_the_border():
    occ = grid(200, steps=1)
    occ[0, 0, 199, 99] = True
    # x = 60 m: rows 120 + 97.. > 199, clipped to 199 (UniAD planning_metrics.py np.clip).
    assert ol.box_hits(np.array([[[60.0, 0.0]]]), occ, ol.convention_spec("uniad")).tolist() == [[True]]


def test_bev_planner_yaw_from_displacement():
    spec = ol.convention_spec("bev-planner")
    # (0, 2): displacement 2 m at 90° → the footprint turns: x cells 999 - (491..508) = 491..508,
    # y cells 20 + (494..534) = 514..554.
    rows, cols = ol.ego_box_cells(np.array([[[0.0, 2.0]]]), spec)
    assert set(rows.ravel().tolist()) == set(range(514, 555)) and set(cols.ravel().tolist()) == set(range(491, 509))
    # (0, 0.9): displacement < 1 m → yaw 0: y cells trunc(9 + 491..508) = 500..517, x cells 494..534.
    rows, cols = ol.ego_box_cells(np.array([[[0.0, 0.9]]]), spec)
    assert set(rows.ravel().tolist()) == set(range(500, 518)) and set(cols.ravel().tolist()) == set(range(494, 535))


def test_displacement_yaw_is_not_carried_over():
    yaw = ol.displacement_yaw(np.array([[[0.0, 2.0], [0.0, 2.5], [0.0, 4.0]]]))
    np.testing.assert_allclose(yaw, [[np.pi / 2, 0.0, np.pi / 2]], atol=1e-6)


def test_bev_planner_hits_through_the_turned_box():
    occ = grid(1000, steps=1)
    occ[0, 0, 550, 500] = True  # y cell 550, x cell 500
    spec = ol.convention_spec("bev-planner")
    assert ol.box_hits(np.array([[[0.0, 2.0]]]), occ, spec).tolist() == [[True]]
    # At yaw 0 the same box centre would cover y cells 511..528 only.
    assert ol.box_hits(np.array([[[0.0, 0.9]]]), occ, spec).tolist() == [[False]]


# --------------------------------------------------------------------------------------------
# aggregation: value at the step vs mean up to the horizon vs any hit


HITS_AT_STEP_2 = np.array([[0, 1, 0, 0, 0, 0]], dtype=float)  # a hit at 1.0 s only


@pytest.mark.parametrize(
    ("convention", "expected"),
    [
        ("uniad", [1.0, 0.0, 0.0]),  # value[1], value[3], value[5]
        ("stp3", [1 / 2, 1 / 4, 1 / 6]),  # mean over steps 1..2k
        ("vad", [1 / 2, 1 / 4, 1 / 6]),
        ("bev-planner", [1.0, 1.0, 1.0]),  # any hit in steps 1..2k
        ("omnidrive", [1.0, 1.0, 1.0]),
    ],
)
def test_aggregation_on_the_same_per_step_hits(convention, expected):
    values = ol.aggregate_horizons(HITS_AT_STEP_2, np.array([True]), ol.convention_spec(convention), any_hit=True)
    np.testing.assert_allclose(values, [expected])


def test_uniad_and_stp3_collision_differ_on_the_same_input():
    occ = grid(200)
    occ[0, 3, 110, 99] = True  # at 2.0 s: x = 3 m → rows 6 + 97..104 = 103..110
    pred = np.zeros((1, 6, 2))
    pred[0, 3] = [3.0, 0.0]
    gt = np.zeros((1, 6, 2))  # standing still: its box (rows 97..104) misses the cell
    np.testing.assert_allclose(ol.collision_rate(pred, gt, occ, "uniad"), [0.0, 100.0, 0.0, 100 / 3])
    np.testing.assert_allclose(ol.collision_rate(pred, gt, occ, "stp3"), [0.0, 25.0, 100 / 6, (25 + 100 / 6) / 3])
    # VAD's rows are flipped: the same cell lies behind the ego there.
    np.testing.assert_allclose(ol.collision_rate(pred, gt, occ, "vad"), [0.0, 0.0, 0.0, 0.0])
    occ_vad = grid(200)
    occ_vad[0, 3, 90, 99] = True  # 200 - (6 + 104) = 90
    np.testing.assert_allclose(ol.collision_rate(pred, gt, occ_vad, "vad"), [0.0, 25.0, 100 / 6, (25 + 100 / 6) / 3])


def test_steps_where_the_gt_collides_are_excluded_but_counted():
    occ = grid(200, n=2)
    occ[:, 3, 110, 99] = True
    pred = np.zeros((2, 6, 2))
    pred[:, 3] = [3.0, 0.0]
    gt = np.zeros((2, 6, 2))
    gt[1, 3] = [3.0, 0.0]  # sample 1's GT hits the cell too → its step is not counted
    np.testing.assert_allclose(ol.collision_rate(pred, gt, occ, "uniad"), [0.0, 50.0, 0.0, 50 / 3])


def test_bev_planner_collision_any_hit_and_valid_samples_only():
    occ = grid(1000, n=2)
    pred = straight(2, step_m=0.5)  # 0.5 m per step: every displacement < 1 m → yaw 0
    # Step 2 (index 1): x = 1 m → x cells trunc(10 + 494..534) = 504..544; y cells 491..508.
    occ[:, 1, 500, 540] = True
    gt = np.zeros((2, 6, 2))
    gt[:, :, 1] = -10.0  # 10 m to the right: y cells 391..408, never on the obstacle
    valid = np.ones((2, 6), dtype=bool)
    valid[1, 5] = False  # sample 1 has an incomplete future: dropped entirely
    np.testing.assert_allclose(ol.collision_rate(pred, gt, occ, "bev-planner", valid), [100.0, 100.0, 100.0, 100.0])
    np.testing.assert_allclose(ol.collision_rate(pred, gt, occ, "omnidrive", valid), [100.0, 100.0, 100.0, 100.0])


# --------------------------------------------------------------------------------------------
# L2


def test_l2_error_masks_invalid_steps():
    per_step = ol.l2_error(np.full((1, 3, 2), [3.0, 4.0]), np.zeros((1, 3, 2)), np.array([[True, False, True]]))
    assert per_step.tolist() == [[5.0, 0.0, 5.0]]


def test_l2_with_an_invalid_step_per_convention():
    gt = straight(2)
    pred = gt + [3.0, 4.0]  # 5 m off at every step
    valid = np.ones((2, 6), dtype=bool)
    valid[0, 1] = False  # sample 0: step 2 (1.0 s) invalid
    summaries = {
        c: ol.evaluate_open_loop(pred, gt, valid, convention=c).summary() for c in ("uniad", "stp3", "vad", "omnidrive")
    }
    # UniAD: masked step → 0 but counted: step 2 = (0 + 5) / 2 = 2.5; steps 4, 6 = 5.
    assert [summaries["uniad"][k] for k in ("l2_1s", "l2_2s", "l2_3s")] == [2.5, 5.0, 5.0]
    assert summaries["uniad"]["l2_avg"] == pytest.approx(12.5 / 3)
    # ST-P3 strategy: mean of per-step values (5, 2.5, 5, 5, 5, 5) up to the horizon.
    assert [summaries["stp3"][k] for k in ("l2_1s", "l2_2s", "l2_3s")] == pytest.approx([3.75, 17.5 / 4, 27.5 / 6])
    # VAD / OmniDrive: sample 0 is not fut_valid → only sample 1, ADE 5.
    for c in ("vad", "omnidrive"):
        assert [summaries[c][k] for k in ("l2_1s", "l2_2s", "l2_3s", "l2_avg")] == [5.0, 5.0, 5.0, 5.0]


def test_summary_keys_and_missing_metrics_are_none():
    summary = ol.evaluate_open_loop(straight(), straight(), convention="uniad").summary()
    assert list(summary) == [f"{m}_{h}" for m in ("l2", "collision", "intersection") for h in ("1s", "2s", "3s", "avg")]
    assert summary["collision_1s"] is None and summary["intersection_avg"] is None and summary["l2_avg"] == 0.0


def test_shapes_are_checked():
    with pytest.raises(ValueError, match="occupancy"):
        ol.collision_rate(straight(), straight(), grid(200), "bev-planner")
    with pytest.raises(ValueError, match=r"\(N, 6, 2\)"):
        ol.evaluate_open_loop(np.zeros((1, 5, 2)), np.zeros((1, 5, 2)))
    with pytest.raises(ValueError, match="intersection"):
        ol.intersection_per_step(straight(), straight(), np.zeros((1, 200, 200), bool), ol.convention_spec("uniad"))


# --------------------------------------------------------------------------------------------
# intersection


def test_bev_planner_boundary_hit():
    pred = straight(step_m=0.5)  # x = 0.5 .. 3 m, every displacement < 1 m → yaw 0
    pred[0, 4:, 1] = 0.3  # steps 5, 6 drift 0.3 m left: y cells trunc(3 + 491..508) = 494..511
    gt = straight(step_m=0.5)  # y cells 491..508
    boundary = np.zeros((1, 1000, 1000), dtype=bool)
    boundary[0, 510, :] = True  # a boundary line along x, 0.1 m left of the GT box's edge row
    np.testing.assert_allclose(ol.intersection_rate(pred, gt, boundary, "bev-planner"), [0.0, 0.0, 100.0, 100 / 3])
    # The GT crossing the same line at those steps cancels them (Q4).
    np.testing.assert_allclose(ol.intersection_rate(pred, pred, boundary, "bev-planner"), [0.0, 0.0, 0.0, 0.0])


def test_omnidrive_footprint_corners():
    corners = ol.omnidrive_footprint_corners(np.array([[[0.0, 0.5]] + [[0.0, 1.0]] * 5]))
    # t = 0: centre (1.485793, 0), heading 0: x ∈ [-0.554207, 3.525793] → u = 494, 535; y ±0.925 → v = 491, 509.
    assert corners[0, 0].tolist() == [[535, 509], [535, 491], [494, 491], [494, 509]]
    # Step 1 heads left (atan2(0.5, 0) = 90°, no 1 m rule): centre (1.485793, 0.5), the 4.08 m side
    # along y: x ∈ 1.485793 ∓ 0.925 → u = round(505.608) = 506, round(524.108) = 524; y = 0.5 ± 2.04 → v = 525, 485.
    assert corners[0, 1].tolist() == [[506, 525], [524, 525], [524, 485], [506, 485]]


def test_omnidrive_off_drivable_and_start_already_off():
    pred = straight(step_m=2.0)  # x = 2, 4, .., 12 m; box front = x + 3.525793
    drivable = np.ones((1, 1000, 1000), dtype=bool)
    drivable[0, :, 600:] = (
        False  # u ≥ 600 (x ≥ 9.95 m) off-road: front u = round((x + 53.525793) / 0.1) ≥ 600 from x = 8
    )
    np.testing.assert_allclose(ol.intersection_rate(pred, pred, drivable, "omnidrive"), [0.0, 100.0, 100.0, 200 / 3])
    # The t = 0 footprint (u 494..535) already off the drivable area → the sample never counts (Q10).
    drivable[0, :, 494] = False
    np.testing.assert_allclose(ol.intersection_rate(pred, pred, drivable, "omnidrive"), [0.0, 0.0, 0.0, 0.0])


# --------------------------------------------------------------------------------------------
# CLI


def test_cli_nuscenes_plan_arrays(tmp_path):
    occ = grid(200)
    occ[0, 3, 110, 99] = True
    pred = np.zeros((1, 6, 2))
    pred[0, 3] = [3.0, 0.0]
    np.savez(tmp_path / "plan.npz", pred=pred, gt=np.zeros((1, 6, 2)), occupancy=occ, gt_valid=np.ones((1, 6), bool))
    out = tmp_path / "out"
    res = CliRunner().invoke(
        eval_app, ["nuscenes-plan", "--arrays", str(tmp_path / "plan.npz"), "--convention", "stp3", "--out", str(out)]
    )
    assert res.exit_code == 0, res.output
    report = read_report(out)
    assert (report.protocol, report.protocol_version) == ("nuscenes-open-loop", "stp3")
    assert report.summary["collision_2s"] == pytest.approx(25.0) and report.summary["intersection_1s"] is None
    per_sample = pl.read_parquet(out / "per_sample.parquet")
    assert per_sample["collision_2s"].to_list() == [0.25] and per_sample["counted"].to_list() == [True]


def test_cli_nuscenes_plan_rejects_bad_arrays_and_pending_data_mode(tmp_path):
    np.savez(tmp_path / "bad.npz", pred=np.zeros((1, 6, 2)), gt=np.zeros((1, 6, 2)), occupancy=grid(200))
    res = CliRunner().invoke(
        eval_app,
        [
            "nuscenes-plan",
            "--arrays",
            str(tmp_path / "bad.npz"),
            "--convention",
            "omnidrive",
            "--out",
            str(tmp_path / "o"),
        ],
    )
    assert res.exit_code != 0 and not (tmp_path / "o" / "metrics.json").exists()
    res = CliRunner().invoke(
        eval_app,
        [
            "nuscenes-plan",
            "--data",
            str(tmp_path),
            "--pred",
            "run",
            "--convention",
            "uniad",
            "--out",
            str(tmp_path / "o"),
        ],
    )
    assert res.exit_code != 0 and not (tmp_path / "o" / "metrics.json").exists()


# --------------------------------------------------------------------------------------------
# the vectorised box test against a step-by-step restatement of the references' loops


def _restated_box_hits(traj: np.ndarray, occupancy: np.ndarray, convention: str) -> np.ndarray:
    """One sample and one step at a time, in the reference's own axes and float32 tensor arithmetic.

    UniAD/VAD: (x_right, y_fwd) = (-y, x); swap to (y_fwd, x_right), divide by d in float32, add the
    footprint (rr, cc), truncate (VAD: 200 - ...), clip, read seg[t, r, c]. BEV-Planner: per step,
    heading from the displacement (0 under 1 m), footprint relative to bx/d rotated by -heading's
    matrix on the right, rounded, shifted by traj/d, truncated, clipped, read seg[t, c, r].
    """
    spec = ol.convention_spec(convention)
    footprint = ol.ego_footprint_cells(spec)
    d = np.float32(spec.resolution_m)
    size = spec.grid_size
    hits = np.zeros(traj.shape[:2], dtype=bool)
    for n in range(traj.shape[0]):
        previous = np.zeros(2, dtype=np.float32)
        for t in range(traj.shape[1]):
            x_fwd, y_left = np.float32(traj[n, t, 0]), np.float32(traj[n, t, 1])
            if convention == "bev-planner":
                point = np.array([x_fwd, y_left], dtype=np.float32)
                delta = point - previous
                previous = point
                heading = np.float32(0) if np.sqrt((delta**2).sum()) < 1 else np.arctan2(delta[1], delta[0])
                angle = -heading
                matrix = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]], dtype=np.float32)
                centre = np.float32(np.float32(spec.cell_centre_origin_m) / d)
                cells = np.round((footprint + centre) @ matrix.astype(np.float64) - centre).astype(np.int64)
                r = ((point / d)[0] + cells[:, 0]).astype(np.int32).clip(0, size - 1)
                c = ((point / d)[1] + cells[:, 1]).astype(np.int32).clip(0, size - 1)
                hits[n, t] = occupancy[n, t, c, r].any()
                continue
            swapped = np.array([x_fwd, -y_left], dtype=np.float32) / d  # (y_fwd, x_right) / d
            first = swapped[0] + footprint[:, 0]
            if convention == "vad":
                first = size - first
            r = np.clip(first.astype(np.int32), 0, size - 1)
            c = np.clip((swapped[1] + footprint[:, 1]).astype(np.int32), 0, size - 1)
            hits[n, t] = occupancy[n, t, r, c].any()
    return hits


@pytest.mark.parametrize("convention", ["uniad", "vad", "bev-planner"])
def test_box_hits_match_a_step_by_step_restatement(convention):
    rng = np.random.default_rng(7)
    spec = ol.convention_spec(convention)
    n = 40 if spec.grid_size == 200 else 12
    steps = rng.normal([1.2, 0.0], [0.9, 0.9], (n, 6, 2))
    traj = np.cumsum(steps, axis=1) * rng.choice([0.3, 1.0, 12.0], size=(n, 1, 1))  # some leave the grid
    occupancy = np.zeros((n, 6, spec.grid_size, spec.grid_size), dtype=bool)
    cells = rng.integers(0, spec.grid_size, size=(n * 6 * 400, 2))
    occupancy.reshape(n * 6, spec.grid_size, spec.grid_size)[
        np.repeat(np.arange(n * 6), 400), cells[:, 0], cells[:, 1]
    ] = True
    expected = _restated_box_hits(traj, occupancy, convention)
    assert 0 < expected.sum() < expected.size
    np.testing.assert_array_equal(ol.box_hits(traj, occupancy, spec), expected)
