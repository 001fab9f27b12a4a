"""Parity of ``cmmi_bench.metrics.av2_detection`` with the official av2-api ``evaluate``.

av2 0.3.6 runs in its own venv, built on first use by ``tests/tools/devkit_venvs.py``;
``tests/tools/av2_detection_runner.py`` scores each case with ``evaluate`` (ROI filter off, and
once on with the real log's map and poses); ``tests/tools/av2_raster_runner.py`` draws polygons
and the log's ROI raster with av2's own (Pillow) code, which ours must equal cell for cell.
Ground truth is the real Argoverse 2 val log in ``../shared/real/argoverse2/``; detections are
deterministic perturbations of it (centre noise across all four thresholds, size and heading
noise, drops, duplicates, confused categories, false positives, boxes out of range, one sweep
over the 100-detections cap, quantised scores so that many scores tie). Every rounded number of
av2's table must be equal, and every unrounded one equal to 1e-12.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from typer.testing import CliRunner

from cmmi_bench.cli.convert import app as convert_app
from cmmi_bench.cli.eval import app as eval_app
from cmmi_bench.core.metric_report import read_report
from cmmi_bench.core.predictions import PredictedBox, Prediction, RunInfo, write_run
from cmmi_bench.core.store import Dataset
from cmmi_bench.metrics import av2_detection as av2
from cmmi_bench.metrics import x86_simd_argsort as x86

TOOLS = Path(__file__).resolve().parents[1] / "tools"
sys.path.insert(0, str(TOOLS))
from av2_detection_cases import LOG_ID, perturbed_detections, real_ground_truth  # noqa: E402
from devkit_venvs import AV2_API, ensure_venv  # noqa: E402

TOLERANCE = 1e-12


def official(case: Path, dts: pl.DataFrame, gts: pl.DataFrame, dataset_dir: Path | None = None) -> dict:
    case.mkdir(parents=True, exist_ok=True)
    dts.write_ipc(case / "dts.feather", compression="uncompressed")
    gts.write_ipc(case / "gts.feather", compression="uncompressed")
    python = ensure_venv(AV2_API)
    args = [
        str(python),
        str(TOOLS / "av2_detection_runner.py"),
        str(case),
        "2",
        *([str(dataset_dir)] if dataset_dir else []),
    ]
    proc = subprocess.run(args, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return json.loads((case / "official.json").read_text())


def assert_same_numbers(result: av2.AV2DetectionResult, expected: dict) -> None:
    assert result.table() == expected["rounded"]
    rows = [c.value for c in result.config.categories] + [av2.AVERAGE_ROW]
    theirs = np.array([[expected["unrounded"][row][m.value] for m in av2.AV2Metric] for row in rows])
    np.testing.assert_allclose(result.unrounded_table(), theirs, rtol=0, atol=TOLERANCE)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_parity_with_official_av2_on_real_log(real_data: Path, tmp_path: Path, seed: int) -> None:
    gts = real_ground_truth(real_data)
    if seed == 2:
        # A second log (the same boxes under another id) checks that logs are kept apart.
        gts = pl.concat(
            [gts, gts.filter(pl.col("timestamp_ns") % 3 == 0).with_columns(pl.lit("0-second-log").alias("log_id"))]
        )
    dts = perturbed_detections(gts.filter(pl.col("log_id") == LOG_ID), seed)
    if seed == 2:
        dts = pl.concat(
            [
                dts,
                perturbed_detections(gts.filter(pl.col("log_id") != LOG_ID), 10).with_columns(
                    pl.lit("0-second-log").alias("log_id")
                ),
            ]
        )
    expected = official(tmp_path, dts, gts)

    result = av2.evaluate(dts, gts)
    assert_same_numbers(result, expected)
    assert result.table()[av2.AVERAGE_ROW]["AP"] > 0.05  # the case is not degenerate


def test_parity_with_official_av2_roi_filter_on_real_log(real_data: Path, tmp_path: Path) -> None:
    split = real_data / "argoverse2" / "sensor" / "val"
    gts = real_ground_truth(real_data)
    dts = perturbed_detections(gts, 3)
    expected = official(tmp_path / "case", dts, gts, dataset_dir=split)
    result = av2.evaluate(dts, gts, rois=av2.load_rois(split, [LOG_ID]))
    assert_same_numbers(result, expected)
    without_roi = av2.evaluate(dts, gts)
    assert result.num_gts.sum() < without_roi.num_gts.sum() and result.num_dts.sum() < without_roi.num_dts.sum()

    gts.write_ipc(tmp_path / "gts.feather")
    dts.write_ipc(tmp_path / "dts.feather")
    res = CliRunner().invoke(
        eval_app,
        [
            "av2-det",
            "--gt",
            str(tmp_path / "gts.feather"),
            "--pred",
            str(tmp_path / "dts.feather"),
            "--out",
            str(tmp_path / "out"),
            "--dataset-dir",
            str(split),
        ],
    )
    assert res.exit_code == 0, res.output
    report = read_report(tmp_path / "out")
    assert report.extra["av2_table"] == expected["rounded"] and report.inputs["roi"] is True


TIE_ORDER_SCRIPT = """
import json, sys
import numpy as np
cases = json.load(open(sys.argv[1]))
json.dump({"quicksort": [np.argsort(np.array(c)).tolist() for c in cases],
           "heapsort": [np.argsort(np.array(c), kind="heapsort").tolist() for c in cases]}, open(sys.argv[2], "w"))
