"""Fuzzing every evaluator: seeded mutants of real result files and of small generated inputs.

Each evaluator runs through the same API as its ``cmmi-bench eval`` command. The verdicts are
those of :mod:`fuzzlib`: a broken input must raise an InputError naming the file, a neutral
change must give the unmutated result (floats to 1e-9), anything else must give finite or null
metrics; a crash or a hang fails the test with the mutant's index.
"""

from __future__ import annotations

import random
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
from fuzzlib import (
    EXTREME_FLOATS,
    HUGE_INTEGERS,
    NEGATIVE_INTEGERS,
    QUICK_MUTANTS,
    Kind,
    Mutant,
    Tally,
    extreme_leaf,
    file_bytes_mutant,
    finite_or_null,
    fuzz,
    json_mutant,
    judge,
    mutant_count,
    random_structural,
    reorder_keys,
    run_with_timeout,
    set_at,
)
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cmmi_bench.core import leaderboard
from cmmi_bench.core.taxonomy import CLASS_NAMES, ClassSet
from cmmi_bench.metrics import (
    av2_detection,
    bench2drive,
    bev_segmentation,
    navsim_scores,
    nuscenes_detection,
    open_loop,
)
from cmmi_bench.metrics.protocols import Convention, NavsimVersion

# ----------------------------------------------------------------------------------------------
# Bench2Drive: the real merged UniAD-Base results
# ----------------------------------------------------------------------------------------------


def _bench2drive(folder: Path) -> dict[str, Any]:
    evaluation = bench2drive.evaluate_bench2drive(leaderboard.read_leaderboard_results(folder / "merged.json"))
    return {"summary": evaluation.summary(), "per_ability": evaluation.per_ability()}


def _records(edit):
    def apply(obj: Any, rng: random.Random) -> Any:
        records = obj["_checkpoint"]["records"]
        obj["_checkpoint"]["records"] = edit(records, rng)
        return obj

    return apply


def _record_field(path: tuple, value: Any):
    def edit(records: list, rng: random.Random) -> list:
        i = rng.randrange(len(records))
        records[i] = set_at(records[i], path, value)
        return records

    return edit


def _shuffled(records: list, rng: random.Random) -> list:
    rng.shuffle(records)
    return records


def _duplicate_one(records: list, rng: random.Random) -> list:
    return [*records, records[rng.randrange(len(records))]]


def _random_record_change(records: list, rng: random.Random) -> list:
    i = rng.randrange(len(records))
    records[i] = random_structural(records[i], rng)[1]
    return records


B2D = "merged.json"
BENCH2DRIVE_MUTATORS = [
    (2, lambda rng: file_bytes_mutant(B2D, "truncate", rng)),
    (1, lambda rng: file_bytes_mutant(B2D, "flip", rng)),
    (1, lambda rng: json_mutant(B2D, "keys reordered", Kind.NEUTRAL, reorder_keys, rng)),
    (1, lambda rng: json_mutant(B2D, "records shuffled", Kind.NEUTRAL, _records(_shuffled), rng)),
    (
        1,
        lambda rng: json_mutant(
            B2D, "NaN score_route", Kind.INVALID, _records(_record_field(("scores", "score_route"), float("nan"))), rng
        ),
    ),
    (
        1,
        lambda rng: json_mutant(
            B2D,
            "inf score_penalty",
            Kind.INVALID,
            _records(_record_field(("scores", "score_penalty"), float("inf"))),
            rng,
        ),
    ),
    (
        1,
        lambda rng: json_mutant(
            B2D, "string route_length", Kind.INVALID, _records(_record_field(("meta", "route_length"), "far")), rng
        ),
    ),
    (1, lambda rng: json_mutant(B2D, "duplicate route record", Kind.INVALID, _records(_duplicate_one), rng)),
    (4, lambda rng: json_mutant(B2D, "random change of a record", Kind.ANY, _records(_random_record_change), rng)),
]


def _extreme_record(records: list, rng: random.Random) -> list:
    i = rng.randrange(len(records))
    records[i] = extreme_leaf(records[i], rng)[1]
    return records


#: Value ranges: absurd route lengths and scores, negative durations, any number of a record pushed out of range.
BENCH2DRIVE_VALUE_RANGES = [
    lambda rng: json_mutant(
        B2D,
        "absurd route_length",
        Kind.ANY,
        _records(_record_field(("meta", "route_length"), rng.choice([1e12, -1.0, 0.0]))),
        rng,
    ),
    lambda rng: json_mutant(
        B2D,
        "score_route out of [0, 100]",
        Kind.ANY,
        _records(_record_field(("scores", "score_route"), rng.choice([1e300, -5.0]))),
        rng,
    ),
    lambda rng: json_mutant(B2D, "extreme number in a record", Kind.ANY, _records(_extreme_record), rng),
]


