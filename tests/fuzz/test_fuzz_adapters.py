"""Fuzzing every adapter: seeded mutants of the real samples and of the adapter tests' generated sources.

Each mutant is converted with :func:`cmmi_bench.core.conversion.convert` (not strict, as the CLI
defaults). The verdicts are those of :mod:`fuzzlib`; for an adapter, a *result* must pass
``cmmi-bench validate`` (finite poses and boxes, unit quaternions, resolving references ...),
a *skip* must be counted in the manifest, a neutral mutation must give the same tables
(rows compared after sorting by token), and an *output is lost* when a scene the adapter
found is neither written nor counted as skipped.
"""

from __future__ import annotations

import gzip
import json
import pickle
import random
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
from fuzzlib import (
    HUGE_INTEGERS,
    NEGATIVE_INTEGERS,
    QUICK_MUTANTS,
    Kind,
    Mutant,
    Tally,
    extreme_leaf,
    extreme_number,
    file_bytes_mutant,
    fuzz,
    json_mutant,
    judge,
    mutant_count,
    out_of_order,
    random_structural,
    reorder_keys,
    run_with_timeout,
)

from cmmi_bench.core.adapter import Adapter
from cmmi_bench.core.conversion import convert
from cmmi_bench.core.store import Dataset
from cmmi_bench.core.validate import validate_dataset

_SORT_KEYS = ("sample_token", "token", "channel", "map_id", "element_id")


def _converted(adapter: Adapter, out: Path) -> dict[str, Any]:
    """Convert; the tables (sorted rows), the validation problems and the scene accounting."""
    discovered = len(adapter.scenes())
    manifest = convert(adapter, out, progress=False)
    dataset = Dataset(out)
    tables = {}
    for name in manifest.tables:
        frame = dataset.scan(name).collect()
        keys = [k for k in _SORT_KEYS if k in frame.columns]
        # a box's position among its sample's boxes follows the source's record order, which means nothing
        frame = frame.drop([c for c in ("box_index",) if c in frame.columns])
        tables[name] = frame.sort(keys) if keys else frame
    problems = [str(p) for p in validate_dataset(out).problems]
    return {"tables": tables, "problems": problems, "discovered": discovered, "counts": manifest.counts}


def _same_tables(a: dict[str, Any], b: dict[str, Any]) -> bool:
    return a["tables"].keys() == b["tables"].keys() and all(a["tables"][k].equals(b["tables"][k]) for k in a["tables"])


def _valid(value: dict[str, Any]) -> str | None:
    return "; ".join(value["problems"][:3]) or None


def _skipped(value: dict[str, Any]) -> bool:
    return value["counts"]["skipped"] > 0


def _lost(folder: Path, value: dict[str, Any]) -> str | None:
    counts = value["counts"]
    if counts["scenes"] + counts["skipped"] != value["discovered"]:
        return f"{value['discovered']} scenes found, {counts['scenes']} written, {counts['skipped']} skipped"
    return None


def _fuzz_adapter(
    component: str, base: Path, make: Any, mutators: list, tmp_path: Path, quick: int, value_ranges: list
) -> None:
    def evaluate(folder: Path) -> dict[str, Any]:
        out = folder.parent / f"{folder.name}.out"  # outside the source: adapters scan their folder
        shutil.rmtree(out, ignore_errors=True)  # a fresh conversion, never a resumed one
        try:
            return _converted(make(folder), out)
        finally:
            shutil.rmtree(out, ignore_errors=True)

    fuzz(
        component,
        base,
        evaluate,
        mutators,
        tmp_path,
        quick=quick,
        check=_valid,
        equal=_same_tables,
        skipped=_skipped,
        lost=_lost,
        value_ranges=value_ranges,
    ).check()


def _link_tree(src: Path, dst: Path) -> Path:
    """``dst`` mirroring ``src`` with symlinks (mutants unlink a file before writing it)."""
    for path in sorted(src.rglob("*")):
        if path.is_file():
            (dst / path.relative_to(src)).parent.mkdir(parents=True, exist_ok=True)
            (dst / path.relative_to(src)).symlink_to(path)
    return dst


# ----------------------------------------------------------------------------------------------
# nuScenes-style tables: the real Lyft tables and the hand-built nuScenes tables
# ----------------------------------------------------------------------------------------------


def _table_edit(table: str, edit):
    def apply(rows: list, rng: random.Random) -> list:
        return edit(rows, rng)

    return table, apply


def _set_field(key: str, value_of):
    def edit(rows: list, rng: random.Random) -> list:
        i = rng.randrange(len(rows))
        rows[i] = {**rows[i], key: value_of(rows[i].get(key), rng)}
        return rows

    return edit


def _bad_component(value: list, rng: random.Random) -> list:
    value = list(value)
    value[rng.randrange(len(value))] = rng.choice([float("nan"), float("inf")])
    return value


def _scaled(value: list, rng: random.Random) -> list:
    return [1.5 * v for v in value]


def _shuffle(rows: list, rng: random.Random) -> list:
    rng.shuffle(rows)
    return rows


