"""Distribution-Consistent Modality Transfer (DCMT): a shared flow to N(0, I), then text AGOT.

Paper, Sec. IV-B and Alg. 1 (steps 5-8). Inputs are the camera and BEV tokens after the
two-way AGOT (``V~``, ``B~``) and the navigation text tokens ``T``:

1. one shared invertible normalizing flow ``F`` maps every token of the three modalities to a
   latent ``z = F(x)`` meant to follow ``N(0, I)``;
2. ``L_unf`` is the negative log-likelihood of the latents under ``N(0, I)`` with the flow's
   log-determinant (change of variables), per modality the mean over its (valid) tokens, summed
   over the three modalities (the paper writes sums over tokens; the mean keeps the loss weight
   independent of the token counts). The paper: "this unified normalizing flow is optimized by
   maximizing the ... log-likelihood", so L_unf trains the flow and reads the tokens
   **detached**: a density of tokens that the encoders may move has no lower bound (shrinking
   every token towards a point makes its density as large as one likes, and did: the NLL went
   from 46 to -247 in a small experiment). With the log-scales of every layer soft-clamped to
   ``|log s| < 3`` (ActNorm's too), ``log|det J| <= layers * 3 * (D + ceil(D / 2))`` and
   ``L_unf >= M * (D / 2 * log(2 pi) - layers * 3 * (D + ceil(D / 2)))`` for M modalities
   (:meth:`TokenFlow.nll_lower_bound`), whatever the tokens;
3. ``L_consist = D(P_t, P_c) + D(P_t, P_b) + D(P_b, P_c)``, ``D`` the Sinkhorn distance
   ``<P*, C>`` of :func:`cmmi_bench.models.sinkhorn.sinkhorn_distance` between the latent token
   sets (squared Euclidean cost divided by ``D``, uniform marginals over valid tokens). The
   paper's ``D_e`` adds ``-sum P log P`` with a sign opposite to its Eq. 2; the transport cost of
   the entropic plan is the usual Sinkhorn distance (Cuturi 2013) and is what is used here;
4. AGOT between the latent visual and latent text tokens and between the latent BEV and latent
   text tokens gives the plans ``P_VT``, ``P_BT``; the data-space tokens are fused with them:
   ``V^ = V~ (+) P_VT T`` and ``B^ = B~ (+) P_BT T`` (one-way: text is not updated). Padded text
   tokens (``text_mask`` False) get zero mass everywhere and cannot change any output.

Without a camera (``with_visual=False``, the ``lidar-only`` ablation) the same steps run on the
two modalities left: the shared flow over the BEV and text tokens, ``L_unf`` summed over both,
``L_consist = D(P_t, P_b)``, and the BEV-text AGOT; no visual-text AGOT is built.

Why our own coupling flow rather than zuko: it adds no dependency to the toolkit; an affine
coupling flow has an exact log-determinant that costs one sum (no trace estimator, no Jacobian);
and it applies token-wise over any leading shape ``(..., D)``, which is how DCMT uses it on
token sets of different lengths with one shared set of weights, without reshaping into a
library's sample/event layout.
"""

from __future__ import annotations

import math
from collections.abc import Collection
from dataclasses import dataclass
from typing import Any, TypedDict, cast

import torch
from torch import Tensor, nn

from cmmi_bench.models.agot import AffinityGuidedOT, AGOTOutput
from cmmi_bench.models.sinkhorn import sinkhorn_distance

_LOG_SCALE_LIMIT = 3.0  # |log s| of a coupling stays below this (soft clamp), for stability

#: The loss terms :meth:`ModalityTransfer.forward` can compute (the names of
#: :data:`cmmi_bench.models.cmmi.LOSS_WEIGHTS`): L_unf, L_consist, L_ot and L_reg.
DCMT_LOSSES = ("unf", "consist", "ot", "reg")


class _SinkhornOptions(TypedDict):
    """The options of :func:`sinkhorn_distance` that every ``L_consist`` pair shares."""

    epsilon: float
    iterations: int


def _soft_clamp(log_scale: Tensor) -> Tensor:
    """``3 tanh(s / 3)``: the identity near 0, bounded by :data:`_LOG_SCALE_LIMIT` (so is every log-det)."""
    return _LOG_SCALE_LIMIT * torch.tanh(log_scale / _LOG_SCALE_LIMIT)