def test_fuzz_bench2drive(real_data: Path, tmp_path: Path) -> None:
    base = tmp_path / "base"
    base.mkdir()
    (base / B2D).write_bytes((real_data / "bench2drive" / "merged" / "UniAD-Base.json").read_bytes())
    check = lambda value: finite_or_null(value["summary"])  # noqa: E731
    fuzz(
        "bench2drive-results",
        base,
        _bench2drive,
        BENCH2DRIVE_MUTATORS,
        tmp_path,
        quick=QUICK_MUTANTS,
        check=check,
        value_ranges=BENCH2DRIVE_VALUE_RANGES,
    ).check()


# ----------------------------------------------------------------------------------------------
# NAVSIM score CSVs: the first 300 tokens of the real navtest human-replay file
# ----------------------------------------------------------------------------------------------

CSV = "scores.csv"


def _navsim_scores(folder: Path) -> dict[str, Any]:
    check = navsim_scores.check_score_csv(folder / CSV)
    return {"summary": check.summary(), "mismatched": check.mismatched_rows, "rows": check.rows}


def _csv_lines(edit, kind: Kind, label: str):
    def factory(rng: random.Random) -> Mutant:
        seed = rng.randrange(1 << 30)

        def apply(folder: Path) -> None:
            lines = (folder / CSV).read_text().splitlines()
            header, rows = lines[0], lines[1:]
            (folder / CSV).write_text("\n".join(edit(header.split(","), rows, random.Random(seed))) + "\n")

        return Mutant(label, kind, apply)

    return factory


def _set_cell(column: str, value: str):
    def edit(header: list[str], rows: list[str], rng: random.Random) -> list[str]:
        i, c = rng.randrange(len(rows) - 1), header.index(column)
        cells = rows[i].split(",")
        cells[c] = value
        rows[i] = ",".join(cells)
        return [",".join(header), *rows]

    return edit


def _shuffle_rows(header: list[str], rows: list[str], rng: random.Random) -> list[str]:
    body = rows[:-1]
    rng.shuffle(body)
    return [",".join(header), *body, rows[-1]]


def _duplicate_row(header: list[str], rows: list[str], rng: random.Random) -> list[str]:
    return [",".join(header), *rows[:-1], rows[rng.randrange(len(rows) - 1)], rows[-1]]


def _drop_column(header: list[str], rows: list[str], rng: random.Random) -> list[str]:
    c = rng.randrange(5, len(header))
    return [",".join(cells[:c] + cells[c + 1 :]) for cells in (r.split(",") for r in [",".join(header), *rows])]


def _truncate_mid_line(rng: random.Random) -> Mutant:
    seed = rng.randrange(1 << 30)

    def apply(folder: Path) -> None:
        text = (folder / CSV).read_text()
        local = random.Random(seed)
        cut = local.randrange(len(text.split("\n", 1)[0]) + 1, len(text) - 2)
        while text[cut - 1] in "\n," or text[cut] == "\n":  # a cut inside a value: the last row is short
            cut -= 1
        (folder / CSV).write_text(text[:cut])

    return Mutant("truncated inside a row", Kind.INVALID, apply)


NAVSIM_SCORE_COLUMNS = [
    "no_at_fault_collisions",
    "drivable_area_compliance",
    "ego_progress",
    "score",
    "time_to_collision_within_bound",
]
NAVSIM_SCORES_MUTATORS = [
    (2, _truncate_mid_line),
    (1, lambda rng: file_bytes_mutant(CSV, "flip", rng)),
    (1, lambda rng: file_bytes_mutant(CSV, "empty", rng)),
    (1, _csv_lines(_shuffle_rows, Kind.NEUTRAL, "rows shuffled")),
    (1, _csv_lines(_duplicate_row, Kind.INVALID, "duplicate token row")),
    (1, _csv_lines(_drop_column, Kind.INVALID, "a score column missing")),
    (
        1,
        lambda rng: _csv_lines(
            _set_cell(rng.choice(NAVSIM_SCORE_COLUMNS), "abc"), Kind.INVALID, "text in a score cell"
        )(rng),
    ),
    (
        1,
        lambda rng: _csv_lines(_set_cell(rng.choice(NAVSIM_SCORE_COLUMNS), "inf"), Kind.INVALID, "inf in a score cell")(
            rng
        ),
    ),
    (
        1,
        lambda rng: _csv_lines(_set_cell(rng.choice(NAVSIM_SCORE_COLUMNS), "1.5"), Kind.ANY, "score out of [0, 1]")(
            rng
        ),
    ),
    (1, lambda rng: _csv_lines(_set_cell("token", ""), Kind.INVALID, "empty token")(rng)),
]