def _duplicate_token(rows: list, rng: random.Random) -> list:
    row = rows[rng.randrange(len(rows))]
    other = rows[rng.randrange(len(rows))]
    return [*rows, {**other, "token": row["token"]}] if len(rows) > 1 else [*rows, dict(row)]


def _random_record(rows: list, rng: random.Random) -> list:
    i = rng.randrange(len(rows))
    rows[i] = random_structural(rows[i], rng)[1]
    return rows


def _many_boxes(folder: str):
    """520 more objects (annotation and instance records) in one sample: a well-formed crowd."""

    def factory(rng: random.Random) -> Mutant:
        seed = rng.randrange(1 << 30)

        def apply(root: Path) -> None:
            local = random.Random(seed)
            tables = {
                name: json.loads((root / folder / f"{name}.json").read_bytes())
                for name in ("sample_annotation", "instance")
            }
            template = tables["sample_annotation"][local.randrange(len(tables["sample_annotation"]))]
            category = next(i["category_token"] for i in tables["instance"] if i["token"] == template["instance_token"])
            for k in range(520):
                ann, inst = f"fuzz-ann-{k}", f"fuzz-inst-{k}"
                x, y, z = template["translation"]
                tables["sample_annotation"].append(
                    {
                        **template,
                        "token": ann,
                        "instance_token": inst,
                        "prev": "",
                        "next": "",
                        "translation": [x + 0.5 * (k % 40), y + 0.5 * (k // 40), z],
                    }
                )
                tables["instance"].append(
                    {
                        "token": inst,
                        "category_token": category,
                        "nbr_annotations": 1,
                        "first_annotation_token": ann,
                        "last_annotation_token": ann,
                    }
                )
            for name, rows in tables.items():
                (root / folder / f"{name}.json").unlink()
                (root / folder / f"{name}.json").write_text(json.dumps(rows))

        return Mutant(f"520 more boxes in one sample in {folder}", Kind.VALID, apply)

    return factory


def _same_instance_twice(rows: list, rng: random.Random) -> list:
    template = rows[rng.randrange(len(rows))]
    return [
        *rows,
        {
            **template,
            "token": "fuzz-twin",
            "prev": "",
            "next": "",
            "translation": [v + 1.0 for v in template["translation"]],
        },
    ]


def _tables_mutators(folder: str) -> list:
    core = [
        "sample",
        "sample_data",
        "ego_pose",
        "calibrated_sensor",
        "scene",
        "log",
        "sample_annotation",
        "instance",
        "category",
        "sensor",
    ]

    def on_table(table: str, label: str, kind: Kind, edit):
        return lambda rng: json_mutant(f"{folder}/{table}.json", label, kind, lambda rows, r: edit(rows, r), rng)

    def missing_table(rng: random.Random) -> Mutant:
        table = rng.choice(core)
        return Mutant(f"missing table {table}", Kind.INVALID, lambda f: (f / folder / f"{table}.json").unlink())

    return [
        (2, lambda rng: file_bytes_mutant(f"{folder}/{rng.choice(core)}.json", "truncate", rng)),
        (1, lambda rng: file_bytes_mutant(f"{folder}/{rng.choice(core)}.json", "flip", rng)),
        (1, lambda rng: on_table(rng.choice(core), "keys reordered", Kind.NEUTRAL, reorder_keys)(rng)),
        (
            1,
            lambda rng: on_table(
                rng.choice(["sample_annotation", "sample_data", "ego_pose", "instance"]),
                "records shuffled",
                Kind.NEUTRAL,
                _shuffle,
            )(rng),
        ),
        (1, missing_table),
        (1, on_table("ego_pose", "NaN/inf ego translation", Kind.INVALID, _set_field("translation", _bad_component))),
        (1, on_table("ego_pose", "non-unit ego quaternion", Kind.INVALID, _set_field("rotation", _scaled))),
        (1, on_table("sample_annotation", "NaN/inf box", Kind.INVALID, _set_field("translation", _bad_component))),
        (1, on_table("sample_annotation", "NaN/inf box size", Kind.INVALID, _set_field("size", _bad_component))),
        (
            1,
            on_table(
                "sample_annotation",
                "annotation pointing nowhere",
                Kind.INVALID,
                _set_field("sample_token", lambda v, r: "nowhere"),
            ),
        ),
        (
            1,
            on_table(
                "sample_annotation",
                "instance pointing nowhere",
                Kind.INVALID,
                _set_field("instance_token", lambda v, r: "nowhere"),
            ),
        ),
        (
            1,
            on_table(
                "sample_data",
                "ego pose pointing nowhere",
                Kind.INVALID,
                _set_field("ego_pose_token", lambda v, r: "nowhere"),
            ),
        ),
        (
            1,
            on_table(
                "category", "unknown category", Kind.INVALID, _set_field("name", lambda v, r: "vehicle.spaceship")
            ),
        ),
        (1, on_table("sample_annotation", "duplicate token", Kind.INVALID, _duplicate_token)),
        (1, on_table("ego_pose", "duplicate token", Kind.INVALID, _duplicate_token)),
        (1, _many_boxes(folder)),
        (1, on_table("sample_annotation", "one instance twice in a sample", Kind.INVALID, _same_instance_twice)),
        (1, on_table("calibrated_sensor", "non-unit sensor quaternion", Kind.INVALID, _set_field("rotation", _scaled))),
        (4, lambda rng: on_table(rng.choice(core), "random change of a record", Kind.ANY, _random_record)(rng)),
    ]


def _extreme_record(rows: list, rng: random.Random) -> list:
    i = rng.randrange(len(rows))
    rows[i] = extreme_leaf(rows[i], rng)[1]
    return rows


def _huge_or_negative(value: Any, rng: random.Random) -> int:
    return rng.choice(HUGE_INTEGERS + NEGATIVE_INTEGERS)


def _tables_value_ranges(folder: str) -> list:
    """Huge and negative point counts, NaN and out-of-range timestamps, absurd sizes, any number out of range."""

    def on_table(table: str, label: str, edit):
        return lambda rng: json_mutant(f"{folder}/{table}.json", label, Kind.ANY, lambda rows, r: edit(rows, r), rng)

    return [
        on_table("sample_annotation", "huge or negative point count", _set_field("num_lidar_pts", _huge_or_negative)),
        lambda rng: on_table(
            rng.choice(["sample", "sample_data", "ego_pose"]),
            "extreme timestamp",
            _set_field("timestamp", lambda v, r: r.choice([float("nan"), *HUGE_INTEGERS, *NEGATIVE_INTEGERS])),
        )(rng),
        on_table(
            "sample_annotation", "absurd box size", _set_field("size", lambda v, r: [r.choice([1e6, 1e300]), *v[1:]])
        ),
        lambda rng: on_table(
            rng.choice(["sample", "sample_data", "ego_pose", "sample_annotation", "calibrated_sensor"]),
            "extreme number",
            _extreme_record,
        )(rng),
    ]


def test_fuzz_lyft_tables(real_data: Path, tmp_path: Path) -> None:
    from cmmi_bench.adapters.nuscenes import NuScenesAdapter

    base = _link_tree(real_data / "lyft_nuscenes_schema" / "v1.01-train", tmp_path / "base")
    _fuzz_adapter(
        "lyft",
        base,
        lambda f: NuScenesAdapter(f, flavour="lyft", check_files=False),
        _tables_mutators("v1.01-train"),
        tmp_path,
        QUICK_MUTANTS,
        _tables_value_ranges("v1.01-train"),
    )


def test_fuzz_nuscenes_tables(tmp_path: Path) -> None:
    from test_nuscenes import write_tables

    from cmmi_bench.adapters.nuscenes import NuScenesAdapter

    write_tables(tmp_path / "base")
    _fuzz_adapter(
        "nuscenes",
        tmp_path / "base",
        lambda f: NuScenesAdapter(f, check_files=False),
        _tables_mutators("v1.0-test"),
        tmp_path,
        QUICK_MUTANTS,
        _tables_value_ranges("v1.0-test"),
    )


# ----------------------------------------------------------------------------------------------
# mmdetection3d info pickles: the real nuScenes keyframe with its LiDAR sweep and cameras
# ----------------------------------------------------------------------------------------------

KEYFRAME = "n015-2018-07-24-11-22-45+0800"
INFO = f"{KEYFRAME}.pkl"
PCD = f"{KEYFRAME}__LIDAR_TOP__1532402927647951.pcd.bin"


def _pickled(label: str, kind: Kind, edit):
    return lambda rng: json_mutant(INFO, label, kind, edit, rng, loads=pickle.loads, dumps=pickle.dumps)


def _in_sample(edit):
    def apply(obj: Any, rng: random.Random) -> Any:
        obj["data_list"][0] = edit(obj["data_list"][0], rng)
        return obj

    return apply


def _instance_field(key: str, value_of):
    def edit(sample: dict, rng: random.Random) -> dict:
        i = rng.randrange(len(sample["instances"]))
        sample["instances"][i] = {**sample["instances"][i], key: value_of(sample["instances"][i][key], rng)}
        return sample

    return edit


def _ego2global(value_of):
    def edit(sample: dict, rng: random.Random) -> dict:
        return {**sample, "ego2global": value_of(np.asarray(sample["ego2global"], float), rng).tolist()}

    return edit


def _poke_matrix(m: np.ndarray, rng: random.Random) -> np.ndarray:
    m[rng.randrange(3), 3] = rng.choice([float("nan"), float("inf")])
    return m


def _scale_rotation(m: np.ndarray, rng: random.Random) -> np.ndarray:
    m[:3, :3] *= 1.5
    return m


def _many_instances(sample: dict, rng: random.Random) -> dict:
    template = sample["instances"][0]
    extra = [{**template, "bbox_3d": [template["bbox_3d"][0] + 0.3 * k, *template["bbox_3d"][1:]]} for k in range(520)]
    return {**sample, "instances": [*sample["instances"], *extra]}


def _random_sample_change(sample: dict, rng: random.Random) -> dict:
    return random_structural(sample, rng)[1]


INFOS_MUTATORS = [
    (2, lambda rng: file_bytes_mutant(INFO, "truncate", rng)),
    (1, lambda rng: file_bytes_mutant(INFO, "flip", rng)),
    (1, lambda rng: file_bytes_mutant(PCD, "truncate", rng, record_size=20)),
    (1, lambda rng: file_bytes_mutant(PCD, "empty", rng)),
    # a missing sensor file keeps its keyframe (the absence is counted in the manifest): a valid result
    (1, lambda rng: Mutant("a camera image missing", Kind.VALID, lambda f: next(f.glob("*CAM_FRONT__*.jpg")).unlink())),
    (1, _pickled("NaN/inf ego2global", Kind.INVALID, _in_sample(_ego2global(_poke_matrix)))),
    (1, _pickled("ego2global not a rotation", Kind.INVALID, _in_sample(_ego2global(_scale_rotation)))),
    (1, _pickled("NaN/inf box", Kind.INVALID, _in_sample(_instance_field("bbox_3d", _bad_component)))),
    (1, _pickled("unknown label", Kind.INVALID, _in_sample(_instance_field("bbox_label_3d", lambda v, r: 99)))),
    (1, _pickled("wrong-length box", Kind.INVALID, _in_sample(_instance_field("bbox_3d", lambda v, r: list(v)[:5])))),
    (
        1,
        _pickled(
            "duplicate sample token",
            Kind.INVALID,
            lambda obj, rng: {**obj, "data_list": [obj["data_list"][0], dict(obj["data_list"][0])]},
        ),
    ),
    (1, _pickled("empty data_list", Kind.ANY, lambda obj, rng: {**obj, "data_list": []})),
    (1, _pickled("metainfo missing", Kind.INVALID, lambda obj, rng: {"data_list": obj["data_list"]})),
    (1, _pickled("520 more boxes", Kind.VALID, _in_sample(_many_instances))),
    (4, _pickled("random change", Kind.ANY, _in_sample(_random_sample_change))),
]


INFOS_VALUE_RANGES = [
    _pickled("huge or negative point count", Kind.ANY, _in_sample(_instance_field("num_lidar_pts", _huge_or_negative))),
    _pickled(
        "extreme timestamp",
        Kind.ANY,
        _in_sample(lambda d, r: {**d, "timestamp": r.choice([float("nan"), 1e300, -1.0, 2**63])}),
    ),
    _pickled(
        "absurd box size",
        Kind.ANY,
        _in_sample(_instance_field("bbox_3d", lambda v, r: [*v[:3], r.choice([1e6, 1e300]), *v[4:]])),
    ),
    _pickled("extreme number", Kind.ANY, _in_sample(lambda d, r: extreme_leaf(d, r)[1])),
]


def test_fuzz_nuscenes_infos(real_data: Path, tmp_path: Path) -> None:
    from cmmi_bench.adapters.nuscenes_infos import NuScenesInfosAdapter

    base = _link_tree(real_data / "nuscenes_keyframe", tmp_path / "base")
    (
        base / INFO
    ).unlink()  # a copy, not a link: the adapter resolves the pickle's path and finds the sensor files beside it
    (base / INFO).write_bytes((real_data / "nuscenes_keyframe" / INFO).read_bytes())
    _fuzz_adapter(
        "nuscenes-infos",
        base,
        lambda f: NuScenesInfosAdapter(f / INFO),
        INFOS_MUTATORS,
        tmp_path,
        QUICK_MUTANTS,
        INFOS_VALUE_RANGES,
    )


# ----------------------------------------------------------------------------------------------
# Argoverse 2: the real log cut to its first 4 annotated sweeps
# ----------------------------------------------------------------------------------------------

AV2_LOG = "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"
AV2_FILES = [
    "annotations.feather",
    "city_SE3_egovehicle.feather",
    "calibration/egovehicle_SE3_sensor.feather",
    "calibration/intrinsics.feather",
]


def _feather(name: str, label: str, kind: Kind, edit):
    def factory(rng: random.Random) -> Mutant:
        seed = rng.randrange(1 << 30)

        def apply(folder: Path) -> None:
            path = folder / "val" / AV2_LOG / name
            table = edit(pl.read_ipc(path), random.Random(seed))
            path.unlink()
            table.write_ipc(path)

        return Mutant(f"{label} in {name}", kind, apply)

    return factory


def _set_cell(column: str, value: Any):
    def edit(table: pl.DataFrame, rng: random.Random) -> pl.DataFrame:
        values = table[column].to_list()
        values[rng.randrange(len(values))] = value(rng) if callable(value) else value
        return table.with_columns(
            pl.Series(column, values, dtype=None if isinstance(values[0], str) else table[column].dtype)
        )

    return edit


def _scale_quaternion(table: pl.DataFrame, rng: random.Random) -> pl.DataFrame:
    i = rng.randrange(table.height)
    factor = pl.when(pl.int_range(pl.len()) == i).then(1.5).otherwise(1.0)
    return table.with_columns(*(pl.col(c) * factor for c in ("qw", "qx", "qy", "qz")))


def _nan(rng: random.Random) -> float:
    return rng.choice([float("nan"), float("inf")])


AV2_MUTATORS = [
    (2, lambda rng: file_bytes_mutant(f"val/{AV2_LOG}/{rng.choice(AV2_FILES)}", "truncate", rng)),
    (1, lambda rng: file_bytes_mutant(f"val/{AV2_LOG}/{rng.choice(AV2_FILES)}", "flip", rng)),
    (
        1,
        lambda rng: file_bytes_mutant(
            f"val/{AV2_LOG}/sensors/lidar/315966265259836000.feather", rng.choice(["truncate", "empty"]), rng
        ),
    ),
    (
        1,
        lambda rng: file_bytes_mutant(
            f"val/{AV2_LOG}/map/log_map_archive_{AV2_LOG}____PIT_city_47896.json", "truncate", rng
        ),
    ),
    (
        1,
        lambda rng: Mutant(
            "missing pose table", Kind.INVALID, lambda f: (f / "val" / AV2_LOG / "city_SE3_egovehicle.feather").unlink()
        ),
    ),
    (
        1,
        _feather(
            "annotations.feather",
            "rows shuffled",
            Kind.NEUTRAL,
            lambda t, rng: t.sample(fraction=1.0, shuffle=True, seed=rng.randrange(1 << 30)),
        ),
    ),
    (
        1,
        lambda rng: _feather(
            "city_SE3_egovehicle.feather",
            "NaN/inf pose",
            Kind.INVALID,
            _set_cell(rng.choice(["tx_m", "ty_m", "qw"]), _nan),
        )(rng),
    ),
    (1, _feather("city_SE3_egovehicle.feather", "non-unit quaternion", Kind.INVALID, _scale_quaternion)),
    (
        1,
        lambda rng: _feather(
            "annotations.feather", "NaN/inf box", Kind.INVALID, _set_cell(rng.choice(["tx_m", "length_m", "qz"]), _nan)
        )(rng),
    ),
    (1, _feather("annotations.feather", "unknown category", Kind.INVALID, _set_cell("category", "SPACESHIP"))),
    (1, _feather("annotations.feather", "non-unit box quaternion", Kind.INVALID, _scale_quaternion)),
    (
        1,
        lambda rng: _feather(
            "annotations.feather",
            "missing column",
            Kind.INVALID,
            lambda t, r: t.drop(r.choice(["tx_m", "category", "track_uuid"])),
        )(rng),
    ),
    (
        1,
        _feather(
            "annotations.feather",
            "text in a number column",
            Kind.INVALID,
            lambda t, rng: t.with_columns(pl.col("tx_m").cast(pl.String)),
        ),
    ),
    (
        1,
        _feather(
            "annotations.feather",
            "duplicate row",
            Kind.INVALID,
            lambda t, rng: pl.concat([t, t[rng.randrange(t.height)]]),
        ),
    ),
]


AV2_VALUE_RANGES = [
    # int64 in the file: values past int32 (the schema's column) and negative ones
    _feather(
        "annotations.feather",
        "huge or negative num_interior_pts",
        Kind.ANY,
        _set_cell("num_interior_pts", lambda r: r.choice([2**31, 2**40, 2**63 - 1, -1])),
    ),
    lambda rng: _feather(
        rng.choice(["annotations.feather", "city_SE3_egovehicle.feather"]),
        "extreme timestamp",
        Kind.ANY,
        _set_cell("timestamp_ns", lambda r: r.choice([-1, 0, 2**62, 2**63 - 1])),
    )(rng),
    _feather(
        "city_SE3_egovehicle.feather",
        "pose rows out of order",
        Kind.NEUTRAL,
        lambda t, rng: t[out_of_order(list(range(t.height)), rng)],
    ),
    lambda rng: _feather(
        "annotations.feather",
        "absurd box size",
        Kind.ANY,
        _set_cell(rng.choice(["length_m", "width_m", "height_m"]), lambda r: r.choice([1e6, 1e300, -1.0])),
    )(rng),
    _feather("calibration/intrinsics.feather", "zero image size", Kind.ANY, _set_cell("height_px", 0)),
]


def test_fuzz_av2(real_data: Path, tmp_path: Path) -> None:
    from cmmi_bench.adapters.av2 import AV2Adapter

    src = real_data / "argoverse2" / "sensor" / "val" / AV2_LOG
    log = _link_tree(src, tmp_path / "base" / "val" / AV2_LOG)
    (log / "annotations.feather").unlink()
    table = pl.read_ipc(src / "annotations.feather")
    keep = table["timestamp_ns"].unique().sort()[:4]
    table.filter(pl.col("timestamp_ns").is_in(keep.implode())).write_ipc(log / "annotations.feather")
    _fuzz_adapter(
        "av2", tmp_path / "base", lambda f: AV2Adapter(f), AV2_MUTATORS, tmp_path, QUICK_MUTANTS, AV2_VALUE_RANGES
    )


# ----------------------------------------------------------------------------------------------
# NAVSIM / OpenScene: the adapter test's log (30 frames) and nuPlan map
# ----------------------------------------------------------------------------------------------

NAVSIM_LOG = "navsim_logs/navtest/2021.06.03.12.02.06_veh-35_01100_01227.pkl"


def _frames(label: str, kind: Kind, edit):
    return lambda rng: json_mutant(NAVSIM_LOG, label, kind, edit, rng, loads=pickle.loads, dumps=pickle.dumps)


def _one_frame(edit):
    def apply(frames: list, rng: random.Random) -> list:
        i = rng.randrange(len(frames))
        frames[i] = edit(frames[i], rng)
        return frames

    return apply


def _frame_array(key: tuple, value: float):
    def edit(frame: dict, rng: random.Random) -> dict:
        target = frame
        for k in key[:-1]:
            target = target[k]
        array = np.array(target[key[-1]], dtype=float)
        if array.size:
            array.reshape(-1)[rng.randrange(array.size)] = value
        target[key[-1]] = array
        return frame

    return edit


def _navsim_boxes(frame: dict, rng: random.Random) -> dict:
    anns = frame["anns"]
    if not len(anns["gt_names"]):
        return frame
    n = 520
    base = np.repeat(anns["gt_boxes"][:1], n, axis=0)
    base[:, 0] += 0.4 * np.arange(n) % 40
    base[:, 1] += 0.4 * (np.arange(n) // 40)
    frame["anns"] = {
        "gt_boxes": np.concatenate([anns["gt_boxes"], base]),
        "gt_names": np.concatenate([anns["gt_names"], np.repeat(anns["gt_names"][:1], n)]),
        "gt_velocity_3d": np.concatenate([anns["gt_velocity_3d"], np.repeat(anns["gt_velocity_3d"][:1], n, axis=0)]),
        "instance_tokens": [*anns["instance_tokens"], *(f"fuzz-{k}" for k in range(n))],
        "track_tokens": [*anns["track_tokens"], *(f"fuzz-track-{k}" for k in range(n))],
    }
    return frame


def _navsim_random(frame: dict, rng: random.Random) -> dict:
    return random_structural(frame, rng)[1]


NAVSIM_MUTATORS = [
    (2, lambda rng: file_bytes_mutant(NAVSIM_LOG, "truncate", rng)),
    (1, lambda rng: file_bytes_mutant(NAVSIM_LOG, "flip", rng)),
    (
        1,
        _frames(
            "NaN/inf ego translation", Kind.INVALID, _one_frame(_frame_array(("ego2global_translation",), float("nan")))
        ),
    ),
    (
        1,
        _frames(
            "non-unit ego quaternion",
            Kind.INVALID,
            _one_frame(lambda f, r: {**f, "ego2global_rotation": 2.0 * np.asarray(f["ego2global_rotation"])}),
        ),
    ),
    (1, _frames("NaN/inf box", Kind.INVALID, _one_frame(_frame_array(("anns", "gt_boxes"), float("inf"))))),
    (
        1,
        _frames(
            "duplicate token",
            Kind.INVALID,
            lambda frames, rng: [*frames[:5], {**frames[6], "token": frames[5]["token"]}, *frames[6:]],
        ),
    ),
    (
        1,
        _frames(
            "unknown object type",
            Kind.INVALID,
            _one_frame(
                lambda f, r: {
                    **f,
                    "anns": {**f["anns"], "gt_names": np.array(["spaceship"] * len(f["anns"]["gt_names"]))},
                }
            ),
        ),
    ),
    (1, _frames("empty log", Kind.ANY, lambda frames, rng: [])),
    (1, _frames("keys reordered", Kind.NEUTRAL, lambda frames, rng: reorder_keys(frames, rng))),
    (
        1,
        _frames(
            "wrong box shape",
            Kind.INVALID,
            _one_frame(lambda f, r: {**f, "anns": {**f["anns"], "gt_boxes": f["anns"]["gt_boxes"][:, :5]}}),
        ),
    ),
    (1, _frames("520 more boxes", Kind.VALID, _one_frame(_navsim_boxes))),
    (4, _frames("random change of a frame", Kind.ANY, _one_frame(_navsim_random))),
]


NAVSIM_VALUE_RANGES = [
    _frames("frames out of order", Kind.ANY, out_of_order),
    _frames(
        "extreme timestamp",
        Kind.ANY,
        _one_frame(lambda f, r: {**f, "timestamp": r.choice([-1, 2**62, 2**63 - 1, float("nan")])}),
    ),
    _frames(
        "absurd box value",
        Kind.ANY,
        _one_frame(lambda f, r: _frame_array(("anns", "gt_boxes"), r.choice([1e6, 1e300, -1e12]))(f, r)),
    ),
    _frames("extreme number", Kind.ANY, _one_frame(lambda f, r: extreme_leaf(f, r)[1])),
]


def test_fuzz_navsim(tmp_path: Path) -> None:
    from test_navsim import FRAMES, make_frame, write_log
    from test_nuplan_map import build_test_map

    from cmmi_bench.adapters.navsim import NavsimAdapter

    base = tmp_path / "base"
    build_test_map(base / "maps")
    write_log(base / "navsim_logs" / "navtest", [make_frame(i) for i in range(FRAMES)])
    make = lambda f: NavsimAdapter(f / "navsim_logs" / "navtest", f / "maps")  # noqa: E731
    _fuzz_adapter("navsim", base, make, NAVSIM_MUTATORS, tmp_path, QUICK_MUTANTS, NAVSIM_VALUE_RANGES)


# ----------------------------------------------------------------------------------------------
# Bench2Drive clips: the adapter test's clip (gzip JSON, JPEG, LAZ)
# ----------------------------------------------------------------------------------------------


def _anno(label: str, kind: Kind, edit):
    def factory(rng: random.Random) -> Mutant:
        seed = rng.randrange(1 << 30)
        frame = rng.randrange(12)

        def apply(folder: Path) -> None:
            from test_bench2drive import CLIP

            path = folder / CLIP / "anno" / f"{frame:05d}.json.gz"
            obj = edit(json.loads(gzip.decompress(path.read_bytes())), random.Random(seed))
            path.unlink()
            path.write_bytes(gzip.compress(json.dumps(obj, allow_nan=True).encode()))

        return Mutant(f"{label} in frame {frame}", kind, apply)

    return factory


def _clip_file(rel: str, op: str, **kwargs):
    def factory(rng: random.Random) -> Mutant:
        from test_bench2drive import CLIP

        return file_bytes_mutant(f"{CLIP}/{rel}", op, rng, **kwargs)

    return factory


def _actor_field(key: str, value: Any):
    def edit(anno: dict, rng: random.Random) -> dict:
        i = rng.randrange(1, len(anno["bounding_boxes"]))
        anno["bounding_boxes"][i][key] = value(anno["bounding_boxes"][i][key], rng) if callable(value) else value
        return anno

    return edit


def _many_actors(anno: dict, rng: random.Random) -> dict:
    template = anno["bounding_boxes"][1]
    for k in range(520):
        location = [
            template["location"][0] + 0.5 * (k % 40),
            template["location"][1] - 0.5 * (k // 40),
            template["location"][2],
        ]
        anno["bounding_boxes"].append({**template, "id": f"9{k:04d}", "location": location, "center": location})
    return anno


B2D_MUTATORS = [
    (2, lambda rng: _clip_file(f"anno/{rng.randrange(12):05d}.json.gz", "truncate")(rng)),
    (1, lambda rng: _clip_file(f"anno/{rng.randrange(12):05d}.json.gz", "flip")(rng)),
    (1, lambda rng: _clip_file("lidar/00005.laz", rng.choice(["truncate", "empty"]))(rng)),
    (1, lambda rng: _clip_file("camera/rgb_front/00005.jpg", rng.choice(["truncate", "empty"]))(rng)),
    (
        1,
        _anno(
            "NaN/inf ego location",
            Kind.INVALID,
            lambda a, r: {
                **a,
                "bounding_boxes": [
                    {**a["bounding_boxes"][0], "location": [float("nan"), 0.0, 0.0]},
                    *a["bounding_boxes"][1:],
                ],
            },
        ),
    ),
    (1, _anno("NaN/inf actor extent", Kind.INVALID, _actor_field("extent", _bad_component))),
    (1, _anno("NaN/inf actor location", Kind.INVALID, _actor_field("location", _bad_component))),
    (1, _anno("ego missing", Kind.INVALID, lambda a, r: {**a, "bounding_boxes": a["bounding_boxes"][1:]})),
    (1, _anno("keys reordered", Kind.NEUTRAL, reorder_keys)),
    (1, _anno("520 more actors", Kind.VALID, _many_actors)),
    (4, _anno("random change", Kind.ANY, lambda a, r: random_structural(a, r)[1])),
]


B2D_VALUE_RANGES = [
    _anno("absurd actor extent", Kind.ANY, _actor_field("extent", lambda v, r: [r.choice([1e6, 1e300, -1.0]), *v[1:]])),
    _anno("extreme ego speed", Kind.ANY, lambda a, r: {**a, "speed": extreme_number(1.0, r)}),
    _anno("extreme number", Kind.ANY, lambda a, r: extreme_leaf(a, r)[1]),
]


def test_fuzz_bench2drive(tmp_path: Path) -> None:
    from test_bench2drive import write_clip

    from cmmi_bench.adapters.bench2drive import Bench2DriveAdapter

    write_clip(tmp_path / "base")
    _fuzz_adapter(
        "bench2drive",
        tmp_path / "base",
        lambda f: Bench2DriveAdapter(f),
        B2D_MUTATORS,
        tmp_path,
        QUICK_MUTANTS,
        B2D_VALUE_RANGES,
    )


# ----------------------------------------------------------------------------------------------
# MCAP: the real rosbag2 files and the adapter test's hand-built ROS 2 driving recording
# ----------------------------------------------------------------------------------------------

MCAP_REAL = ["talker.mcap", "only_topics.mcap", "wbag_0.mcap"]


def _mcap_mutators() -> list:
    names = ["drive.mcap", *MCAP_REAL]
    return [
        (3, lambda rng: file_bytes_mutant(rng.choice(names), "truncate", rng)),
        (3, lambda rng: file_bytes_mutant(rng.choice(names), "flip", rng)),
        (1, lambda rng: file_bytes_mutant(rng.choice(names), "empty", rng)),
    ]


def _log_time_mutant(label: str, new_times) -> Any:
    """Rewrite drive.mcap record by record with ``new_times(log_times, rng)`` as the messages' log and publish times."""

    def factory(rng: random.Random) -> Mutant:
        seed = rng.randrange(1 << 30)

        def apply(folder: Path) -> None:
            from mcap.reader import make_reader
            from mcap.writer import Writer

            path = folder / "drive.mcap"
            with open(path, "rb") as fh:
                messages = list(make_reader(fh).iter_messages())
            times = new_times([m.log_time for _, _, m in messages], random.Random(seed))
            path.unlink()
            with open(path, "wb") as fh:
                writer = Writer(fh)
                writer.start(profile="ros2")
                schemas: dict[int, int] = {}
                channels: dict[int, int] = {}
                for (schema, channel, message), t in zip(messages, times):
                    if schema.id not in schemas:
                        schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
                    if channel.id not in channels:
                        channels[channel.id] = writer.register_channel(
                            channel.topic, channel.message_encoding, schemas[schema.id], channel.metadata
                        )
                    writer.add_message(channels[channel.id], t, message.data, t)
                writer.finish()

        return Mutant(f"{label} in drive.mcap", Kind.ANY, apply)

    return factory


def _one_time(value_of):
    def edit(times: list, rng: random.Random) -> list:
        i = rng.randrange(len(times))
        return [*times[:i], value_of(times[i], rng), *times[i + 1 :]]

    return edit


#: Value ranges: log times (uint64 nanoseconds) out of order, zero, past int64, at the uint64 edge
MCAP_VALUE_RANGES = [
    _log_time_mutant("log times out of order", out_of_order),
    _log_time_mutant("extreme log time", _one_time(lambda t, r: r.choice([0, 1, 2**63, 2**64 - 1]))),
]


def test_fuzz_mcap(real_data: Path, tmp_path: Path) -> None:
    from test_mcap import write_drive

    from cmmi_bench.adapters.mcap import McapAdapter

    base = tmp_path / "base"
    base.mkdir()
    write_drive(base / "drive.mcap", seconds=3.0)
    for name in MCAP_REAL:
        (base / name).symlink_to(real_data / "mcap" / name)
    _fuzz_adapter("mcap", base, lambda f: McapAdapter(f), _mcap_mutators(), tmp_path, QUICK_MUTANTS, MCAP_VALUE_RANGES)


# ----------------------------------------------------------------------------------------------
# the synthetic world: its inputs are a seed and a config
# ----------------------------------------------------------------------------------------------

_SYNTH_VALUES = {
    "duration_s": ([0.5, 1.0, 2.5], [0.0, -1.0, float("nan"), float("inf")]),
    "event_share": ([0.0, 0.5, 1.0], [-0.1, 1.5, float("nan")]),
    "box_range_m": ([5.0, 60.0, 150.0], [0.0, -5.0, float("nan"), float("inf")]),
    "val_fraction": ([0.0, 0.2, 1.0], [2.0, float("nan")]),
}


def _synthetic_config(index: int) -> tuple[int, dict[str, float]]:
    """Mutant ``index``: a seed and config values, one in three of them out of range."""
    rng = random.Random(f"synthetic:{index}")
    values = {name: rng.choice(bad if rng.random() < 0.3 else good) for name, (good, bad) in _SYNTH_VALUES.items()}
    return rng.randrange(2**31), values


def test_fuzz_synthetic(tmp_path: Path) -> None:
    """A config the world cannot honour is refused with a ValueError naming the field when the
    config is built; any config it accepts converts to a dataset that validates, and converting
    it again gives the same tables (the world is a pure function of seed and config)."""
    from cmmi_bench.synth.adapter import SyntheticAdapter
    from cmmi_bench.synth.world import SynthConfig

    tally = Tally("synthetic")
    for index in range(mutant_count(4)):
        seed, values = _synthetic_config(index)
        try:
            config = SynthConfig(sensors=False, **values)
        except ValueError as exc:
            tally.add(
                "error" if any(name in str(exc) for name in values) else "wrong",
                str(values),
                index,
                f"config error naming no field: {exc}",
            )
            continue
        first = run_with_timeout(lambda: _converted(SyntheticAdapter(1, seed, config), tmp_path / f"{index}-a"))
        verdict, detail = judge(Kind.ANY, first, baseline=None, equal=_same_tables, check=_valid, skipped=_skipped)
        if verdict == "result":
            second = run_with_timeout(lambda: _converted(SyntheticAdapter(1, seed, config), tmp_path / f"{index}-b"))
            if second.status != "result" or not _same_tables(first.value, second.value):
                verdict, detail = "wrong", "the same seed and config gave other tables"
        tally.add(verdict, str(values), index, detail)
        shutil.rmtree(tmp_path / f"{index}-a", ignore_errors=True)
        shutil.rmtree(tmp_path / f"{index}-b", ignore_errors=True)
    tally.check()
