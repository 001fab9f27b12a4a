"""Model configuration: one frozen dataclass, the ``tiny`` and ``paper`` presets.

Every switch an ablation flips is a field here, so an ablation is a
:func:`dataclasses.replace` of the full model's configuration and a test can check that it
differs in exactly the fields its name says (:mod:`cmmi_bench.models.registry`).

Frames: the BEV grid is in the sample's ego frame (rear axle, x forward, y left, metres);
see :class:`cmmi_bench.models.refine.BevGridSpec` for the raster convention.

Examples
--------
>>> cfg = preset("tiny")
>>> cfg.dim, cfg.visual_tokens, cfg.bev_tokens
(32, 16, 16)
>>> preset("paper").visual_tokens, preset("paper").bev_tokens
(576, 196)
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields, replace
from enum import Enum
from typing import Any

from cmmi_bench.core.taxonomy import AV2, Category
from cmmi_bench.models.choices import PlanLossForm, PriorSource


class CameraLidarFusion(str, Enum):
    """How camera and LiDAR tokens interact (the first stage of the multi-modality interaction)."""

    agot = "agot"  # Affinity-Guided OT two-way fusion (the paper)
    # BEVFusion: LSS camera-to-BEV lift at the token grid's resolution, then its ConvFuser with the LiDAR BEV map
    bevfusion = "bevfusion"
    none = "none"  # no camera: LiDAR-only counterpart


class PromptInteraction(str, Enum):
    """How the navigation prompt tokens are fused into the visual and BEV tokens."""

    dcmt = "dcmt"  # shared normalizing flow + latent AGOT (the paper)
    direct = "direct"  # AGOT between the un-transformed tokens and the text tokens (w/o DCMT)
    none = "none"  # no prompt interaction (text tokens only reach the planner)


class PriorCovariance(str, Enum):
    """The covariance ``Sigma_i`` of POTR's Mahalanobis prior."""

    posterior = "posterior"  # the DFM posterior's spread per waypoint and candidate (the paper)
    identity = "identity"  # Sigma = I (the public code's identity weight)


class Planner(str, Enum):
    """What produces the trajectory."""

    dfm = "dfm"  # discrete flow matching over numeric waypoint tokens
    ego_mlp = "ego-mlp"  # an MLP from the ego status alone
    constant_velocity = "constant-velocity"  # no learning: keep the current velocity


#: The ten nuScenes detection classes, in the devkit's order (nuscenes-devkit ``DETECTION_NAMES``):
#: the classes NDS and its mAP are defined over. Written out here (the models may not import
#: ``metrics``); ``tests/models`` checks them against ``metrics.nuscenes_detection.constants``.
NUSCENES_DETECTION_CLASSES: tuple[Category, ...] = (
    Category.car,
    Category.truck,
    Category.bus,
    Category.trailer,
    Category.construction_vehicle,
    Category.pedestrian,
    Category.motorcycle,
    Category.bicycle,
    Category.traffic_cone,
    Category.barrier,
)

#: The unified categories of every Argoverse 2 annotated class (:data:`cmmi_bench.core.taxonomy.AV2`),
#: in first-appearance order: the head's classes when trained on AV2.
AV2_DETECTION_CLASSES: tuple[Category, ...] = tuple(dict.fromkeys(AV2.values()))

#: Detection classes per source dataset (:func:`detection_classes_for`).
DETECTION_CLASSES: dict[str, tuple[Category, ...]] = {
    "nuscenes": NUSCENES_DETECTION_CLASSES,
    "av2": AV2_DETECTION_CLASSES,
}


def detection_classes_for(source: str) -> tuple[Category, ...]:
    """The detection head's classes for a model trained on ``source`` (``nuscenes`` or ``av2``;
    every other source uses the nuScenes ten, the default).

    Examples
    --------
    >>> len(detection_classes_for("nuscenes")), Category.sign in detection_classes_for("av2")
    (10, True)
    """
    return DETECTION_CLASSES.get(source, NUSCENES_DETECTION_CLASSES)