NAVSIM_SCORES_VALUE_RANGES = [
    lambda rng: _csv_lines(
        _set_cell(rng.choice(NAVSIM_SCORE_COLUMNS), str(rng.choice(EXTREME_FLOATS[3:]))), Kind.ANY, "absurd score"
    )(rng),
    lambda rng: _csv_lines(
        _set_cell(rng.choice(NAVSIM_SCORE_COLUMNS), str(rng.choice(HUGE_INTEGERS + NEGATIVE_INTEGERS))),
        Kind.ANY,
        "huge or negative integer score",
    )(rng),
    lambda rng: _csv_lines(
        _set_cell("start_time", str(rng.choice(HUGE_INTEGERS + NEGATIVE_INTEGERS))), Kind.ANY, "extreme start_time"
    )(rng),
]


def test_fuzz_navsim_scores(real_data: Path, tmp_path: Path) -> None:
    base = tmp_path / "base"
    base.mkdir()
    lines = (real_data / "navsim" / "human_replay_stock_reactive.csv").read_text().splitlines()
    (base / CSV).write_text("\n".join([*lines[:301], lines[-1]]) + "\n")  # header, 300 tokens, the aggregate row
    check = lambda value: finite_or_null(value["summary"])  # noqa: E731
    fuzz(
        "navsim-scores",
        base,
        _navsim_scores,
        NAVSIM_SCORES_MUTATORS,
        tmp_path,
        quick=QUICK_MUTANTS,
        check=check,
        value_ranges=NAVSIM_SCORES_VALUE_RANGES,
    ).check()


# ----------------------------------------------------------------------------------------------
# nuScenes detection: a generated split in the devkit's JSON layout
# ----------------------------------------------------------------------------------------------

GT, RES = "gt.json", "results.json"


def _nuscenes_det(folder: Path) -> dict[str, Any]:
    result = nuscenes_detection.evaluate(
        nuscenes_detection.load_ground_truth(folder / GT), nuscenes_detection.load_predictions(folder / RES)
    )
    return {"summary": result.summary(), "per_class": result.per_class()}


def _in_results(edit):
    def apply(obj: Any, rng: random.Random) -> Any:
        tokens = sorted(t for t, boxes in obj["results"].items() if boxes)
        token = rng.choice(tokens)
        obj["results"][token] = edit(obj["results"][token], rng)
        return obj

    return apply


def _box_field(key: str, value_of):
    def edit(boxes: list, rng: random.Random) -> list:
        i = rng.randrange(len(boxes))
        boxes[i] = {**boxes[i], key: value_of(boxes[i][key], rng)}
        return boxes

    return edit


def _nan_component(value: list, rng: random.Random) -> list:
    value = list(value)
    value[rng.randrange(len(value))] = rng.choice([float("nan"), float("inf"), -float("inf")])
    return value


def _missing_sample(obj: Any, rng: random.Random) -> Any:
    del obj["results"][rng.choice(sorted(obj["results"]))]
    return obj


def _over_500_boxes(obj: Any, rng: random.Random) -> Any:
    token = rng.choice(sorted(t for t, boxes in obj["results"].items() if boxes))
    box = obj["results"][token][0]
    obj["results"][token] = [
        {**box, "translation": [box["translation"][0] + 0.01 * k, *box["translation"][1:]]} for k in range(501)
    ]
    return obj


def _random_box_change(boxes: list, rng: random.Random) -> list:
    i = rng.randrange(len(boxes))
    boxes[i] = random_structural(boxes[i], rng)[1]
    return boxes


