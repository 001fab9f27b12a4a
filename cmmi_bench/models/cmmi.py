"""The CMMI model: encoders -> AGOT(V, B) -> DCMT(V~, B~, T) -> perception heads -> DFM planner -> POTR.

One class, :class:`CMMIModel`, whose :class:`~cmmi_bench.models.config.ModelConfig` decides
which parts exist; the ablations and the ``dfm`` / ``ego-mlp`` baselines are configurations
of it (:mod:`cmmi_bench.models.registry`). A part that a configuration switches off is not
built, so it cannot be called.

Data flow (B batch, D = config.dim, all tokens batch-first)::

    image (B,3,S,S) --CameraEncoder--> image feature map (B,D,S/p,S/p), V (B,Nv,D)   (one pass)
    points (B,P,4) --LidarEncoder----> BEV map (B,C,F,F), B (B,Nb,D)
    AGOT(V, B)                      -> V~ = V (+) P* B,  B~ = B (+) P*^T V        (fusion = agot)
    ConvFuser(BEV map, up(pool(LSS(image map, K, T_cam->ego))))
                                    -> fused BEV map, B~ its pooled tokens        (fusion = bevfusion)
    DCMT(V~, B~, T)                 -> V^ = V~ (+) P_VT T, B^ = B~ (+) P_BT T     (prompts = dcmt;
                                       without a camera: DCMT(B~, T) -> B^)
    BEV map + lift(B^)              -> fused BEV map -> detection and segmentation heads
    [V^, B^, T, E]                  -> DFM planner -> K candidates (B,K,8,2)
    POTR(candidates, seg, boxes)    -> refined candidates, scores exp(-Gamma), best
                                       (prior covariance: the DFM posterior's spread per waypoint)

Camera resolution of the ``bevfusion`` ablation: under AGOT, camera information reaches the
heads only through B^, a ``bev_pool x bev_pool`` token grid (14 x 14 in the paper preset) lifted
and bilinearly resized onto the F x F BEV map. BEVFusion's camera BEV map (LSS) is F x F; fused
at that resolution it would give the ``bevfusion`` row camera detail that CMMI's own path
cannot carry, and the abl-manner comparison would favour it for that reason alone. So the
camera BEV map is average-pooled to the same ``bev_pool x bev_pool`` grid (as the LiDAR tokens
are pooled) and resized back with the same bilinear map as B^'s lift before the ConvFuser: in
both rows the LiDAR BEV map is full resolution and the camera enters at the token grid's.

Frames: the BEV map, boxes, segmentation and trajectories are in the sample's ego frame (rear
axle, x forward, y left, metres).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, cast

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from cmmi_bench.models.baselines import EgoMLP, constant_velocity
from cmmi_bench.models.config import CameraLidarFusion, ModelConfig, Planner, PriorCovariance, PromptInteraction
from cmmi_bench.models.data import bev_grid
from cmmi_bench.models.encoders import CameraEncoder, EgoEncoder, LidarEncoder, TextEncoder
from cmmi_bench.models.heads import (
    DecodedBoxes,
    DetectionHead,
    SegmentationHead,
    box_regression_loss,
    decode_boxes,
    focal_heatmap_loss,
    segmentation_loss,
    velocity_loss,
)
from cmmi_bench.models.planner import DFMPlanner, headings_from_waypoints

#: Loss names and the config field holding each one's weight, or the fields whose product is
#: the weight (a weight of 0 removes the term). ``aux_*``: the perception terms of the planning
#: stage (the paper's auxiliary supervision while fine-tuning; ``planning_perception_weight``).
LOSS_WEIGHTS: dict[str, str | tuple[str, ...]] = {
    "det": "det_weight",
    "seg": "seg_weight",
    "aux_det": ("det_weight", "planning_perception_weight"),
    "aux_seg": ("seg_weight", "planning_perception_weight"),
    "reg": "reg_weight",
    "ot": "ot_weight",
    "unf": "unf_weight",
    "consist": "consist_weight",
    "dfm": "dfm_weight",
    "plan": "match_weight",
    "ego_mlp": "match_weight",
}


#: The two training stages: perception pretraining, then planning fine-tuning.
PERCEPTION, PLANNING = "perception", "planning"


@dataclass(frozen=True)
class Encoded:
    """The fused tokens and maps of a batch (``None`` where a configuration has no such part).

    ``visual`` (B, Nv, D) V^, ``bev`` (B, Nb, D) B^, ``text`` (B, L, D), ``text_mask`` (B, L),
    ``ego`` (B, 3, D), ``bev_map`` (B, C, F, F) fused BEV feature map, ``losses`` the
    interaction losses computed (name -> scalar).
    """

    visual: Tensor | None
    bev: Tensor | None
    text: Tensor
    text_mask: Tensor
    ego: Tensor
    bev_map: Tensor | None
    losses: dict[str, Tensor]


@dataclass(frozen=True)
class ModelOutput:
    """Inference output of a batch.

    ``trajectory`` (B, 8, 3) x, y, heading; ``candidates`` (B, K, 8, 3) (refined when POTR
    runs); ``scores`` (B, K) (higher is better); ``seg_probs`` (B, C, H, W) sigmoid
    probabilities or None; ``boxes`` decoded detections or None; ``raw_candidates`` (B, K, 8, 2)
    the planner's candidates before refinement.
    """

    trajectory: Tensor
    candidates: Tensor
    scores: Tensor
    seg_probs: Tensor | None
    boxes: DecodedBoxes | None
    raw_candidates: Tensor


def _onto_feature_map(grid: Tensor, fmap: Tensor) -> Tensor:
    """(B, C, g, g) token-grid features bilinearly resized onto the (B, C', F, F) BEV map's F x F cells."""
    return F.interpolate(grid, size=fmap.shape[-2:], mode="bilinear", align_corners=False)


class CMMIModel(nn.Module):
    """CMMI and every variant of it (see the module docstring)."""

    # built with the LiDAR encoder (None without LiDAR)
    lift: nn.Conv2d | None
    detection: DetectionHead | None
    segmentation: SegmentationHead | None

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        d = config.dim
        self.camera = CameraEncoder(config) if config.use_camera else None
        self.lidar = LidarEncoder(config) if config.use_lidar else None
        self.text = TextEncoder(config)
        self.ego = EgoEncoder(config)
        self.agot = self.camera_bev = self.fuser = self.dcmt = self.prompt_visual = self.prompt_bev = None
        if config.fusion is not CameraLidarFusion.none and not (config.use_camera and config.use_lidar):
            raise ValueError(f"fusion {config.fusion.value!r} needs both camera and LiDAR")
        if config.fusion is CameraLidarFusion.agot:
            from cmmi_bench.models.agot import AffinityGuidedOT

            self.agot = AffinityGuidedOT(
                d, heads=config.heads, epsilon=config.ot_epsilon, iterations=config.ot_iterations
            )
        elif config.fusion is CameraLidarFusion.bevfusion:
            from cmmi_bench.models.camera_lift import LiftSplat

            # BEVFusion: LSS camera-to-BEV, then its ConvFuser (concatenate, 3x3 conv-BN-ReLU)
            self.camera_bev = LiftSplat(config, d)
            c = config.bev_channels
            self.fuser = nn.Sequential(
                nn.Conv2d(c + config.camera_bev_channels, c, 3, padding=1, bias=False),
                nn.BatchNorm2d(c),
                nn.ReLU(inplace=True),
            )
        if config.prompts is PromptInteraction.dcmt:
            if not config.use_lidar:
                raise ValueError(
                    "DCMT transfers the BEV tokens (and camera tokens if any) with the text: it needs LiDAR"
                )
            from cmmi_bench.models.dcmt import ModalityTransfer

            self.dcmt = ModalityTransfer(
                d,
                with_visual=config.use_camera,
                flow_layers=config.flow_layers,
                epsilon=config.ot_epsilon,
                iterations=config.ot_iterations,
            )
        elif config.prompts is PromptInteraction.direct:
            from cmmi_bench.models.agot import AffinityGuidedOT

            if config.use_camera:
                self.prompt_visual = AffinityGuidedOT(
                    d, heads=config.heads, epsilon=config.ot_epsilon, iterations=config.ot_iterations, fuse_key=False
                )
            if config.use_lidar:
                self.prompt_bev = AffinityGuidedOT(
                    d, heads=config.heads, epsilon=config.ot_epsilon, iterations=config.ot_iterations, fuse_key=False
                )
        if config.use_lidar:
            self.lift = nn.Conv2d(d, config.bev_channels, 1)
            self.detection = DetectionHead(config)
            self.segmentation = SegmentationHead(config)
        else:
            self.lift = self.detection = self.segmentation = None
        self.planner = DFMPlanner(config) if config.planner is Planner.dfm else None
        self.ego_mlp = EgoMLP(config) if config.planner is Planner.ego_mlp else None

    # ------------------------------------------------------------------ encoding
    def encode(self, batch: dict[str, Any]) -> Encoded:
        """Encoders and the multi-modality interaction (AGOT, DCMT) of a batch."""
        cfg = self.config
        losses: dict[str, Tensor] = {}
        text, text_mask = self.text(batch["text"]), batch["text_mask"]
        ego = self.ego(batch["ego"])
        image_map = visual = fmap = bev = None
        if self.camera is not None:
            image_map, visual = self.camera(batch["image"])
        if self.lidar is not None:
            fmap = self.lidar.feature_map(batch["points"], batch["point_mask"])
            if self.fuser is not None:  # BEVFusion fuses the BEV maps; B~ is then pooled from the fused map
                assert self.camera_bev is not None  # built with the fuser
                camera_bev = self.camera_bev(
                    image_map, batch["intrinsics"], batch["camera_to_ego"], batch["has_calibration"]
                )
                # at the resolution camera information has on CMMI's path to the heads (module docstring)
                camera_grid = F.adaptive_avg_pool2d(camera_bev, cfg.bev_pool)
                fmap = self.fuser(torch.cat([fmap, _onto_feature_map(camera_grid, fmap)], 1))
            bev = self.lidar.tokens(fmap)
        if self.agot is not None:
            out = self.agot(visual, bev)
            visual, bev = out.query, out.key
            self._add(losses, "reg", lambda: self.agot.regularization_loss())
            self._add(losses, "ot", lambda: self.agot.transport_loss(out))
        if self.dcmt is not None or self.prompt_visual is not None or self.prompt_bev is not None:
            visual, bev = self._prompt_interaction(visual, bev, text, text_mask, losses)
        if fmap is not None:
            assert bev is not None and self.lift is not None  # both come with the LiDAR feature map
            g = cfg.bev_pool
            grid = bev.transpose(1, 2).reshape(bev.shape[0], -1, g, g)
            fmap = fmap + _onto_feature_map(self.lift(grid), fmap)
        return Encoded(visual, bev, text, text_mask, ego, fmap, losses)

    def _prompt_interaction(
        self, visual: Tensor | None, bev: Tensor | None, text: Tensor, text_mask: Tensor, losses: dict[str, Tensor]
    ) -> tuple[Tensor | None, Tensor | None]:
        """The prompt interaction (DCMT, or AGOT on the untransformed tokens): V^, B^, and its losses
        added to ``losses``.

        A batch item without any prompt token (an empty ``Sample.prompt``) has an empty set to
        transport to: its tokens pass through unchanged and it adds nothing to the text losses,
        which are the means over the items that have text. Only those items are interacted, so
        no Sinkhorn marginal and no attention row is ever empty.
        """
        keep = text_mask.any(dim=1)
        if not bool(keep.any()):
            return visual, bev
        if not bool(keep.all()):
            sub_visual, sub_bev = self._prompt_interaction(
                None if visual is None else visual[keep],
                None if bev is None else bev[keep],
                text[keep],
                text_mask[keep],
                losses,
            )
            # the sub-batch's tokens are None exactly where these are
            return (
                None if visual is None else visual.index_put((keep,), cast(Tensor, sub_visual)),
                None if bev is None else bev.index_put((keep,), cast(Tensor, sub_bev)),
            )
        if self.dcmt is not None:
            from cmmi_bench.models.dcmt import DCMT_LOSSES

            out = self.dcmt(visual, bev, text, text_mask, losses=[n for n in DCMT_LOSSES if self.loss_weight(n) != 0])
            visual, bev = out.visual, out.bev
            self._add(losses, "unf", lambda: out.unf_loss)
            self._add(losses, "consist", lambda: out.consist_loss)
            self._add(losses, "ot", lambda: out.transport_loss)
            self._add(losses, "reg", lambda: out.reg_loss)
        else:
            for name, module in (("visual", self.prompt_visual), ("bev", self.prompt_bev)):
                if module is None:
                    continue
                tokens = visual if name == "visual" else bev
                out = module(tokens, text, key_mask=text_mask)
                if name == "visual":
                    visual = out.query
                else:
                    bev = out.query
                self._add(losses, "reg", lambda m=module: m.regularization_loss())
                self._add(losses, "ot", lambda m=module, o=out: m.transport_loss(o))
        return visual, bev

    def loss_weight(self, name: str) -> float:
        """The weight of loss term ``name`` under this configuration (:data:`LOSS_WEIGHTS`)."""
        spec = LOSS_WEIGHTS[name]
        weight = 1.0
        for field in (spec,) if isinstance(spec, str) else spec:
            weight *= getattr(self.config, field)
        return weight

    def _add(self, losses: dict[str, Tensor], name: str, term: Any) -> None:
        """Compute and accumulate a loss term only when its weight is non-zero."""
        if self.loss_weight(name) != 0:
            value = term()
            losses[name] = losses[name] + value if name in losses else value

    def context(self, enc: Encoded) -> tuple[Tensor, Tensor]:
        """The planner's context [V^, B^, T, E]: (B, N, D) tokens and (B, N) bool mask."""
        parts = [t for t in (enc.visual, enc.bev) if t is not None]
        masks = [torch.ones(t.shape[:2], dtype=torch.bool, device=t.device) for t in parts]
        parts += [enc.text, enc.ego]
        masks += [enc.text_mask, torch.ones(enc.ego.shape[:2], dtype=torch.bool, device=enc.ego.device)]
        return torch.cat(parts, 1), torch.cat(masks, 1)

    # ------------------------------------------------------------------ training
    def losses(self, batch: dict[str, Any], stage: str, generator: torch.Generator | None = None) -> dict[str, Tensor]:
        """Unweighted loss terms of ``stage`` (``perception`` or ``planning``) for a batch.

        Both stages include the interaction losses (L_reg, L_ot, L_unf, L_consist). Perception:
        detection (centre-heatmap focal + box L1) and segmentation (per-class BCE). Planning: the
        DFM cross-entropy and L_plan, plus the same perception terms as ``aux_det`` / ``aux_seg``
        weighted by ``planning_perception_weight`` (the paper fine-tunes "with auxiliary
        supervision ... cross-entropy loss for HD semantic maps and L1 loss for 3D bounding boxes";
        the centre heatmap is kept as well, since POTR's detection cost reads its peaks and its
        shared trunk would drift otherwise). ``planning_perception_weight=0`` leaves the planning
        losses only, the public code's stage-2 objective; that code also freezes its BEV encoder,
        whereas here the encoders keep training and drift away from the frozen heads.

        Only terms with a non-zero weight are computed; :meth:`total_loss` weighs them.
        """
        cfg = self.config
        if cfg.planner is Planner.ego_mlp:
            if stage != PLANNING:
                return {}
            assert self.ego_mlp is not None  # built for this planner
            return {"ego_mlp": self.ego_mlp.loss(batch["ego"], batch["target"][..., :2], batch["target_valid"])}
        if cfg.planner is Planner.constant_velocity:
            return {}
        enc = self.encode(batch)
        losses = dict(enc.losses)
        if stage == PERCEPTION and enc.bev_map is None:
            return {}
        if enc.bev_map is not None:
            assert self.segmentation is not None  # built with the LiDAR encoder that gives the map
            prefix = "" if stage == PERCEPTION else "aux_"
            self._add(losses, prefix + "det", lambda: self._detection_loss(enc.bev_map, batch))
            self._add(losses, prefix + "seg", lambda: segmentation_loss(self.segmentation(enc.bev_map), batch["seg"]))
        if stage == PERCEPTION:
            return losses
        context, mask = self.context(enc)
        assert self.planner is not None  # the DFM planner: the other planners returned above
        plan = self.planner.losses(context, mask, batch["target"][..., :2], batch["target_valid"], generator=generator)
        self._add(losses, "dfm", lambda: plan.dfm)
        self._add(losses, "plan", lambda: plan.plan)
        return losses

    def _detection_loss(self, bev_map: Tensor, batch: dict[str, Any]) -> Tensor:
        """Centre-heatmap focal loss + box-regression L1 of the detection head on ``bev_map``, plus
        the velocity L1 where the batch carries ``box_velocity`` (B, 2, F, F) m/s targets."""
        assert self.detection is not None  # built with the LiDAR encoder that gives the map
        det = self.detection(bev_map)
        loss = focal_heatmap_loss(det.heatmap, batch["heatmap"]) + box_regression_loss(
            det.regression, batch["box_regression"], batch["box_mask"]
        )
        if "box_velocity" in batch:
            assert det.velocity is not None
            loss = loss + velocity_loss(det.velocity, batch["box_velocity"], batch["box_mask"])
        return loss

    def total_loss(self, losses: dict[str, Tensor]) -> Tensor:
        """Sum of ``weight * term`` over the computed terms."""
        return sum((self.loss_weight(k) * v for k, v in losses.items()), torch.zeros(()))

    def trainable(self, stage: str) -> list[nn.Parameter]:
        """Parameters a stage optimises: perception = everything but the planner; planning =
        everything, or everything but the perception heads when ``planning_perception_weight``
        is 0 (no perception supervision in stage 2: the heads are kept as pretrained)."""
        frozen_heads = (self.detection, self.segmentation) if self.config.planning_perception_weight == 0 else ()
        heads = {id(p) for m in frozen_heads if m is not None for p in m.parameters()}
        planner = {id(p) for m in (self.planner, self.ego_mlp) if m is not None for p in m.parameters()}
        skip = planner if stage == PERCEPTION else heads
        return [p for p in self.parameters() if id(p) not in skip]

    # ------------------------------------------------------------------ inference
    @torch.no_grad()
    def predict(
        self, batch: dict[str, Any], steps: int | None = None, generator: torch.Generator | None = None
    ) -> ModelOutput:
        """Trajectory, candidates, scores, BEV segmentation and boxes of a batch (eval mode)."""
        cfg = self.config
        k = cfg.steps if steps is None else steps
        ego = batch["ego"]
        if cfg.planner is Planner.constant_velocity:
            traj = constant_velocity(ego)
            return ModelOutput(
                traj, traj[:, None], torch.ones(len(ego), 1, device=ego.device), None, None, traj[:, None, :, :2]
            )
        if cfg.planner is Planner.ego_mlp:
            assert self.ego_mlp is not None  # built for this planner
            xy = self.ego_mlp(ego)
            traj = torch.cat([xy, headings_from_waypoints(xy)[..., None]], -1)
            return ModelOutput(traj, traj[:, None], torch.ones(len(ego), 1, device=ego.device), None, None, xy[:, None])
        enc = self.encode(batch)
        seg_probs = boxes = None
        if enc.bev_map is not None:
            assert self.segmentation is not None and self.detection is not None  # built with the LiDAR encoder
            seg_probs = torch.sigmoid(self.segmentation(enc.bev_map))
            boxes = decode_boxes(self.detection(enc.bev_map), cfg)
        context, mask = self.context(enc)
        assert self.planner is not None  # the DFM planner: the other planners returned above
        samples = self.planner.sample_with_covariance(context, mask, k, generator=generator)
        raw = samples.candidates  # (B, K, 8, 2)
        if cfg.refine and seg_probs is not None:
            from cmmi_bench.models.refine import refine_candidates

            assert boxes is not None  # decoded with seg_probs
            # the Mahalanobis prior's Sigma_i: each candidate's posterior spread, and the final
            # state's for the common scoring prior (the final state itself)
            cov = (
                samples.covariance
                if PriorCovariance(cfg.refine_prior_covariance) is PriorCovariance.posterior
                else None
            )
            result = refine_candidates(
                raw,
                raw[:, -1],
                seg_probs,
                boxes.boxes,
                boxes.mask,
                bev_grid(cfg),
                self.refinement_config(),
                prior_covariance=cov,
                given_prior_covariance=None if cov is None else cov[:, -1],
            )
            refined, scores, best = result.refined, result.score, result.best
        else:  # no POTR: the last denoising state is the plan
            refined, best = raw, raw[:, -1]
            scores = torch.zeros(raw.shape[:2], device=raw.device)
            scores[:, -1] = 1.0
        candidates = torch.cat([refined, headings_from_waypoints(refined)[..., None]], -1)
        trajectory = torch.cat([best, headings_from_waypoints(best)[..., None]], -1)
        return ModelOutput(trajectory, candidates, scores, seg_probs, boxes, raw)

    def refinement_config(self) -> Any:
        """M2's :class:`~cmmi_bench.models.refine.RefinementConfig` from this model's switches."""
        from cmmi_bench.models.refine import model_refinement_config

        return model_refinement_config(self.config)