@dataclass(frozen=True)
class ModelConfig:
    """Everything that defines a model: sizes, inputs, interaction, heads, planner, losses.

    Sizes
        ``dim`` token width; ``image_size`` square camera input (pixels); ``patch_size``:
        visual tokens = ``(image_size / patch_size)**2``; ``bev_pool``: BEV tokens =
        ``bev_pool**2``; ``text_len`` text tokens (word-hash vocabulary ``text_vocab``).
    BEV grid (ego frame, metres)
        ``bev_range`` half-extent of the square grid around the rear axle, ``bev_resolution``
        cell size of the GT / predicted segmentation; the pillar grid has cells of
        ``pillar_resolution``; the BEV backbone downsamples by ``bev_stride`` (the detection
        heatmap lives on that feature map).
    Waypoint tokens
        ``token_low .. token_high`` metres every ``token_resolution``: the paper's 20,001 tokens
        at 0.01 m in ``paper``; ``tiny`` uses 0.1 m (2,001 tokens), which makes every (B, 16, V)
        posterior ten times cheaper on a CPU (a departure from the paper, for CPU training only).
    Loss weights
        a weight of 0 removes the term (and the ablation tests check it is not computed).
    """

    name: str = "tiny"
    dim: int = 32
    heads: int = 2
    layers: int = 2
    image_size: int = 64
    patch_size: int = 16
    use_camera: bool = True
    use_lidar: bool = True
    max_points: int = 4096
    pillar_resolution: float = 1.0
    bev_range: float = 32.0
    bev_resolution: float = 1.0
    bev_stride: int = 2
    bev_channels: int = 32
    bev_pool: int = 4
    #: The ``bevfusion`` fusion's LSS camera-to-BEV lift (:mod:`cmmi_bench.models.camera_lift`):
    #: depth bins ``(min, max, step)`` in metres along the optical axis, the channels of the
    #: camera BEV map, and the ego-frame height range ``(z_min, z_max)`` (metres) of the frustum
    #: points that are splatted (BEVFusion's ``zbound``; the others are dropped).
    camera_depth: tuple[float, float, float] = (1.0, 41.0, 2.5)
    camera_bev_channels: int = 16
    camera_height_range: tuple[float, float] = (-10.0, 10.0)
    text_len: int = 32
    text_vocab: int = 2048
    detection_classes: tuple[Category, ...] = NUSCENES_DETECTION_CLASSES
    seg_classes: tuple[str, ...] = ("drivable_area", "ped_crossing", "walkway", "stop_line", "carpark_area", "divider")
    #: POTR's semantic risk omega_c per ``seg_classes`` entry (the public code's weights where a
    #: class matches: drivable 0, crossing 0.5, walkway 1, divider 0.3; stop line and car park 0).
    seg_class_weights: tuple[float, ...] = (0.0, 0.5, 1.0, 0.0, 0.0, 0.3)
    #: POTR's off-road risk omega_off (1 - P(drivable_area)) (:mod:`cmmi_bench.models.refine`):
    #: leaving the road costs as much as the walkway, the highest map-class weight (the paper
    #: gives no weights; the public code has no such term).
    seg_offroad_weight: float = 1.0
    fusion: CameraLidarFusion = CameraLidarFusion.agot
    prompts: PromptInteraction = PromptInteraction.dcmt
    planner: Planner = Planner.dfm
    backbone: str = "tiny"
    #: Local folder of a Hugging Face backbone's weights (``save_pretrained`` format; read with
    #: ``local_files_only``); needed by every backbone but ``tiny``.
    backbone_path: str | None = None
    #: dtype the Hugging Face decoder's weights are loaded in: float32, bfloat16 or float16. Training
    #: keeps float32 master weights and runs reduced precision through ``train --precision``
    #: (autocast); a lower dtype here is for inference only (AdamW on bf16 weights loses updates).
    backbone_dtype: str = "float32"
    ot_epsilon: float = 0.05
    ot_iterations: int = 20
    flow_layers: int = 2
    steps: int = 5
    token_low: float = -100.0
    token_high: float = 100.0
    token_resolution: float = 0.1
    #: The CTMC sampler draws x1_hat from p_{1|t} sharpened to p**(1 / T) (the public CMMI
    #: solver's ``temperature``; 1: WAM-Flow's sampler and the paper). Each waypoint token is
    #: drawn independently, so T < 1 trades diversity for smoother plans.
    sample_temperature: float = 1.0
    refine: bool = True
    refine_prior: bool = True
    refine_drcm: bool = True
    refine_srcm: bool = True
    refine_smooth: bool = True
    #: POTR's tau~ when scoring the refined candidates: "given" (the public code: the final DFM
    #: state for all) or "candidate" (each its own; the paper does not say which). With its own
    #: prior the first denoising state, near noise, scores Gamma ~ risk alone and wins whenever
    #: the smoothness term is off: measured, w/o smooth then picked it in 80 of 80 samples and
    #: scored PDMS 0, where the paper reports 91.5.
    refine_score_prior: str = PriorSource.given.value
    refine_iterations: int = 50
    #: POTR's term weights: the prior's, and the smoothness term's second differences and
    #: curvature. The public code's are 1, 0.1 and 0.1 (the ``paper`` preset's); the paper gives
    #: none. ``tiny``'s were chosen on a validation world of its own seed (``convert synthetic
    #: --scenes 4 --seed 3003``, curated, 49 scenes; not the results' test world), on a checkpoint
    #: trained as ``cmmi-bench results`` trains: 0.3 / 5 / 1 scored 46.6 PDMS there against 38.0
    #: with the public weights, whose comfort (EC 27%) failed on the jitter of independently
    #: sampled waypoint tokens (96-100% with these).
    refine_prior_weight: float = 0.3
    refine_second_difference_weight: float = 5.0
    refine_curvature_weight: float = 1.0
    #: :class:`PriorCovariance` of POTR's prior: the DFM posterior's spread (``"posterior"``) or
    #: the public code's identity.
    refine_prior_covariance: str = PriorCovariance.posterior.value
    det_weight: float = 1.0
    seg_weight: float = 1.0
    #: Multiplies det_weight / seg_weight for the perception terms of the planning stage (the
    #: paper's auxiliary supervision while fine-tuning). 0: planning losses only (the public code's
    #: stage-2 objective) with the heads frozen; the encoders then drift away from the heads.
    planning_perception_weight: float = 1.0
    reg_weight: float = 0.1
    ot_weight: float = 0.01
    unf_weight: float = 0.01
    consist_weight: float = 0.1
    dfm_weight: float = 1.0
    match_weight: float = 1.0
    diversity_weight: float = 0.05
    consistency_weight: float = 0.1
    #: L_plan's diversity term: "mean" over pairs bounded below at -``diversity_cap`` (the public
    #: code's; default), or the paper's uncapped "sum" (``diversity_cap=None``), which is unbounded
    #: below: measured here, it drove L_plan to -136 within 80 steps while the DFM cross-entropy
    #: rose above that of a uniform posterior.
    diversity_reduction: str = "mean"
    diversity_cap: float | None = 1.0
    #: :class:`PlanLossForm`: ``"posterior"`` (:func:`cmmi_bench.models.dfm.posterior_planning_loss`)
    #: or the public code's ``"public"`` (:func:`cmmi_bench.models.dfm.planning_proxy_loss`).
    plan_loss: str = PlanLossForm.posterior.value
    lr: float = 1e-3
    weight_decay: float = 0.01
    batch_size: int = 8

    def __post_init__(self) -> None:
        object.__setattr__(self, "fusion", CameraLidarFusion(self.fusion))
        object.__setattr__(self, "prompts", PromptInteraction(self.prompts))
        object.__setattr__(self, "planner", Planner(self.planner))
        object.__setattr__(self, "detection_classes", tuple(Category(c) for c in self.detection_classes))
        object.__setattr__(self, "seg_classes", tuple(self.seg_classes))
        object.__setattr__(self, "seg_class_weights", tuple(float(w) for w in self.seg_class_weights))
        if len(self.seg_class_weights) != len(self.seg_classes):
            raise ValueError(f"{len(self.seg_class_weights)} seg_class_weights for {len(self.seg_classes)} seg_classes")
        if self.image_size % self.patch_size:
            raise ValueError(f"image_size {self.image_size} is not a multiple of patch_size {self.patch_size}")
        object.__setattr__(self, "camera_depth", tuple(float(v) for v in self.camera_depth))
        object.__setattr__(self, "camera_height_range", tuple(float(v) for v in self.camera_height_range))
        low, high, step = self.camera_depth
        if not (0 < low < high and step > 0):
            raise ValueError(
                f"camera_depth must be (min, max, step) with 0 < min < max and step > 0, got {self.camera_depth}"
            )
        if self.steps < 1:
            raise ValueError(f"steps must be >= 1, got {self.steps}")
        PlanLossForm(self.plan_loss)  # a clear error for an unknown form
        PriorCovariance(self.refine_prior_covariance)
        if not self.sample_temperature > 0:
            raise ValueError(f"sample_temperature must be > 0, got {self.sample_temperature}")
        if self.backbone_dtype not in ("float32", "bfloat16", "float16"):
            raise ValueError(f"backbone_dtype must be float32, bfloat16 or float16, got {self.backbone_dtype!r}")

    @property
    def visual_tokens(self) -> int:
        return (self.image_size // self.patch_size) ** 2

    @property
    def depth_bins(self) -> int:
        """Depth bins of the LSS camera lift: ``(max - min) / step``, rounded."""
        low, high, step = self.camera_depth
        return int(round((high - low) / step))

    @property
    def bev_tokens(self) -> int:
        return self.bev_pool**2

    @property
    def pillar_cells(self) -> int:
        """Cells per side of the LiDAR pillar grid."""
        return int(round(2 * self.bev_range / self.pillar_resolution))

    @property
    def feature_cells(self) -> int:
        """Cells per side of the BEV feature map (the detection heatmap)."""
        return self.pillar_cells // self.bev_stride

    @property
    def seg_cells(self) -> int:
        """Cells per side of the BEV segmentation raster."""
        return int(round(2 * self.bev_range / self.bev_resolution))

    def to_json(self) -> dict[str, Any]:
        """A JSON-able dict (enums as values) that :meth:`from_json` reads back."""
        out = asdict(self)
        for key, value in out.items():
            if isinstance(value, Enum):
                out[key] = value.value
        out["detection_classes"] = [c.value for c in self.detection_classes]
        out["seg_classes"] = list(self.seg_classes)
        plain: dict[str, Any] = json.loads(json.dumps(out))
        return plain

    @classmethod
    def from_json(cls, obj: dict[str, Any]) -> ModelConfig:
        known = {f.name for f in fields(cls)}
        values: dict[str, Any] = {k: (tuple(v) if isinstance(v, list) else v) for k, v in obj.items() if k in known}
        return cls(**values)


def preset(name: str) -> ModelConfig:
    """The named preset: ``tiny`` (trains on 2 CPU cores) or ``paper`` (the paper's sizes).

    ``paper``: 384x384 images in 16-px patches (576 visual tokens), a 14x14 pooled BEV grid
    (196 tokens) over +-54 m (180x180 feature map at 0.6 m, as the CMMI code's BEV), K = 5,
    20,001 waypoint tokens (0.01 m), the Janus-1.5B backbone (its weights from a local folder:
    ``backbone_path``, ``--backbone-path``; float32 master weights, ``train --precision bf16``
    for the paper's mixed precision); the ``bevfusion`` lift with
    BEVFusion's depth bins (1-60 m every 0.5 m: 118) and 80 camera-BEV channels.
    """
    if name == "tiny":
        return ModelConfig()
    if name == "paper":
        return ModelConfig(
            name="paper",
            dim=256,
            heads=8,
            layers=6,
            image_size=384,
            patch_size=16,
            max_points=60000,
            pillar_resolution=0.3,
            bev_range=54.0,
            bev_resolution=0.6,
            bev_stride=2,
            bev_channels=128,
            bev_pool=14,
            camera_depth=(1.0, 60.0, 0.5),
            camera_bev_channels=80,
            text_len=128,
            text_vocab=32768,
            flow_layers=4,
            backbone="janus-1.5b",
            token_resolution=0.01,
            lr=1e-4,
            batch_size=4,
            refine_prior_weight=1.0,
            refine_second_difference_weight=0.1,
            refine_curvature_weight=0.1,
        )
    raise ValueError(f"unknown preset {name!r} (tiny, paper)")


PRESETS = ("tiny", "paper")


def with_overrides(config: ModelConfig, **changes: Any) -> ModelConfig:
    """``config`` with ``changes`` (ignoring ``None`` values, which mean "not given")."""
    return replace(config, **{k: v for k, v in changes.items() if v is not None})