NUSCENES_DET_MUTATORS = [
    (1, lambda rng: file_bytes_mutant(rng.choice([GT, RES]), "truncate", rng)),
    (1, lambda rng: file_bytes_mutant(rng.choice([GT, RES]), "flip", rng)),
    (1, lambda rng: json_mutant(rng.choice([GT, RES]), "keys reordered", Kind.NEUTRAL, reorder_keys, rng)),
    (1, lambda rng: json_mutant(RES, "results missing a sample", Kind.INVALID, _missing_sample, rng)),
    (1, lambda rng: json_mutant(RES, "501 boxes in one sample", Kind.INVALID, _over_500_boxes, rng)),
    (
        1,
        lambda rng: json_mutant(
            RES,
            "unknown detection_name",
            Kind.INVALID,
            _in_results(_box_field("detection_name", lambda v, r: "spaceship")),
            rng,
        ),
    ),
    (
        2,
        lambda rng: json_mutant(
            RES,
            "NaN/inf box",
            Kind.INVALID,
            _in_results(_box_field(rng.choice(["translation", "size", "rotation"]), _nan_component)),
            rng,
        ),
    ),
    (
        1,
        lambda rng: json_mutant(
            RES, "NaN score", Kind.INVALID, _in_results(_box_field("detection_score", lambda v, r: float("nan"))), rng
        ),
    ),
    (
        1,
        lambda rng: json_mutant(
            GT,
            "NaN GT box",
            Kind.INVALID,
            _in_results(_box_field(rng.choice(["translation", "size"]), _nan_component)),
            rng,
        ),
    ),
    (
        1,
        lambda rng: json_mutant(
            RES,
            "wrong-length translation",
            Kind.INVALID,
            _in_results(_box_field("translation", lambda v, r: v[:2])),
            rng,
        ),
    ),
    (3, lambda rng: json_mutant(RES, "random change of a box", Kind.ANY, _in_results(_random_box_change), rng)),
]


def _extreme_box(boxes: list, rng: random.Random) -> list:
    i = rng.randrange(len(boxes))
    boxes[i] = extreme_leaf(boxes[i], rng)[1]
    return boxes


NUSCENES_DET_VALUE_RANGES = [
    lambda rng: json_mutant(
        rng.choice([GT, RES]),
        "absurd box size",
        Kind.ANY,
        _in_results(_box_field("size", lambda v, r: [1e6, v[1], v[2]])),
        rng,
    ),
    lambda rng: json_mutant(
        RES,
        "detection_score out of [0, 1]",
        Kind.ANY,
        _in_results(_box_field("detection_score", lambda v, r: r.choice([1e300, -1.0, 2**40]))),
        rng,
    ),
    lambda rng: json_mutant(
        GT,
        "huge or negative num_pts",
        Kind.ANY,
        _in_results(_box_field("num_pts", lambda v, r: r.choice(HUGE_INTEGERS + NEGATIVE_INTEGERS))),
        rng,
    ),
    lambda rng: json_mutant(rng.choice([GT, RES]), "extreme number in a box", Kind.ANY, _in_results(_extreme_box), rng),
]


def test_fuzz_nuscenes_det(tmp_path: Path) -> None:
    from nuscenes_detection_cases import make_case, write_case

    gt, results = make_case(7, num_samples=12, gt_per_sample=6.0)
    base = tmp_path / "base"
    base.mkdir()
    folder = write_case(tmp_path / "case", gt, results)
    for src, name in ((folder / "gt.json", GT), (folder / "pred.json", RES)):
        (base / name).write_bytes(src.read_bytes())
    check = lambda value: finite_or_null(value["summary"])  # noqa: E731
    fuzz(
        "nuscenes-det",
        base,
        _nuscenes_det,
        NUSCENES_DET_MUTATORS,
        tmp_path,
        quick=QUICK_MUTANTS,
        check=check,
        value_ranges=NUSCENES_DET_VALUE_RANGES,
    ).check()


# ----------------------------------------------------------------------------------------------
# Argoverse 2 detection: 8 sweeps of the real log's annotations, detections made from them
# ----------------------------------------------------------------------------------------------

AV2_GT, AV2_DT = "gts.feather", "dts.feather"


def _av2(folder: Path) -> dict[str, Any]:
    gts = av2_detection.read_boxes(folder / AV2_GT, detections=False)
    result = av2_detection.evaluate(av2_detection.read_boxes(folder / AV2_DT, detections=True), gts)
    return {"summary": result.summary(), "per_class": result.per_class()}


def _frame_mutant(label: str, kind: Kind, edit) -> Any:
    def factory(rng: random.Random) -> Mutant:
        seed = rng.randrange(1 << 30)
        name = AV2_DT if seed % 3 else AV2_GT

        def apply(folder: Path) -> None:
            table = pl.read_ipc(folder / name)
            edited = edit(table, random.Random(seed))
            (folder / name).unlink()
            edited.write_ipc(folder / name)

        return Mutant(f"{label} in {name}", kind, apply)

    return factory


def _set_value(column: str, value: Any):
    def edit(table: pl.DataFrame, rng: random.Random) -> pl.DataFrame:
        i = rng.randrange(table.height)
        values = table[column].to_list()
        values[i] = value
        return table.with_columns(
            pl.Series(column, values, dtype=table[column].dtype if not isinstance(value, str) else pl.String)
        )

    return edit