"""


def _av2_orders(tmp_path: Path, cases: list[list[float]]) -> dict[str, list[list[int]]]:
    """av2's numpy's ``argsort`` of every case (its default kind and heapsort), run in av2's environment."""
    (tmp_path / "cases.json").write_text(json.dumps(cases))
    (tmp_path / "order.py").write_text(TIE_ORDER_SCRIPT)
    proc = subprocess.run(
        [
            str(ensure_venv(AV2_API)),
            str(tmp_path / "order.py"),
            str(tmp_path / "cases.json"),
            str(tmp_path / "out.json"),
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    orders: dict[str, list[list[int]]] = json.loads((tmp_path / "out.json").read_text())
    return orders


def _tied_cases(sizes: range, per_size: int) -> list[list[float]]:
    """Negated scores rounded to a few levels (many ties), ``per_size`` random sizes from ``sizes`` per level."""
    rng = np.random.default_rng(0)
    return [
        (-np.round(rng.random(int(rng.integers(sizes.start, sizes.stop))) / q) * q).tolist()
        for q in (0.05, 0.2, 0.5, 1.0)
        for _ in range(per_size)
    ]


@pytest.mark.parity
def test_tied_scores_in_groups_of_up_to_64_are_ordered_as_av2s_numpy_orders_them_on_this_cpu(tmp_path: Path) -> None:
    """av2 ranks tied detections by its numpy's unstable ``np.argsort(-scores)``, whose order of
    equal keys depends on the numpy build and the CPU: ours must give av2's order on whatever CPU
    runs the test (numpy 2.x's own order differs without AVX-512). Groups of up to 64: every CPU;
    and on every CPU the introsort's heapsort fallback (too deep a recursion) is numpy's heapsort."""
    small, large = _tied_cases(range(1, 65), 15), _tied_cases(range(65, 700), 15)
    theirs = _av2_orders(tmp_path, small + large)
    assert [av2._reference_tie_order(np.array(c)).tolist() for c in small] == theirs["quicksort"][: len(small)]
    assert sum(len(set(c)) < len(c) and len(c) > 16 for c in small) > 30  # ties in partitions that quicksort splits
    for case, expected in zip(small + large, theirs["heapsort"]):
        order = list(range(len(case)))
        av2._numpy_heapsort(case, order, 0, len(case))
        assert order == expected


def _large_tie_cases() -> list[list[float]]:
    """Groups of 65 to 5,000 scores where the AVX-512 argsort's every path decides the order of ties.

    Few levels, quantised scores (sorted, reversed and not), all equal, and nearly all equal to
    the lowest or highest key (the pivot is then that key again and again, so the quicksort's
    recursion budget runs out and ``std::sort`` finishes); sizes around the network (64) and
    unrolled-partition (256) thresholds and up to 5,000.
    """
    rng = np.random.default_rng(1)
    sizes = [65, 72, 255, 256, 257, 288, 289, 1024, 5000, *rng.integers(65, 5001, 12).tolist()]
    cases = []
    for n in sizes:
        quantised = np.round(rng.random(n) / 0.2) * 0.2
        rare = rng.random(n) < 0.08
        for keys in (
            rng.integers(0, 3, n),
            quantised,
            np.sort(quantised),
            np.sort(quantised)[::-1],
            np.zeros(n),
            rare.astype(float),
            (~rare).astype(float),
        ):
            cases.append((-np.asarray(keys, dtype=float)).tolist())
    return cases


@pytest.mark.parity
def test_tied_scores_in_larger_groups_are_ordered_as_av2s_numpy_orders_them_on_this_cpu(tmp_path: Path) -> None:
    """As above for groups of 65 to 5,000: with AVX-512 the x86-simd-sort port, without the introsort."""
    cases = _tied_cases(range(65, 700), 15) + _large_tie_cases()
    theirs = _av2_orders(tmp_path, cases)
    assert sum(len(set(c)) < len(c) for c in cases) > 150
    assert [av2._reference_tie_order(np.array(c)).tolist() for c in cases] == theirs["quicksort"]


def _std_sort_killer(n: int) -> list[float]:
    """Keys (n,) on which libstdc++'s ``std::sort`` falls back to its heapsort, the last one NaN.

    McIlroy's adversary ("A killer adversary for quicksort", 1999) run against our port of
    ``std::sort``: keys stay undecided ("gas", above every decided one) until a comparison of
    two undecided ones decides the one that is not the pivot candidate, as the next key above
    those decided before. Replaying the decided keys repeats every comparison, so they drive the
    sort as deep as the adversary did. The last key is fixed above all others: numpy 1.26 on
    AVX-512 hands an array with a NaN to ``std::sort`` with NaN ordered last.
    """
    gas = float(n)
    key = [gas] * (n - 1) + [float("inf")]
    state = {"decided": 0, "candidate": -1}

    class Lazy:
        def __init__(self, i: int) -> None:
            self.i = i

        def __lt__(self, other: Lazy) -> bool:
            a, b = self.i, other.i
            if key[a] == gas and key[b] == gas:
                key[a if a == state["candidate"] else b] = float(state["decided"])
                state["decided"] += 1
            if key[a] == gas:
                state["candidate"] = a
            elif key[b] == gas:
                state["candidate"] = b
            return key[a] < key[b]

    x86._std_sort([Lazy(i) for i in range(n)], list(range(n)), 0, n)
    return key[:-1] + [float("nan")]


@pytest.mark.parity
@pytest.mark.skipif(
    not av2._NUMPY126_ARGSORT_IS_SIMD,
    reason="numpy 1.26 sorts with x86-simd-sort only on AVX-512 CPUs (AVX512_SKX): no reference for the port here",
)
def test_avx512_argsort_port_gives_numpy_126s_order_on_every_path(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``numpy126_avx512_argsort`` against numpy 1.26's own ``np.argsort`` on this AVX-512 CPU,
    on the tied cases above and on arrays with NaN (all of which numpy hands to ``std::sort``),
    some built to drive that ``std::sort`` into its heapsort; every path of the port is taken."""
    rng = np.random.default_rng(2)
    with_nan = [_std_sort_killer(n) for n in (40, 257, 3001)]
    for n in (2, 9, 300, 2000):
        keys = np.round(rng.standard_normal(n), 1)
        keys[rng.random(n) < 0.1] = np.nan
        with_nan.append(keys.tolist())
    cases = _tied_cases(range(1, 700), 8) + _large_tie_cases() + with_nan
    theirs = _av2_orders(tmp_path, cases)["quicksort"]

    calls: dict[str, list[int]] = {}
    for name in ("_network_sort", "_partition", "_std_sort", "_heap_sort"):

        def counted(*args, _name=name, _original=getattr(x86, name)):  # records its last argument
            calls.setdefault(_name, []).append(args[-1])
            return _original(*args)

        monkeypatch.setattr(x86, name, counted)
    ours = [x86.numpy126_avx512_argsort(np.array(c)).tolist() for c in cases]
    assert ours == theirs
    assert {min(r for r in (1, 2, 4, 8) if 8 * r >= size) for size in calls["_network_sort"]} == {1, 2, 4, 8}
    assert set(calls["_partition"]) == {1, x86._UNROLL}  # 8 and 32 lanes a step
    assert len(calls["_std_sort"]) > len(with_nan)  # also where the quicksort's budget ran out
    assert len(calls["_heap_sort"]) >= 3  # std::sort's own fallback


def test_avx512_argsort_port_sorts() -> None:
    """On any CPU: the port's indices are a permutation that sorts the keys, NaN last."""
    rng = np.random.default_rng(3)
    for keys in [np.array(c) for c in _large_tie_cases()[::5]] + [
        np.where(rng.random(500) < 0.1, np.nan, rng.random(500))
    ]:
        order = x86.numpy126_avx512_argsort(keys)
        assert sorted(order.tolist()) == list(range(len(keys)))
        finite = keys[order][~np.isnan(keys[order])]
        assert np.all(np.diff(finite) >= 0) and np.isnan(keys[order][len(finite) :]).all()


def test_pillow_fill_and_roi_raster_match_av2(real_data: Path, tmp_path: Path) -> None:
    # Random polygons, some with many horizontal edges (few distinct y) and vertices off the
    # canvas, some closed; each filled alone by av2's Pillow rasteriser and by ours.
    rng = np.random.default_rng(0)
    polygons = {}
    for i in range(600):
        n = int(rng.integers(3, 14))
        xy = rng.integers(-6, 70, (n, 2))
        if i % 3 == 1:
            xy[:, 1] = rng.choice(rng.integers(-3, 67, 3), n)
        if i % 4 == 0:
            xy = np.vstack([xy, xy[:1]])
        polygons[f"vertices_{i}"] = xy.astype(np.int32)
    np.savez(tmp_path / "polygons.npz", size=np.array([64, 64]), **polygons)
    python = ensure_venv(AV2_API)
    log_dir = real_data / "argoverse2" / "sensor" / "val" / LOG_ID
    proc = subprocess.run(
        [str(python), str(TOOLS / "av2_raster_runner.py"), str(tmp_path), str(log_dir)], capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    pillow = np.load(tmp_path / "pillow_masks.npz")
    for name, xy in polygons.items():
        ours = np.zeros((64, 64), np.uint8)
        av2.fill_polygon_like_pillow(ours, xy)
        np.testing.assert_array_equal(
            ours, pillow["mask_" + name.removeprefix("vertices_")], err_msg=f"{name}: {xy.tolist()}"
        )

    official_roi = np.load(tmp_path / "roi.npz")
    ours = av2.RegionOfInterest.from_map_json(next((log_dir / "map").glob("log_map_archive_*.json")))
    assert official_roi["s"] == 1 / av2.ROI_RESOLUTION_M and tuple(-official_roi["t"]) == ours.origin_m
    np.testing.assert_array_equal(ours.mask, official_roi["array"].astype(bool))


def test_ties_inside_a_sweep_follow_argsort_and_no_fallback() -> None:
    box = dict(
        log_id="a",
        timestamp_ns=1,
        category="PEDESTRIAN",
        ty_m=0.0,
        tz_m=0.0,
        length_m=1.0,
        width_m=1.0,
        height_m=1.0,
        qw=1.0,
        qx=0.0,
        qy=0.0,
        qz=0.0,
    )
    gts = pl.DataFrame([box | {"tx_m": 10.0, "num_interior_pts": 5}, box | {"tx_m": 11.0, "num_interior_pts": 5}])
    # Both detections are nearest to the box at 10 m; only the first-ranked keeps it and the
    # second does not fall back to the box at 11 m, although it is within 1 m of it.
    dts = pl.DataFrame([box | {"tx_m": 10.1, "score": 0.9}, box | {"tx_m": 10.4, "score": 0.8}])
    result = av2.evaluate(dts, gts)
    i = list(av2.AV2Category).index(av2.AV2Category.PEDESTRIAN)
    assert result.per_sweep["tp_1m"].to_list() == [1]
    assert result.ap[i, 1] == pytest.approx(av2.average_precision(np.array([True, False]), 2))


def test_range_cap_and_interior_point_filters() -> None:
    box = dict(
        log_id="a",
        timestamp_ns=1,
        category="BOLLARD",
        ty_m=0.0,
        tz_m=0.0,
        length_m=0.3,
        width_m=0.3,
        height_m=1.0,
        qw=1.0,
        qx=0.0,
        qy=0.0,
        qz=0.0,
    )
    gts = pl.DataFrame(
        [
            box | {"tx_m": 149.9, "num_interior_pts": 1},
            box | {"tx_m": 150.0, "num_interior_pts": 9},
            box | {"tx_m": 20.0, "num_interior_pts": 0},
        ]
    )
    dts = pl.DataFrame(
        [box | {"tx_m": 5.0 + i, "score": 1.0 - i / 200} for i in range(101)] + [box | {"tx_m": 149.9, "score": 0.01}]
    )
    result = av2.evaluate(dts, gts)
    i = list(av2.AV2Category).index(av2.AV2Category.BOLLARD)
    assert result.num_gts[i] == 1  # 150.0 m is out of range; no interior points is out
    assert result.num_dts[i] == 100  # the cap drops the 101st and the matching box
    assert result.ap[i].tolist() == [0.0] * 4


def test_cli_writes_report(tmp_path: Path) -> None:
    box = dict(
        log_id="a",
        timestamp_ns=1,
        category="BUS",
        tx_m=10.0,
        ty_m=0.0,
        tz_m=0.0,
        length_m=12.0,
        width_m=2.5,
        height_m=3.0,
        qw=1.0,
        qx=0.0,
        qy=0.0,
        qz=0.0,
    )
    pl.DataFrame([box | {"num_interior_pts": 100}]).write_ipc(tmp_path / "gts.feather")
    pl.DataFrame([box | {"tx_m": 10.5, "score": 0.7}]).write_parquet(tmp_path / "dts.parquet")
    out = tmp_path / "out"
    res = CliRunner().invoke(
        eval_app,
        [
            "av2-det",
            "--gt",
            str(tmp_path / "gts.feather"),
            "--pred",
            str(tmp_path / "dts.parquet"),
            "--out",
            str(out),
            "--no-roi",
        ],
    )
    assert res.exit_code == 0, res.output
    report = read_report(out)
    assert report.protocol == "av2-detection"
    # 0.5 m off: a true positive at 1, 2 and 4 m but not at 0.5 m; mAP over 26 categories.
    assert report.extra["av2_table"]["BUS"]["AP"] == 0.75
    assert report.summary["map"] == 2.9
    assert report.per_class["bus"]["ate"] == 0.5
    assert pl.read_parquet(out / "per_sample.parquet").height == 1


def test_cli_requires_either_a_dataset_dir_or_no_roi(tmp_path: Path) -> None:
    res = CliRunner().invoke(eval_app, ["av2-det", "--gt", "x.feather", "--pred", "y.feather", "--out", str(tmp_path)])
    assert res.exit_code != 0 and "--no-roi" in res.output


#: The av2 category a run of unified categories names each category of the real log by
#: (car is REGULAR_VEHICLE, a stroller a pedestrian, a box truck and a truck cab trucks), written out here.
RUN_NAMES = {
    "REGULAR_VEHICLE": "REGULAR_VEHICLE",
    "PEDESTRIAN": "PEDESTRIAN",
    "STROLLER": "PEDESTRIAN",
    "BICYCLE": "BICYCLE",
    "MOTORCYCLE": "MOTORCYCLE",
    "BOLLARD": "BOLLARD",
    "CONSTRUCTION_CONE": "CONSTRUCTION_CONE",
    "BOX_TRUCK": "TRUCK",
    "TRUCK_CAB": "TRUCK",
    "VEHICULAR_TRAILER": "VEHICULAR_TRAILER",
}


def _shift(i: np.ndarray) -> np.ndarray:
    """Metres the run moves the i-th box of a sweep along x: 0, 0.4, 0.8, 1.2, 1.6, 0, ..."""
    return 0.4 * (i % 5)


def _score(i: np.ndarray) -> np.ndarray:
    return 0.3 + 0.07 * (i % 9)


def test_a_run_on_the_converted_log_is_scored_as_av2_scores_the_tables_eval_wrote(
    real_data: Path, tmp_path: Path
) -> None:
    """convert av2 -> a run of the dataset's own boxes (unified categories, moved along x, yaw
    turned) -> eval av2-det RUN. The detection table eval writes is the raw annotations renamed
    by :data:`RUN_NAMES` and moved as the run moved them, and av2-api's evaluate scores the two
    tables eval wrote to eval's numbers."""
    split = real_data / "argoverse2" / "sensor" / "val"
    data = tmp_path / "ds"
    converted = CliRunner().invoke(convert_app, ["av2", str(split), str(data)])
    assert converted.exit_code == 0, converted.output
    predictions = []
    for sample in Dataset(data).iter_samples():
        index = np.arange(len(sample.boxes))
        predictions.append(
            Prediction(
                sample.token,
                sample.ego_future.poses,
                boxes=tuple(
                    PredictedBox(
                        (float(b.center[0] + _shift(i)), float(b.center[1]), float(b.center[2])),
                        tuple(b.size),
                        b.yaw + 0.1 * (i % 2),
                        (0.0, 0.0),
                        b.category,
                        float(_score(i)),
                    )
                    for i, b in zip(index, sample.boxes)
                ),
            )
        )
    write_run(tmp_path / "run", RunInfo(model="moved-ground-truth"), predictions)
    out = tmp_path / "out"
    res = CliRunner().invoke(
        eval_app,
        ["av2-det", "--gt", str(data), "--pred", str(tmp_path / "run"), "--dataset-dir", str(split), "--out", str(out)],
    )
    assert res.exit_code == 0, res.output

    raw = real_ground_truth(real_data).with_columns(i=pl.int_range(pl.len()).over("timestamp_ns"))
    expected = raw.filter(pl.col("category").is_in(list(RUN_NAMES))).with_columns(
        pl.col("category").replace_strict(RUN_NAMES),
        pl.col("tx_m") + _shift(pl.col("i")),
        score=_score(pl.col("i")),
        yaw=pl.Series(av2.yaw_from_quaternion(raw.select("qw", "qx", "qy", "qz").to_numpy())).gather(
            raw["category"].is_in(list(RUN_NAMES)).arg_true()
        ),
    )
    expected = expected.with_columns(pl.col("yaw") + 0.1 * (pl.col("i") % 2))
    key = ["timestamp_ns", "category", "tx_m", "ty_m"]
    written = pl.read_ipc(out / "dts.feather")
    dts = written.sort(key)
    expected = expected.sort(key)
    assert dts.height == expected.height == raw.height - raw.filter(~pl.col("category").is_in(list(RUN_NAMES))).height
    assert dts["log_id"].unique().to_list() == [LOG_ID]
    assert dts["timestamp_ns"].to_list() == expected["timestamp_ns"].to_list()  # the nanoseconds of the sweeps
    assert dts["category"].to_list() == expected["category"].to_list()
    columns = ["tx_m", "ty_m", "tz_m", "length_m", "width_m", "height_m", "score"]
    np.testing.assert_allclose(dts.select(columns).to_numpy(), expected.select(columns).to_numpy(), atol=1e-9)
    yaw = av2.yaw_from_quaternion(dts.select("qw", "qx", "qy", "qz").to_numpy())
    np.testing.assert_allclose(np.cos(yaw - expected["yaw"].to_numpy()), 1.0, atol=1e-9)

    runner = [str(ensure_venv(AV2_API)), str(TOOLS / "av2_detection_runner.py"), str(out), "2", str(split)]
    proc = subprocess.run(runner, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-4000:]
    official_numbers = json.loads((out / "official.json").read_text())
    assert read_report(out).extra["av2_table"] == official_numbers["rounded"]
    gts = pl.read_ipc(out / "gts.feather")
    # in the file's order: equal scores keep their input order (the module docstring says how)
    assert_same_numbers(av2.evaluate(written, gts, rois=av2.load_rois(split, [LOG_ID])), official_numbers)
    table = official_numbers["rounded"]
    # near boxes are found; the box trucks and truck cabs, detected as trucks, are not
    assert table["REGULAR_VEHICLE"]["AP"] > 0.3 and table["BOX_TRUCK"]["AP"] == table["TRUCK_CAB"]["AP"] == 0.0
