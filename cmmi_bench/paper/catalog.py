"""Every table of the CMMI paper: its columns, units, better direction and measured sources.

A :class:`TableSpec` says how one paper table is laid out (descriptor columns such as the
input modality or the ablation's check marks, then metric columns), which row groups the
paper separates and ranks (the paper bolds the best and underlines the second-best result
within some groups only), and, per metric column, which ``metrics.json`` of which evaluator
fills it for a row measured here (:class:`MetricSource`). The published rows themselves are
data files (:mod:`cmmi_bench.paper.published`).

Examples
--------
>>> spec = table_spec("navsim-v1")
>>> [c.key for c in spec.metrics]
['nc', 'dac', 'ttc', 'comfort', 'ep', 'pdms']
>>> spec.metric("pdms").source.protocol.version
'v1.1'
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import Any

from cmmi_bench.core.errors import InputError
from cmmi_bench.metrics.protocols import AV2_API_VERSION


class Direction(str, Enum):
    """Which way a metric is better."""

    higher = "higher"
    lower = "lower"  # type: ignore[assignment]  # shadows str.lower, which nothing calls on a Direction


class AttributeKind(str, Enum):
    """A descriptor column: free ``text`` (modality, backbone) or a ``check`` mark (✓ / ✗ or blank)."""

    text = "text"
    check = "check"


@dataclass(frozen=True, slots=True)
class Protocol:
    """One evaluator's rules, as ``metrics.json`` names them.

    ``inputs`` are ``metrics.json`` ``inputs`` entries a report must have (e.g. the BEV
    segmentation class set); ``size_fields`` are the dotted places (``inputs.scenes``,
    ``extra.denominator``; the first present one counts) that hold how much was scored, in ``size_unit``;
    ``benchmark_size`` is that count on the split the paper reports (``None`` where the paper's split size is not known
    here).
    """

    name: str
    version: str
    title: str
    size_fields: tuple[str, ...]
    size_unit: str
    benchmark_size: int | None
    benchmark_split: str
    inputs: tuple[tuple[str, Any], ...] = ()

    def accepts(self, protocol: str, version: str, inputs: dict[str, Any]) -> bool:
        """Whether a report of ``protocol`` / ``version`` with ``inputs`` follows these rules."""
        return protocol == self.name and version == self.version and all(inputs.get(k) == v for k, v in self.inputs)


@dataclass(frozen=True, slots=True)
class MetricSource:
    """Where a measured value comes from: ``summary[key]`` (or ``per_class[per_class][key]``)
    of a report under ``protocol``, times ``scale`` (fractions to the paper's percent)."""

    protocol: Protocol
    key: str
    scale: float = 1.0
    per_class: str | None = None


@dataclass(frozen=True, slots=True)
class Attribute:
    """A descriptor column (not ranked): ``key`` in the data files, ``header`` as printed."""

    key: str
    header: str
    kind: AttributeKind = AttributeKind.text
    #: how a check column prints False: "✗" (the paper's \\ding{55}), "-" or "" (blank)
    false_mark: str = "✗"


@dataclass(frozen=True, slots=True)
class Metric:
    """A metric column: ``key``, ``header`` (plain) and ``latex`` header, ``unit``, ``decimals``
    as the paper prints them, the better ``direction``, and the measured ``source`` (``None``
    where this toolkit cannot measure it, e.g. the nuScenes test split whose labels are withheld)."""

    key: str
    header: str
    latex: str
    unit: str
    decimals: int
    direction: Direction
    source: MetricSource | None


@dataclass(frozen=True, slots=True)
class Group:
    """A block of rows the paper separates by a rule, with its heading (or none)."""

    key: str
    heading: str | None


class VariantKey(str, Enum):
    """What a measured run's ``run.json`` is matched on to find its ablation row."""

    variant = "variant"
    backbone = "backbone"


@dataclass(frozen=True, slots=True)
class TableSpec:
    """One paper table.

    ``label`` is the paper's ``\\label``; ``marked_groups`` the groups the paper ranks (bold /
    underline), empty for tables it does not mark; ``transposed`` tables print methods as
    columns (the paper's segmentation tables); ``variant_key`` is set for ablation tables, whose
    measured rows are matched to published rows by ``run.json``.
    """

    name: str
    label: str
    title: str
    attributes: tuple[Attribute, ...]
    metrics: tuple[Metric, ...]
    groups: tuple[Group, ...]
    marked_groups: frozenset[str]
    transposed: bool = False
    variant_key: VariantKey | None = None
    model: str | None = None  # ablation tables: the model whose variants they compare
    note: str | None = None  # what a reader comparing with this table should know, shown in the caption

    def metric(self, key: str) -> Metric:
        """The metric column ``key``."""
        return next(m for m in self.metrics if m.key == key)

    @property
    def protocols(self) -> tuple[Protocol, ...]:
        """The evaluators whose reports fill this table, in column order, without repeats."""
        out: list[Protocol] = []
        for m in self.metrics:
            if m.source is not None and m.source.protocol not in out:
                out.append(m.source.protocol)
        return tuple(out)


NAVSIM_NAVTEST = 12_146  # navtest tokens, the split of both NAVSIM tables
NUSCENES_VAL = 6_019  # nuScenes v1.0-trainval val keyframes

NAVSIM_V1 = Protocol(
    "navsim", "v1.1", "NAVSIM v1.1 PDMS", ("inputs.scenes", "summary.rows"), "scenes", NAVSIM_NAVTEST, "navtest"
)
NAVSIM_V2 = Protocol(
    "navsim", "v2", "NAVSIM v2 EPDMS", ("inputs.scenes", "summary.rows"), "scenes", NAVSIM_NAVTEST, "navtest"
)
BENCH2DRIVE = Protocol(
    "bench2drive", "v0.0.3", "Bench2Drive", ("extra.denominator", "summary.routes"), "routes", 220, "bench2drive220"
)
OPEN_LOOP = Protocol(
    "nuscenes-open-loop",
    "omnidrive",
    "nuScenes open-loop (OmniDrive convention)",
    ("inputs.samples_counted",),
    "samples",
    NUSCENES_VAL,
    "nuScenes val",
)
NUSCENES_DET = Protocol(
    "nuscenes-detection",
    "detection_cvpr_2019",
    "nuScenes detection",
    ("inputs.samples",),
    "samples",
    NUSCENES_VAL,
    "nuScenes val",
)
AV2_DET = Protocol(
    "av2-detection",
    f"av2-api {AV2_API_VERSION}, roi on",
    "Argoverse 2 detection",
    ("inputs.sweeps",),
    "sweeps",
    None,
    "Argoverse 2 val",
)
NUSCENES_SEG = Protocol(
    "bev-segmentation",
    "bevfusion-evaluate_map",
    "BEV segmentation (nuScenes classes)",
    ("inputs.samples",),
    "samples",
    NUSCENES_VAL,
    "nuScenes val",
    (("classes", "nuscenes"),),
)
AV2_SEG = Protocol(
    "bev-segmentation",
    "bevfusion-evaluate_map",
    "BEV segmentation (Argoverse 2 classes)",
    ("inputs.samples",),
    "samples",
    None,
    "Argoverse 2 val",
    (("classes", "av2"),),
)

_UP, _DOWN = r"~$\uparrow$", r"~$\downarrow$"


def _metric(
    key: str,
    header: str,
    source: MetricSource | None,
    decimals: int = 1,
    direction: Direction = Direction.higher,
    unit: str = "%",
) -> Metric:
    """A metric column; ``header`` gets the paper's arrow (↑ plain, ``$\\uparrow$`` in LaTeX)."""
    up = direction is Direction.higher
    return Metric(
        key,
        header + (" ↑" if up else " ↓"),
        header.replace("%", r"\%") + (_UP if up else _DOWN),
        unit,
        decimals,
        direction,
        source,
    )


def _navsim_metrics(protocol: Protocol) -> tuple[Metric, ...]:
    keys = (("nc", "NC"), ("dac", "DAC"), ("ttc", "TTC"), ("comfort", "Comf."), ("ep", "EP"), ("pdms", "PDMS"))
    return tuple(_metric(k, h, MetricSource(protocol, k)) for k, h in keys)


_ABLATION_GROUPS = (Group("ablations", None), Group("full", None))
_NUSCENES_AND_NAVSIM = (
    _metric("map", "mAP", MetricSource(NUSCENES_DET, "mean_ap", 100.0)),
    _metric("nds", "NDS", MetricSource(NUSCENES_DET, "nd_score", 100.0)),
    _metric("miou", "mIoU", MetricSource(NUSCENES_SEG, "miou", 100.0)),
    _metric("pdms", "PDMS", MetricSource(NAVSIM_V1, "pdms")),
    _metric("epdms", "EPDMS", MetricSource(NAVSIM_V2, "epdms")),
)


def _check(key: str, header: str, false_mark: str = "✗") -> Attribute:
    return Attribute(key, header, AttributeKind.check, false_mark)


def _open_loop_metrics() -> tuple[Metric, ...]:
    return tuple(
        _metric(
            f"{name}_{horizon}",
            f"{header} {label}",
            MetricSource(OPEN_LOOP, f"{name}_{horizon}"),
            2,
            Direction.lower,
            unit,
        )
        for name, header, unit in (
            ("l2", "L2 (m)", "m"),
            ("collision", "Collision (%)", "%"),
            ("intersection", "Intersection (%)", "%"),
        )
        for horizon, label in (("1s", "1s"), ("2s", "2s"), ("3s", "3s"), ("avg", "Avg."))
    )


def _b2d_metrics() -> tuple[Metric, ...]:
    core = (
        ("ds", "DS", "driving_score", "%"),
        ("rc", "RC", "route_completion", "%"),
        ("is", "IS", "infraction_score", "fraction"),
        ("sr", "SR", "success_rate", "%"),
    )
    infractions = tuple(
        _metric(k, k.upper(), MetricSource(BENCH2DRIVE, k), 2, Direction.lower, "per km")
        for k in ("cp", "cv", "cl", "rl", "ss", "or", "ab", "yev")
    )
    return (*(_metric(k, h, MetricSource(BENCH2DRIVE, s), 2, unit=u) for k, h, s, u in core), *infractions)


_NUSCENES_SEG_CLASSES = (
    ("drivable", "Drivable", "drivable_area"),
    ("ped_crossing", "Ped.Cross.", "ped_crossing"),
    ("walkway", "Walkway", "walkway"),
    ("stop_line", "Stop Line", "stop_line"),
    ("carpark", "Carpark", "carpark_area"),
    ("divider", "Divider", "divider"),
)
_AV2_SEG_CLASSES = (
    ("drivable", "Drivable", "drivable"),
    ("bicycle", "Bicycle", "bicycle"),
    ("vehicle", "Vehicle", "vehicle"),
    ("stop_sign", "Stop sign", "stop_sign"),
    ("pedestrian", "Pedestrian", "pedestrian"),
    ("bollard", "Bollard", "bollard"),
)


def _seg_metrics(classes: tuple[tuple[str, str, str], ...], protocol: Protocol) -> tuple[Metric, ...]:
    rows = [_metric(k, h, MetricSource(protocol, f"iou_{c}", 100.0)) for k, h, c in classes]
    return (*rows, _metric("mean", "Average", MetricSource(protocol, "miou", 100.0)))


_AV2_DET_CLASSES = (
    ("vehicle", "Veh.", "regular_vehicle"),
    ("bus", "Bus", "bus"),
    ("pedestrian", "Ped.", "pedestrian"),
    ("truck", "Truck", "truck"),
    ("bicyclist", "Bicyclist", "bicyclist"),
)

_TEST_SPLIT_NOTE = (
    "The paper's nuScenes mAP / NDS here equal its nuScenes test-split numbers (Ours 74.0 / 78.0, BEVFusion "
    "69.2 / 71.8 in nuscenes-det); a measured row has what its nuscenes-det report scored."
)

TABLES: dict[str, TableSpec] = {
    spec.name: spec
    for spec in (
        TableSpec(
            "navsim-v1",
            "table_navsim-v1",
            "NAVSIM navtest, original open-loop metrics (PDMS)",
            (Attribute("paradigm", "Paradigm"), Attribute("backbone", "Backbone"), Attribute("input", "Input")),
            _navsim_metrics(NAVSIM_V1),
            (
                Group("traditional", "Traditional End-to-End Manner"),
                Group("vla", "VLA-Based End-to-End Manner"),
                Group("ours", None),
            ),
            frozenset({"vla", "ours"}),
        ),
        TableSpec(
            "navsim-v2",
            "table_navsim-v2",
            "NAVSIM navtest, extended open-loop metrics (EPDMS)",
            (Attribute("input", "Input"),),
            tuple(
                _metric(k, h, MetricSource(NAVSIM_V2, k))
                for k, h in (
                    ("nc", "NC"),
                    ("dac", "DAC"),
                    ("ep", "EP"),
                    ("ttc", "TTC"),
                    ("ddc", "DDC"),
                    ("lk", "LK"),
                    ("ec", "EC"),
                    ("epdms", "EPDMS"),
                )
            ),
            (Group("methods", None), Group("ours", None)),
            frozenset({"methods", "ours"}),
        ),
        TableSpec(
            "bench2drive",
            "table_benchdrive",
            "Bench2Drive closed-loop core metrics and subdivision infraction scores",
            (Attribute("input", "Input Modality"),),
            _b2d_metrics(),
            (
                Group("traditional", "Traditional End-to-End Manner"),
                Group("vla", "VLM/VLA-Based End-to-End Manner"),
                Group("ours", None),
            ),
            frozenset({"vla", "ours"}),
        ),
        TableSpec(
            "nuscenes-plan",
            "table_nuscenes",
            "nuScenes open-loop planning (OmniDrive convention)",
            (_check("ego_bev", "Ego Status BEV", "-"), _check("ego_planner", "Ego Status Planner", "-")),
            _open_loop_metrics(),
            (
                Group("traditional", "Traditional Modular End-to-End Paradigm"),
                Group("vla", "VLM/VLA-Based End-to-End Paradigm"),
                Group("ours", None),
            ),
            frozenset({"vla", "ours"}),
        ),
        TableSpec(
            "nuscenes-det",
            "table_perception-nuscene",
            "nuScenes 3D object detection, validation and test",
            (Attribute("modality", "Modality"),),
            (
                _metric("val_map", "val mAP", MetricSource(NUSCENES_DET, "mean_ap", 100.0)),
                _metric("val_nds", "val NDS", MetricSource(NUSCENES_DET, "nd_score", 100.0)),
                _metric("test_map", "test mAP", None),
                _metric("test_nds", "test NDS", None),
            ),
            (Group("methods", None), Group("ours", None)),
            frozenset({"methods", "ours"}),
        ),
        TableSpec(
            "av2-det",
            "table_arg_detection",
            "Argoverse 2 3D object detection",
            (),
            (
                _metric("map", "mAP", MetricSource(AV2_DET, "map")),
                *(_metric(k, h, MetricSource(AV2_DET, "ap", per_class=c)) for k, h, c in _AV2_DET_CLASSES),
            ),
            (Group("methods", None), Group("ours", None)),
            frozenset({"methods", "ours"}),
        ),
        TableSpec(
            "nuscenes-seg",
            "table_segment-nuscene",
            "nuScenes BEV map segmentation IoU (val)",
            (Attribute("modality", "Modality"),),
            _seg_metrics(_NUSCENES_SEG_CLASSES, NUSCENES_SEG),
            (Group("methods", None),),
            frozenset({"methods"}),
            transposed=True,
        ),
        TableSpec(
            "av2-seg",
            "table_segment-arg",
            "Argoverse 2 BEV segmentation IoU",
            (),
            _seg_metrics(_AV2_SEG_CLASSES, AV2_SEG),
            (Group("methods", None),),
            frozenset({"methods"}),
            transposed=True,
        ),
        TableSpec(
            "abl-manner",
            "table_abl_manner",
            "Ablation: interaction manners (nuScenes and NAVSIM)",
            (),
            _NUSCENES_AND_NAVSIM,
            _ABLATION_GROUPS,
            frozenset(),
            variant_key=VariantKey.variant,
            model="cmmi",
            note=_TEST_SPLIT_NOTE,
        ),
        TableSpec(
            "abl-interaction",
            "table_abl_interaction",
            "Ablation: AGOT and DCMT losses (nuScenes and NAVSIM)",
            (
                _check("l_reg", "AGOT L_reg"),
                _check("l_ot", "AGOT L_ot"),
                _check("l_unf", "DCMT L_unf"),
                _check("l_consist", "DCMT L_consist"),
            ),
            _NUSCENES_AND_NAVSIM,
            _ABLATION_GROUPS,
            frozenset(),
            variant_key=VariantKey.variant,
            model="cmmi",
            note=_TEST_SPLIT_NOTE,
        ),
        TableSpec(
            "abl-plan-loss",
            "table_abl_multi_traj",
            "Ablation: planning losses L_plan (NAVSIM)",
            (
                _check("l_match", "L_match", ""),
                _check("l_diversity", "L_diversity", ""),
                _check("l_cons", "L_cons.", ""),
            ),
            _navsim_metrics(NAVSIM_V1),
            (Group("rows", None),),
            frozenset(),
            variant_key=VariantKey.variant,
            model="cmmi",
        ),
        TableSpec(
            "abl-backbone",
            "table_abl_vlm",
            "Ablation: VLA foundations (NAVSIM)",
            (),
            _navsim_metrics(NAVSIM_V1),
            (Group("rows", None),),
            frozenset(),
            variant_key=VariantKey.backbone,
            model="cmmi",
        ),
        TableSpec(
            "abl-refine",
            "table_abl_opt",
            "Ablation: perception-oriented trajectory refinement objectives (NAVSIM)",
            (_check("prior", "Prior"), _check("drcm", "DRCM"), _check("srcm", "SRCM"), _check("smooth", "Smooth")),
            _navsim_metrics(NAVSIM_V1),
            (Group("full", None), Group("ablations", None)),
            frozenset(),
            variant_key=VariantKey.variant,
            model="cmmi",
        ),
    )
}


def table_spec(name: str) -> TableSpec:
    """The table called ``name`` (``cmmi-bench table --help`` lists them).

    Raises
    ------
    InputError
        For an unknown name.
    """
    try:
        return TABLES[name]
    except KeyError:
        raise InputError(None, "NAME", f"one of {', '.join(TABLES)}", got=repr(name)) from None