def _av2_nan(table: pl.DataFrame, rng: random.Random) -> pl.DataFrame:
    column = rng.choice(["tx_m", "ty_m", "length_m", "width_m", "qw", "qz"])
    return _set_value(column, rng.choice([float("nan"), float("inf")]))(table, rng)


AV2_MUTATORS = [
    (2, lambda rng: file_bytes_mutant(rng.choice([AV2_GT, AV2_DT]), "truncate", rng)),
    (1, lambda rng: file_bytes_mutant(rng.choice([AV2_GT, AV2_DT]), "flip", rng)),
    (
        1,
        _frame_mutant(
            "rows shuffled",
            Kind.NEUTRAL,
            lambda t, rng: t.sample(fraction=1.0, shuffle=True, seed=rng.randrange(1 << 30)),
        ),
    ),
    (2, _frame_mutant("NaN/inf box value", Kind.INVALID, _av2_nan)),
    (
        1,
        _frame_mutant(
            "text in a box column",
            Kind.INVALID,
            lambda t, rng: t.with_columns(pl.col(rng.choice(["tx_m", "qw"])).cast(pl.String)),
        ),
    ),
    (
        1,
        _frame_mutant(
            "missing column",
            Kind.INVALID,
            lambda t, rng: t.drop(rng.choice(["tx_m", "category", "timestamp_ns", "qw"])),
        ),
    ),
    (1, _frame_mutant("non-unit quaternion", Kind.ANY, lambda t, rng: _set_value("qw", 3.0)(t, rng))),
    (1, _frame_mutant("unknown category", Kind.ANY, lambda t, rng: _set_value("category", "SPACESHIP")(t, rng))),
    (
        1,
        _frame_mutant(
            "null value", Kind.INVALID, lambda t, rng: _set_value(rng.choice(["tx_m", "category"]), None)(t, rng)
        ),
    ),
]


AV2_VALUE_RANGES = [
    _frame_mutant(
        "extreme timestamp", Kind.ANY, lambda t, rng: _set_value("timestamp_ns", rng.choice([-1, 0, 2**62]))(t, rng)
    ),
    _frame_mutant(
        "absurd box size",
        Kind.ANY,
        lambda t, rng: _set_value(rng.choice(["length_m", "width_m", "height_m"]), rng.choice([1e6, -2.0, 0.0]))(
            t, rng
        ),
    ),
    _frame_mutant(
        "absurd position",
        Kind.ANY,
        lambda t, rng: _set_value(rng.choice(["tx_m", "ty_m"]), rng.choice([1e12, -1e12]))(t, rng),
    ),
]


def test_fuzz_av2_det(real_data: Path, tmp_path: Path) -> None:
    from av2_detection_cases import perturbed_detections, real_ground_truth

    gts = real_ground_truth(real_data)
    keep = gts["timestamp_ns"].unique().sort()[:6]
    gts = gts.filter(pl.col("timestamp_ns").is_in(keep.implode()))
    base = tmp_path / "base"
    base.mkdir()
    gts.write_ipc(base / AV2_GT)
    # distinct scores: with ties, av2's ranking (and so AP) depends on row order, and a shuffle would not be neutral
    perturbed_detections(gts, 3, tied_scores=False).unique("score", keep="first", maintain_order=True).write_ipc(
        base / AV2_DT
    )
    check = lambda value: finite_or_null(value["summary"])  # noqa: E731
    fuzz(
        "av2-det", base, _av2, AV2_MUTATORS, tmp_path, quick=QUICK_MUTANTS, check=check, value_ranges=AV2_VALUE_RANGES
    ).check()


# ----------------------------------------------------------------------------------------------
# BEV segmentation and nuScenes open-loop planning: generated arrays in .npz files
# ----------------------------------------------------------------------------------------------

NAMES = CLASS_NAMES[ClassSet.nuscenes]


def _bev_seg(folder: Path) -> dict[str, Any]:
    result, _ = bev_segmentation.evaluate_npz(folder / "pred.npz", folder / "gt.npz", NAMES, batch_size=3)
    return {"summary": result.summary()}


def _npz_mutant(name: str, label: str, kind: Kind, edit) -> Any:
    def factory(rng: random.Random) -> Mutant:
        seed = rng.randrange(1 << 30)

        def apply(folder: Path) -> None:
            with np.load(folder / name) as npz:
                arrays = {k: npz[k] for k in npz.files}
            arrays = edit(arrays, np.random.default_rng(seed))
            (folder / name).unlink()
            np.savez(folder / name, **arrays)

        return Mutant(f"{label} in {name}", kind, apply)

    return factory