class _ActNorm(nn.Module):
    """Per-feature affine map ``y = x * exp(c(log_scale)) + shift``, initialised to the identity;
    ``c`` the soft clamp to ``|.| < 3`` (:func:`_soft_clamp`: an unclamped scale makes L_unf unbounded below).

    ActNorm-style, without Glow's data-dependent initialisation (so the module is a pure
    function of its parameters and the first batch does not change it).
    """

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.log_scale = nn.Parameter(torch.zeros(dim))
        self.shift = nn.Parameter(torch.zeros(dim))

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        log_scale = _soft_clamp(self.log_scale)
        return x * torch.exp(log_scale) + self.shift, log_scale.sum().expand(x.shape[:-1])

    def inverse(self, y: Tensor) -> Tensor:
        return (y - self.shift) * torch.exp(-_soft_clamp(self.log_scale))


class _AffineCoupling(nn.Module):
    """``y1 = x1``, ``y2 = x2 * exp(s(x1)) + t(x1)`` on a fixed split, then a fixed reversal.

    The conditioner's last layer starts at zero, so the coupling starts as the identity; the
    reversal of the feature order afterwards (a fixed permutation, |det| = 1) makes the next
    coupling transform the other half.
    """

    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.split = dim // 2
        out = dim - self.split
        self.conditioner = nn.Sequential(
            nn.Linear(self.split, hidden), nn.GELU(), nn.Linear(hidden, hidden), nn.GELU(), nn.Linear(hidden, 2 * out)
        )
        last = self.conditioner[-1]
        assert isinstance(last, nn.Linear)
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)

    def _scale_shift(self, x1: Tensor) -> tuple[Tensor, Tensor]:
        raw_log_scale, shift = self.conditioner(x1).chunk(2, dim=-1)
        return _soft_clamp(raw_log_scale), shift

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        x1, x2 = x[..., : self.split], x[..., self.split :]
        log_scale, shift = self._scale_shift(x1)
        y = torch.cat([x1, x2 * torch.exp(log_scale) + shift], dim=-1)
        return y.flip(-1), log_scale.sum(-1)

    def inverse(self, y: Tensor) -> Tensor:
        y = y.flip(-1)
        y1, y2 = y[..., : self.split], y[..., self.split :]
        log_scale, shift = self._scale_shift(y1)
        return torch.cat([y1, (y2 - shift) * torch.exp(-log_scale)], dim=-1)


def gaussian_nll(z: Tensor, logdet: Tensor, mask: Tensor | None = None) -> Tensor:
    """Mean negative log-likelihood per token, ``-log N(z; 0, I) - log|det J|``.

    Parameters
    ----------
    z
        ``(..., D)`` latents.
    logdet
        ``(...)`` log-determinants of the flow Jacobian at each token.
    mask
        ``(...)`` bool, True for tokens that count (None: all).

    Examples
    --------
    >>> round(float(gaussian_nll(torch.zeros(3, 2), torch.zeros(3))), 4)  # log(2 pi)
    1.8379
    """
    per_token = 0.5 * z.square().sum(-1) + 0.5 * z.shape[-1] * math.log(2.0 * math.pi) - logdet
    if mask is None:
        return per_token.mean()
    per_token = torch.where(mask, per_token, torch.zeros_like(per_token))
    return per_token.sum() / mask.sum().clamp_min(1)


def _sum(terms: list[Tensor]) -> Tensor:
    """Left-to-right sum of a non-empty list of tensors (no ``0 +`` start, so dtypes and devices are the terms')."""
    return sum(terms[1:], terms[0])