def _poke(key: str, value: float):
    def edit(arrays: dict, rng: np.random.Generator) -> dict:
        a = arrays[key].astype(np.float64) if arrays[key].dtype != np.float64 else arrays[key].copy()
        a.reshape(-1)[rng.integers(a.size)] = value
        arrays[key] = a.astype(arrays[key].dtype) if np.issubdtype(arrays[key].dtype, np.floating) else a
        return arrays

    return edit


def _reshape(key: str, shape_of):
    def edit(arrays: dict, rng: np.random.Generator) -> dict:
        a = arrays[key]
        arrays[key] = np.resize(a, shape_of(a.shape, rng))
        return arrays

    return edit


def _drop(key: str):
    def edit(arrays: dict, rng: np.random.Generator) -> dict:
        del arrays[key]
        return arrays

    return edit


def _extra_key(arrays: dict, rng: np.random.Generator) -> dict:
    return {**arrays, "notes": np.arange(3)}


BEV_MUTATORS = [
    (1, lambda rng: file_bytes_mutant(rng.choice(["pred.npz", "gt.npz"]), "truncate", rng)),
    (1, lambda rng: file_bytes_mutant(rng.choice(["pred.npz", "gt.npz"]), "flip", rng)),
    (1, _npz_mutant("pred.npz", "NaN probability", Kind.INVALID, _poke("pred", float("nan")))),
    (1, _npz_mutant("pred.npz", "extra array", Kind.NEUTRAL, _extra_key)),
    (
        1,
        _npz_mutant(
            "pred.npz", "a class fewer", Kind.INVALID, _reshape("pred", lambda s, r: (s[0], s[1] - 1, s[2], s[3]))
        ),
    ),
    (1, _npz_mutant("gt.npz", "a sample fewer", Kind.INVALID, _reshape("gt", lambda s, r: (s[0] - 1, *s[1:])))),
    (1, _npz_mutant("gt.npz", "other grid", Kind.INVALID, _reshape("gt", lambda s, r: (*s[:2], s[2] + 1, s[3])))),
    (1, _npz_mutant("pred.npz", "3-D array", Kind.INVALID, _reshape("pred", lambda s, r: s[1:]))),
    (1, _npz_mutant("gt.npz", "missing array", Kind.INVALID, _drop("gt"))),
    (1, _npz_mutant("pred.npz", "probability out of [0, 1]", Kind.ANY, _poke("pred", 7.0))),
]


BEV_VALUE_RANGES = [
    _npz_mutant(
        "pred.npz",
        "absurd probability",
        Kind.ANY,
        lambda a, r: _poke("pred", float(r.choice([1e300, -1e12, 2**40])))(a, r),
    ),
]


def test_fuzz_bev_seg(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    base = tmp_path / "base"
    base.mkdir()
    gt = rng.random((5, len(NAMES), 16, 16)) > 0.6
    pred = np.clip(gt * 0.6 + rng.random(gt.shape) * 0.5, 0, 1).astype(np.float32)
    np.savez(base / "pred.npz", pred=pred)
    np.savez(base / "gt.npz", gt=gt)
    check = lambda value: finite_or_null(value["summary"])  # noqa: E731
    fuzz(
        "bev-seg",
        base,
        _bev_seg,
        BEV_MUTATORS,
        tmp_path,
        quick=QUICK_MUTANTS,
        check=check,
        value_ranges=BEV_VALUE_RANGES,
    ).check()


def _nuscenes_plan(folder: Path) -> dict[str, Any]:
    """The arrays path of ``cmmi-bench eval nuscenes-plan`` (the library's reader and the metric)."""
    from cmmi_bench.evaluation import nuscenes_open_loop

    return {"summary": nuscenes_open_loop(Convention.STP3, arrays=folder / "arrays.npz").report.summary}


PLAN_MUTATORS = [
    (1, lambda rng: file_bytes_mutant("arrays.npz", "truncate", rng)),
    (1, lambda rng: file_bytes_mutant("arrays.npz", "flip", rng)),
    (1, _npz_mutant("arrays.npz", "extra array", Kind.NEUTRAL, _extra_key)),
    (
        1,
        _npz_mutant(
            "arrays.npz", "NaN waypoint", Kind.INVALID, lambda a, r: _poke(r.choice(["pred", "gt"]), float("nan"))(a, r)
        ),
    ),
    (1, _npz_mutant("arrays.npz", "inf waypoint", Kind.INVALID, lambda a, r: _poke("pred", float("inf"))(a, r))),
    (1, _npz_mutant("arrays.npz", "(N, 8, 2) trajectory", Kind.INVALID, _reshape("pred", lambda s, r: (s[0], 8, 2)))),
    (1, _npz_mutant("arrays.npz", "(N, 6, 3) trajectory", Kind.INVALID, _reshape("gt", lambda s, r: (s[0], 6, 3)))),
    (
        1,
        _npz_mutant(
            "arrays.npz",
            "pred and gt of other lengths",
            Kind.INVALID,
            _reshape("pred", lambda s, r: (s[0] - 1, *s[1:])),
        ),
    ),
    (1, _npz_mutant("arrays.npz", "missing pred", Kind.INVALID, _drop("pred"))),
    (
        1,
        _npz_mutant(
            "arrays.npz",
            "occupancy of another shape",
            Kind.INVALID,
            _reshape("occupancy", lambda s, r: (s[0], 6, 100, 100)),
        ),
    ),
]


PLAN_VALUE_RANGES = [
    _npz_mutant(
        "arrays.npz",
        "absurd waypoint",
        Kind.ANY,
        lambda a, r: _poke(r.choice(["pred", "gt"]), float(r.choice([1e12, -1e12, 1e300])))(a, r),
    ),
]


def test_fuzz_nuscenes_plan(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    base = tmp_path / "base"
    base.mkdir()
    gt = np.cumsum(rng.normal([2.0, 0.0], 0.3, (6, 6, 2)), axis=1)
    occupancy = rng.random((6, 6, 200, 200)) > 0.995
    np.savez(
        base / "arrays.npz",
        pred=gt + rng.normal(0, 0.5, gt.shape),
        gt=gt,
        gt_valid=np.ones((6, 6), bool),
        occupancy=occupancy,
    )
    check = lambda value: finite_or_null(value["summary"])  # noqa: E731
    fuzz(
        "nuscenes-plan",
        base,
        _nuscenes_plan,
        PLAN_MUTATORS,
        tmp_path,
        quick=QUICK_MUTANTS,
        check=check,
        value_ranges=PLAN_VALUE_RANGES,
    ).check()


# ----------------------------------------------------------------------------------------------
# NAVSIM PDMS from a converted dataset: the adapter test's navtest log, noisy expert predictions
# ----------------------------------------------------------------------------------------------

PRED = "predictions.parquet"


def _navsim(data: Path):
    def evaluate(folder: Path) -> dict[str, Any]:
        from cmmi_bench.evaluation.navsim import read_trajectories
        from cmmi_bench.metrics.navsim import dataset as navsim_dataset

        accumulator = navsim_dataset.evaluate(
            data, read_trajectories(folder / PRED), read_trajectories(folder / "reference.parquet"), NavsimVersion.V1
        )
        return {"summary": accumulator.summary()}

    return evaluate


def _prediction_frame(label: str, kind: Kind, edit):
    def factory(rng: random.Random) -> Mutant:
        seed = rng.randrange(1 << 30)

        def apply(folder: Path) -> None:
            frame = edit(pl.read_parquet(folder / PRED), random.Random(seed))
            (folder / PRED).unlink()
            frame.write_parquet(folder / PRED)

        return Mutant(f"{label} in {PRED}", kind, apply)

    return factory


def _trajectory_value(value: float):
    def edit(frame: pl.DataFrame, rng: random.Random) -> pl.DataFrame:
        trajectories = frame["trajectory"].to_numpy().copy()
        trajectories[rng.randrange(len(trajectories)), rng.randrange(8), rng.randrange(3)] = value
        return frame.with_columns(pl.Series("trajectory", trajectories, dtype=frame.schema["trajectory"]))

    return edit


def _short_trajectories(frame: pl.DataFrame, rng: random.Random) -> pl.DataFrame:
    trajectories = frame["trajectory"].to_numpy()[:, :6]
    return frame.with_columns(pl.Series("trajectory", trajectories, dtype=pl.Array(pl.Float64, (6, 3))))


NAVSIM_MUTATORS = [
    (2, lambda rng: file_bytes_mutant(PRED, "truncate", rng)),
    (1, lambda rng: file_bytes_mutant(PRED, "flip", rng)),
    (
        1,
        _prediction_frame(
            "rows shuffled",
            Kind.NEUTRAL,
            lambda f, rng: f.sample(fraction=1.0, shuffle=True, seed=rng.randrange(1 << 30)),
        ),
    ),
    (1, _prediction_frame("NaN waypoint", Kind.INVALID, _trajectory_value(float("nan")))),
    (1, _prediction_frame("inf waypoint", Kind.INVALID, _trajectory_value(float("inf")))),
    (1, _prediction_frame("(6, 3) trajectories", Kind.INVALID, _short_trajectories)),
    (
        1,
        _prediction_frame(
            "unknown token",
            Kind.INVALID,
            lambda f, rng: f.with_columns(
                pl.when(pl.int_range(pl.len()) == 0).then(pl.lit("nowhere")).otherwise("token").alias("token")
            ),
        ),
    ),
    (1, _prediction_frame("duplicate token", Kind.INVALID, lambda f, rng: pl.concat([f, f[rng.randrange(f.height)]]))),
    (1, _prediction_frame("missing trajectory column", Kind.INVALID, lambda f, rng: f.drop("trajectory"))),
    (
        1,
        _prediction_frame(
            "a token fewer", Kind.ANY, lambda f, rng: f.filter(pl.int_range(pl.len()) != rng.randrange(f.height))
        ),
    ),
]


NAVSIM_VALUE_RANGES = [
    lambda rng: _prediction_frame("absurd waypoint", Kind.ANY, _trajectory_value(rng.choice([1e12, -1e12, 1e300])))(
        rng
    ),
]


def test_fuzz_navsim(tmp_path: Path) -> None:
    from test_navsim import FRAMES, make_frame, write_log
    from test_nuplan_map import build_test_map

    from cmmi_bench.adapters.navsim import convert_navsim
    from cmmi_bench.core.predictions import Prediction, RunInfo, write_run
    from cmmi_bench.core.scenes import navtest_tokens
    from cmmi_bench.core.store import Dataset

    maps = build_test_map(tmp_path / "maps")
    logs = write_log(tmp_path / "logs" / "navtest", [make_frame(i) for i in range(FRAMES)])
    data = tmp_path / "data"
    convert_navsim(logs, maps, data, progress=False)
    dataset = Dataset(data)
    tokens = navtest_tokens(dataset)
    rng = np.random.default_rng(2)
    base = tmp_path / "base"
    for name, noise in (("reference", 0.0), ("pred", 0.4)):
        run = write_run(
            tmp_path / name,
            RunInfo(model="fuzz"),
            [Prediction(s.token, s.ego_future.poses + rng.normal(0, noise, (8, 3))) for s in dataset.samples(tokens)],
        )
        base.mkdir(exist_ok=True)
        (base / ("reference.parquet" if name == "reference" else PRED)).write_bytes((run / PRED).read_bytes())
    check = lambda value: finite_or_null(value["summary"])  # noqa: E731
    fuzz(
        "navsim-pdms",
        base,
        _navsim(data),
        NAVSIM_MUTATORS,
        tmp_path,
        quick=QUICK_MUTANTS,
        check=check,
        value_ranges=NAVSIM_VALUE_RANGES,
    ).check()


@settings(
    max_examples=mutant_count(10),
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(
    n=st.integers(1, 4),
    steps=st.sampled_from([6, 6, 6, 5, 8]),
    width=st.sampled_from([2, 2, 2, 3]),
    values=st.lists(
        st.one_of(st.floats(-60, 60), st.sampled_from([float("nan"), float("inf"), 1e308])), min_size=1, max_size=8
    ),
    convention=st.sampled_from(list(Convention)),
)
def test_fuzz_nuscenes_plan_arrays_drawn_by_hypothesis(
    tmp_path_factory: Any, n: int, steps: int, width: int, values: list, convention: Any
) -> None:
    """Arrays of any shape and any values (hypothesis): a clear error for the wrong shape or a
    non-finite waypoint, else finite metrics; never another exception."""
    folder = tmp_path_factory.mktemp("plan")
    pred = np.resize(np.asarray(values, dtype=np.float64), (n, steps, width))
    gt = np.cumsum(np.ones((n, steps, width)), axis=1)
    np.savez(folder / "arrays.npz", pred=pred, gt=gt)
    from cmmi_bench.evaluation import nuscenes_open_loop

    outcome = run_with_timeout(lambda: nuscenes_open_loop(convention, arrays=folder / "arrays.npz").report.summary)
    broken = (steps, width) != (6, 2) or not (np.abs(pred) <= open_loop.MAX_WAYPOINT_M).all()
    kind = Kind.INVALID if broken else Kind.ANY
    verdict, detail = judge(kind, outcome, baseline=object(), equal=lambda a, b: False, check=finite_or_null)
    tally = Tally("nuscenes-plan-hypothesis")
    tally.add(verdict, f"pred {pred.shape} {convention.value}", n, detail)
    tally.check()