class TokenFlow(nn.Module):
    """An invertible normalizing flow applied token-wise: ``(..., D) -> (..., D)``.

    ``layers`` blocks of ActNorm -> affine coupling -> feature reversal (module docstring says
    why our own). Starts as the identity map.

    Parameters
    ----------
    dim
        Token width ``D`` (>= 2).
    layers
        Number of ActNorm + coupling blocks.
    hidden
        Width of the coupling conditioners (default ``2 * dim``).

    Examples
    --------
    >>> flow = TokenFlow(4)
    >>> x = torch.randn(2, 3, 4)
    >>> z, logdet = flow(x)
    >>> bool(torch.allclose(flow.inverse(z), x)), logdet.shape
    (True, torch.Size([2, 3]))
    """

    def __init__(self, dim: int, *, layers: int = 4, hidden: int | None = None) -> None:
        super().__init__()
        if dim < 2:
            raise ValueError(f"TokenFlow needs a token width >= 2 to split for coupling, got {dim}")
        hidden = hidden or 2 * dim
        self.blocks = nn.ModuleList(nn.ModuleList([_ActNorm(dim), _AffineCoupling(dim, hidden)]) for _ in range(layers))

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """``x`` ``(..., D)`` to latents ``z`` ``(..., D)`` and ``log|det dz/dx|`` ``(...)``."""
        logdet = torch.zeros(x.shape[:-1], dtype=x.dtype, device=x.device)
        # nn.ModuleList is not generic: torch types its items as plain Modules, hence the casts below
        for block in self.blocks:
            for layer in cast(nn.ModuleList, block):
                x, step = layer(x)
                logdet = logdet + step
        return x, logdet

    def inverse(self, z: Tensor) -> Tensor:
        """Latents ``z`` ``(..., D)`` back to tokens ``x`` ``(..., D)``."""
        for block in reversed(self.blocks):
            for layer in reversed(cast(nn.ModuleList, block)):
                z = cast("_ActNorm | _AffineCoupling", layer).inverse(z)
        return z

    def nll(self, x: Tensor, mask: Tensor | None = None) -> Tensor:
        """Scalar mean NLL per (valid) token of ``x`` ``(..., D)`` under the flow (:func:`gaussian_nll`)."""
        z, logdet = self(x)
        return gaussian_nll(z, logdet, mask)

    def nll_lower_bound(self) -> float:
        """The least NLL per token any input can have: ``D / 2 log(2 pi) - max log|det J|``, with
        every ActNorm (D) and coupling (``D - floor(D / 2)``) log-scale below 3 in magnitude."""
        first_norm = cast(_ActNorm, cast(nn.ModuleList, self.blocks[0])[0])
        dim = first_norm.shift.shape[0]
        max_logdet = len(self.blocks) * _LOG_SCALE_LIMIT * (dim + dim - dim // 2)
        return 0.5 * dim * math.log(2.0 * math.pi) - max_logdet


@dataclass(frozen=True)
class DCMTOutput:
    """The output of :class:`ModalityTransfer`.

    Attributes
    ----------
    visual
        ``(B, N, D)`` ``V^ = V~ (+) P_VT T`` (``None`` without a camera).
    bev
        ``(B, M, D)`` ``B^ = B~ (+) P_BT T``.
    unf_loss
        Scalar ``L_unf`` (``None`` when not asked for).
    consist_loss
        Scalar ``L_consist`` (``None`` when not asked for).
    ot_loss
        Scalar ``transport_loss + reg_loss`` (of those computed; ``None`` if neither):
        ``L_ot`` and ``L_reg`` of the two latent AGOT stages.
    transport_loss
        Scalar, the ``L_ot`` part of ``ot_loss`` (``None`` when not asked for: ``no-ot-loss``).
    reg_loss
        Scalar, the ``L_reg`` part of ``ot_loss`` (``None`` when not asked for: ``no-reg``).
    visual_text, bev_text
        The two latent AGOT outputs (plans ``P_VT`` (B, N, L), ``P_BT`` (B, M, L), costs, ...);
        ``visual_text`` is ``None`` without a camera.
    """

    visual: Tensor | None
    bev: Tensor
    unf_loss: Tensor | None
    consist_loss: Tensor | None
    ot_loss: Tensor | None
    transport_loss: Tensor | None
    reg_loss: Tensor | None
    visual_text: AGOTOutput | None
    bev_text: AGOTOutput


class ModalityTransfer(nn.Module):
    """DCMT: shared flow, ``L_unf``, ``L_consist`` and latent text AGOT (module docstring).

    Parameters
    ----------
    dim
        Token width ``D`` of all the modalities.
    with_visual
        Whether there are camera tokens (False: BEV and text only; no visual-text AGOT).
    flow_layers, flow_hidden
        Depth and conditioner width of the shared :class:`TokenFlow`.
    epsilon, iterations
        Sinkhorn regularisation and fixed iteration count, for the text AGOT stages and the
        ``L_consist`` distances.
    heads
        Cross-attention heads of the text AGOT stages.
    **agot_options
        Further :class:`~cmmi_bench.models.agot.AffinityGuidedOT` options (``cost_map``,
        ``kernel``, ``fusion``, ``normalize_alignment``, ``tol``, ...).

    Examples
    --------
    >>> dcmt = ModalityTransfer(8, heads=2, flow_layers=2)
    >>> out = dcmt(torch.randn(2, 6, 8), torch.randn(2, 4, 8), torch.randn(2, 3, 8),
    ...            torch.tensor([[True, True, False], [True, True, True]]))
    >>> out.visual.shape, out.bev.shape
    (torch.Size([2, 6, 8]), torch.Size([2, 4, 8]))
    >>> lidar_only = ModalityTransfer(8, with_visual=False, heads=2, flow_layers=2)
    >>> out = lidar_only(None, torch.randn(2, 4, 8), torch.randn(2, 3, 8))
    >>> out.visual is None, out.bev.shape, out.consist_loss.shape
    (True, torch.Size([2, 4, 8]), torch.Size([]))
    """

    def __init__(
        self,
        dim: int,
        *,
        with_visual: bool = True,
        flow_layers: int = 4,
        epsilon: float = 0.05,
        iterations: int = 20,
        heads: int = 4,
        flow_hidden: int | None = None,
        **agot_options: object,
    ) -> None:
        super().__init__()
        self.epsilon = epsilon
        self.iterations = iterations
        self.flow = TokenFlow(dim, layers=flow_layers, hidden=flow_hidden)
        options: dict[str, Any] = dict(
            heads=heads, epsilon=epsilon, iterations=iterations, fuse_key=False, **agot_options
        )
        self.visual_text = AffinityGuidedOT(dim, **options) if with_visual else None
        self.bev_text = AffinityGuidedOT(dim, **options)

    def forward(
        self,
        visual: Tensor | None,
        bev: Tensor,
        text: Tensor,
        text_mask: Tensor | None = None,
        *,
        losses: Collection[str] = DCMT_LOSSES,
    ) -> DCMTOutput:
        """Transfer the text semantics into the visual and BEV tokens.

        Parameters
        ----------
        visual
            ``(B, N, D)`` visual tokens ``V~`` (after the two-way AGOT); ``None`` exactly when
            the module was built ``with_visual=False``.
        bev
            ``(B, M, D)`` BEV tokens ``B~``.
        text
            ``(B, L, D)`` navigation-prompt tokens ``T``.
        text_mask
            ``(B, L)`` bool, True for real text tokens (None: all real).
        losses
            Which of :data:`DCMT_LOSSES` to compute; the others are not computed at all and come
            back as ``None`` (a loss with weight 0: the ``no-unf`` / ``no-consist`` / ``no-ot-loss``
            / ``no-reg`` ablations). The fused tokens do not depend on this choice.
        """
        wanted = frozenset(losses)
        if not wanted <= set(DCMT_LOSSES):
            raise ValueError(f"unknown DCMT losses {sorted(wanted - set(DCMT_LOSSES))} ({', '.join(DCMT_LOSSES)})")
        if (visual is None) != (self.visual_text is None):
            built = "with" if self.visual_text is not None else "without"
            raise ValueError(
                f"this DCMT was built {built} visual tokens, got visual={'None' if visual is None else 'tokens'}"
            )
        if text_mask is not None:
            text = torch.where(text_mask[:, :, None], text, torch.zeros_like(text))
        z_visual = self.flow(visual)[0] if visual is not None else None
        z_bev, z_text = self.flow(bev)[0], self.flow(text)[0]
        unf = consist = transport = reg = None
        if "unf" in wanted:  # the flow's likelihood of the tokens as they are (detached: module docstring)
            nll = [self.flow.nll(bev.detach()), self.flow.nll(text.detach(), text_mask)]
            if visual is not None:
                nll.insert(0, self.flow.nll(visual.detach()))
            unf = _sum(nll)
        if "consist" in wanted:
            distance: _SinkhornOptions = dict(epsilon=self.epsilon, iterations=self.iterations)
            pairs = [sinkhorn_distance(z_text, z_bev, x_mask=text_mask, **distance)]
            if z_visual is not None:
                text_visual = sinkhorn_distance(z_text, z_visual, x_mask=text_mask, **distance)
                pairs = [text_visual, *pairs, sinkhorn_distance(z_bev, z_visual, **distance)]
            consist = _sum(pairs).mean()
        stages: list[tuple[AffinityGuidedOT, AGOTOutput]] = []
        visual_text = None
        if z_visual is not None:
            assert self.visual_text is not None  # visual tokens come exactly when built with_visual (checked above)
            visual_text = self.visual_text(z_visual, z_text, key_mask=text_mask, query_values=visual, key_values=text)
            stages.append((self.visual_text, visual_text))
        bev_text = self.bev_text(z_bev, z_text, key_mask=text_mask, query_values=bev, key_values=text)
        stages.append((self.bev_text, bev_text))
        if "ot" in wanted:
            transport = _sum([module.transport_loss(out) for module, out in stages])
        if "reg" in wanted:
            reg = _sum([module.regularization_loss() for module, _ in stages])
        parts = [t for t in (transport, reg) if t is not None]
        return DCMTOutput(
            visual=visual_text.query if visual_text is not None else None,
            bev=bev_text.query,
            unf_loss=unf,
            consist_loss=consist,
            ot_loss=_sum(parts) if parts else None,
            transport_loss=transport,
            reg_loss=reg,
            visual_text=visual_text,
            bev_text=bev_text,
        )
