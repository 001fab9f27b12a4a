"""Affinity-Guided Optimal Transport (AGOT): two-way token interaction by an entropic plan.

Paper, Sec. IV-A. Given query tokens ``V`` (B, N, D) (the camera tokens in the paper's example)
and key tokens ``B`` (B, M, D) (the LiDAR BEV tokens):

1. **Affinity.** ``S = MLP(CrossAttn(V, B))`` combined with the linear kernel
   ``kappa(v, b) = v^T W b``: each query token attends to the key tokens (multi-head cross
   attention, residual, then a two-layer GELU MLP), giving affinity features ``f_i``; the
   affinity is ``S_ij = f_i^T W b_j / sqrt(D)`` (keys layer-normalised; the ``sqrt(D)``
   keeps ``S`` of order 1 whatever the width, as in scaled dot-product attention). ``W`` is
   either a free ``(D, D)`` matrix (:attr:`KernelForm.FULL`, the default: the "adaptive
   weight" the paper regularises towards symmetric PSD) or ``U^T diag(lambda) U`` with free
   ``U`` and ``lambda`` (:attr:`KernelForm.SPECTRAL`, Theorem 1's form: symmetric by
   construction, so only the eigenvalue part of ``L_reg`` can be non-zero). Both start at
   ``W = I`` (the plain dot product, symmetric PSD).
2. **Cost.** ``C = phi(-S) >= 0`` with ``phi`` softplus (default; smooth, ``C -> 0`` for high
   affinity, ``C ~ -S`` for low) or exp (:class:`CostMap`).
3. **Plan.** ``P*`` by :func:`cmmi_bench.models.sinkhorn.sinkhorn_log` at ``epsilon`` with
   uniform marginals over the valid (unpadded) tokens, fixed-iteration mode by default.
4. **Two-way fusion.** ``V~ = V (+) P* B`` and ``B~ = B (+) P*^T V``. ``P* B`` is taken as the
   barycentric projection ``diag(1/mu) P* B`` (each row of the plan renormalised by its
   marginal, i.e. ``N P* B`` for uniform ``mu``), so the transported features keep the scale of
   the tokens they come from. ``(+)`` is unspecified in the paper; the default
   (:attr:`FusionMode.CONCAT`) concatenates and projects back to ``D`` with a learned linear
   layer initialised to the sum ``x + y``; :attr:`FusionMode.ADD` is the plain residual sum.

Losses: :func:`kernel_regularization` (``L_reg``) and :func:`transport_loss` (``L_ot``),
exactly the terms of the paper's equations (see each function for the reading taken).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import torch
from torch import Tensor, nn

from cmmi_bench.models.sinkhorn import plan_entropy, sinkhorn_log, squared_euclidean_cost, uniform_marginal


class CostMap(str, Enum):
    """``phi`` in ``C = phi(-S)``: both map any real affinity to a non-negative cost."""

    SOFTPLUS = "softplus"
    EXP = "exp"


class KernelForm(str, Enum):
    """How the linear-kernel weight ``W`` of ``kappa(v, b) = v^T W b`` is parametrised."""

    FULL = "full"  # a free (D, D) matrix; L_reg pushes it to symmetric PSD
    SPECTRAL = "spectral"  # U^T diag(lambda) U, symmetric by construction


class FusionMode(str, Enum):
    """The ``(+)`` of ``V (+) P* B``."""

    CONCAT = "concat"  # Linear([x; y]) back to D, initialised to x + y
    ADD = "add"  # x + y


@dataclass(frozen=True)
class AGOTOutput:
    """The output of :class:`AffinityGuidedOT`; padded tokens hold zeros everywhere.

    Attributes
    ----------
    query
        ``(B, N, D)`` fused query tokens ``V~ = V (+) P* B``.
    key
        ``(B, M, D)`` fused key tokens ``B~ = B (+) P*^T V`` (the key values unchanged when the
        module was built with ``fuse_key=False``).
    plan
        ``(B, N, M)`` entropic transport plan ``P*``.
    affinity
        ``(B, N, M)`` learnable affinity ``S``.
    cost
        ``(B, N, M)`` transport cost ``C = phi(-S) >= 0``.
    query_marginal, key_marginal
        ``(B, N)`` / ``(B, M)`` marginals ``mu``, ``nu`` the plan was solved for (uniform over the
        valid tokens).
    token_sq_distance
        ``(B, N, M)`` squared Euclidean distances ``|v_i - b_j|^2`` between the input tokens
        (divided by ``D`` if the module normalises the alignment term), for ``L_ot``.
    """

    query: Tensor
    key: Tensor
    plan: Tensor
    affinity: Tensor
    cost: Tensor
    query_marginal: Tensor
    key_marginal: Tensor
    token_sq_distance: Tensor


def kernel_regularization(weight: Tensor) -> Tensor:
    """Affinity kernel regularisation ``L_reg = |W^T - W| + sum_i |lambda_i - |lambda_i||``.

    ``|W^T - W|`` is the element-wise L1 norm of the antisymmetric defect. The ``lambda_i`` are
    the eigenvalues of the symmetric part ``(W + W^T) / 2`` (real, and it is the matrix of the
    quadratic form ``v^T W v``, so ``W`` acts as a PSD kernel iff they are all >= 0; for a
    symmetric ``W`` they are its own eigenvalues). ``|lambda - |lambda||`` is ``2 |lambda|`` for a
    negative eigenvalue and 0 otherwise; eigenvalues within round-off of zero
    (``|lambda| <= D * eps * max|lambda|``, the usual numerical-rank threshold) count as zero, so
    a symmetric PSD ``W`` gives exactly 0, singular ones included.

    Parameters
    ----------
    weight
        ``(D, D)`` kernel weight ``W``.

    Returns
    -------
    Tensor
        Scalar, >= 0, differentiable in ``weight``.

    Examples
    --------
    >>> float(kernel_regularization(torch.eye(3)))
    0.0
    >>> float(kernel_regularization(torch.diag(torch.tensor([1.0, -0.5]))))
    1.0
    """
    asymmetry = (weight.transpose(-1, -2) - weight).abs().sum()
    eigenvalues = torch.linalg.eigvalsh(0.5 * (weight + weight.transpose(-1, -2)))
    threshold = weight.shape[-1] * torch.finfo(weight.dtype).eps * eigenvalues.detach().abs().max()
    negative = eigenvalues < -threshold
    negative_part = torch.where(negative, (eigenvalues - eigenvalues.abs()).abs(), torch.zeros_like(eigenvalues))
    return asymmetry + negative_part.sum()


def transport_loss(plan: Tensor, query_marginal: Tensor, key_marginal: Tensor, token_sq_distance: Tensor) -> Tensor:
    """OT loss ``L_ot`` of the paper, averaged over the batch.

    ``L_ot = |P 1 - mu|^2 + |P^T 1 - nu|^2 + sum_ij P_ij |v_i - b_j|^2 - sum_ij P_ij log P_ij``:
    the marginal violations (not exactly 0 in the fixed-iteration mode), the transport-weighted
    alignment of the tokens, and the plan entropy term exactly as written in the paper (added
    with a plus sign, so minimising it sharpens the plan; 0 log 0 = 0 for padded entries).

    Parameters
    ----------
    plan
        ``(B, N, M)`` transport plan.
    query_marginal, key_marginal
        ``(B, N)`` / ``(B, M)`` target marginals ``mu``, ``nu``.
    token_sq_distance
        ``(B, N, M)`` squared distances ``|v_i - b_j|^2``.

    Examples
    --------
    >>> plan = torch.full((1, 2, 2), 0.25)
    >>> mu = torch.full((1, 2), 0.5)
    >>> float(transport_loss(plan, mu, mu, torch.zeros(1, 2, 2)))  # entropy log 4 only
    1.3862943649291992
    """
    row_violation = (plan.sum(dim=2) - query_marginal).square().sum(dim=1)
    col_violation = (plan.sum(dim=1) - key_marginal).square().sum(dim=1)
    alignment = (plan * token_sq_distance).sum(dim=(1, 2))
    entropy = plan_entropy(plan)
    return (row_violation + col_violation + alignment + entropy).mean()


def barycentric_projection(plan: Tensor, values: Tensor, marginal: Tensor) -> Tensor:
    """``(B, N, D)`` rows of ``plan @ values`` divided by their marginal (0 for zero-mass rows).

    ``plan`` is ``(B, N, M)``, ``values`` ``(B, M, D)``, ``marginal`` ``(B, N)``: row ``i`` becomes
    the plan-weighted mean of the ``values`` it sends mass to.

    Examples
    --------
    >>> plan = torch.tensor([[[0.5, 0.0], [0.0, 0.5]]])
    >>> barycentric_projection(plan, torch.tensor([[[1.0], [3.0]]]), torch.full((1, 2), 0.5))
    tensor([[[1.],
             [3.]]])
    """
    positive = marginal > 0
    safe = torch.where(positive, marginal, torch.ones_like(marginal))
    scale = torch.where(positive, 1.0 / safe, torch.zeros_like(marginal))
    return torch.bmm(plan, values) * scale[:, :, None]


class TokenFusion(nn.Module):
    """``x (+) y`` for ``(..., D)`` tokens: see :class:`FusionMode`."""

    def __init__(self, dim: int, mode: FusionMode = FusionMode.CONCAT) -> None:
        super().__init__()
        self.mode = FusionMode(mode)
        self.project: nn.Linear | None = None
        if self.mode is FusionMode.CONCAT:
            self.project = nn.Linear(2 * dim, dim)
            with torch.no_grad():
                eye = torch.eye(dim)
                self.project.weight.copy_(torch.cat([eye, eye], dim=1))
                self.project.bias.zero_()

    def forward(self, x: Tensor, y: Tensor) -> Tensor:
        if self.project is None:
            return x + y
        fused: Tensor = self.project(torch.cat([x, y], dim=-1))
        return fused


class CrossAttention(nn.Module):
    """Multi-head cross attention of ``(B, N, D)`` queries over ``(B, M, D)`` keys/values.

    Scaled dot-product attention with separate query/key/value/output projections, padded
    keys excluded by a boolean mask. (Written on ``scaled_dot_product_attention`` rather than
    ``nn.MultiheadAttention``, whose forward pulls in sympy at first use: seconds per process.)
    """

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"token width {dim} is not divisible by {heads} heads")
        self.heads = heads
        self.to_query = nn.Linear(dim, dim)
        self.to_key = nn.Linear(dim, dim)
        self.to_value = nn.Linear(dim, dim)
        self.to_out = nn.Linear(dim, dim)

    def _split(self, x: Tensor) -> Tensor:
        batch, length, dim = x.shape
        return x.reshape(batch, length, self.heads, dim // self.heads).transpose(1, 2)

    def forward(self, query: Tensor, key: Tensor, key_mask: Tensor | None = None) -> Tensor:
        """``(B, N, D)`` attended values; ``key_mask`` ``(B, M)`` True for real keys."""
        mask = None if key_mask is None else key_mask[:, None, None, :]
        q, k, v = self._split(self.to_query(query)), self._split(self.to_key(key)), self._split(self.to_value(key))
        attended = nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        out: Tensor = self.to_out(attended.transpose(1, 2).reshape(query.shape))
        return out


def _masked(tokens: Tensor, mask: Tensor | None) -> Tensor:
    """Zero the padded tokens, so nothing of their content can leak through any product."""
    return tokens if mask is None else torch.where(mask[:, :, None], tokens, torch.zeros_like(tokens))


class AffinityGuidedOT(nn.Module):
    """Affinity-Guided Optimal Transport between query and key token sets (module docstring).

    Parameters
    ----------
    dim
        Token width ``D`` (divisible by ``heads``).
    heads
        Heads of the cross attention in the affinity branch.
    epsilon
        Entropic regularisation of the Sinkhorn plan, in cost units.
    iterations
        Sinkhorn iterations (fixed-iteration mode) when ``tol`` is None.
    tol, max_iterations
        Tolerance mode of the Sinkhorn solver instead (``tol`` not None).
    hidden
        Hidden width of the affinity MLP (default ``2 * dim``).
    cost_map, kernel, fusion
        See :class:`CostMap`, :class:`KernelForm`, :class:`FusionMode`.
    fuse_key
        Also produce ``B~ = B (+) P*^T V`` (the two-way fusion); False returns the key values
        unchanged (the one-way text stage of DCMT only needs ``V^``).
    normalize_alignment
        Divide the alignment distances of ``L_ot`` by ``D`` (the paper does not).

    Examples
    --------
    >>> agot = AffinityGuidedOT(8, heads=2)
    >>> out = agot(torch.randn(2, 5, 8), torch.randn(2, 3, 8))
    >>> out.query.shape, out.key.shape, out.plan.shape
    (torch.Size([2, 5, 8]), torch.Size([2, 3, 8]), torch.Size([2, 5, 3]))
    """

    def __init__(
        self,
        dim: int,
        *,
        heads: int = 4,
        epsilon: float = 0.05,
        iterations: int = 20,
        tol: float | None = None,
        max_iterations: int = 1000,
        hidden: int | None = None,
        cost_map: CostMap = CostMap.SOFTPLUS,
        kernel: KernelForm = KernelForm.FULL,
        fusion: FusionMode = FusionMode.CONCAT,
        fuse_key: bool = True,
        normalize_alignment: bool = False,
    ) -> None:
        super().__init__()
        self.dim = dim
        self.epsilon = epsilon
        self.iterations = iterations
        self.tol = tol
        self.max_iterations = max_iterations
        self.cost_map = CostMap(cost_map)
        self.kernel = KernelForm(kernel)
        self.normalize_alignment = normalize_alignment
        hidden = hidden or 2 * dim
        self.query_norm = nn.LayerNorm(dim)
        self.key_norm = nn.LayerNorm(dim)
        self.cross_attention = CrossAttention(dim, heads)
        self.affinity_mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))
        if self.kernel is KernelForm.FULL:
            self.kernel_weight = nn.Parameter(torch.eye(dim))
        else:
            self.kernel_basis = nn.Parameter(torch.eye(dim))  # U
            self.kernel_spectrum = nn.Parameter(torch.ones(dim))  # diag(Lambda)
        self.query_fusion = TokenFusion(dim, fusion)
        self.key_fusion = TokenFusion(dim, fusion) if fuse_key else None

    def kernel_matrix(self) -> Tensor:
        """The ``(D, D)`` kernel weight ``W`` (``U^T diag(lambda) U`` in the spectral form).

        The spectral product is symmetrised, ``(W + W^T) / 2``, which changes it only by
        round-off but makes it bitwise symmetric (so its ``|W^T - W|`` is exactly 0).
        """
        if self.kernel is KernelForm.FULL:
            return self.kernel_weight
        weight = self.kernel_basis.T @ (self.kernel_spectrum[:, None] * self.kernel_basis)
        return 0.5 * (weight + weight.T)

    def affinity(self, query: Tensor, key: Tensor, key_mask: Tensor | None = None) -> Tensor:
        """``(B, N, M)`` affinity ``S_ij = MLP(CrossAttn(V, B))_i^T W LN(b_j) / sqrt(D)``."""
        q: Tensor = self.query_norm(query)
        k: Tensor = self.key_norm(key)
        features: Tensor = self.affinity_mlp(q + self.cross_attention(q, k, key_mask))
        return features @ self.kernel_matrix() @ k.transpose(1, 2) / math.sqrt(self.dim)

    def forward(
        self,
        query: Tensor,
        key: Tensor,
        query_mask: Tensor | None = None,
        key_mask: Tensor | None = None,
        *,
        query_values: Tensor | None = None,
        key_values: Tensor | None = None,
    ) -> AGOTOutput:
        """Affinity, cost, plan and the two-way fusion.

        Parameters
        ----------
        query, key
            ``(B, N, D)`` / ``(B, M, D)`` tokens the affinity and plan are computed from.
        query_mask, key_mask
            ``(B, N)`` / ``(B, M)`` bool, True for real tokens (None: all real). Padded tokens
            get zero mass and cannot influence any output.
        query_values, key_values
            Tokens fused by the plan, if not ``query`` / ``key`` themselves (DCMT computes the
            plan on flow latents and fuses the data-space tokens).
        """
        query = _masked(query, query_mask)
        key = _masked(key, key_mask)
        query_values = query if query_values is None else _masked(query_values, query_mask)
        key_values = key if key_values is None else _masked(key_values, key_mask)
        batch, rows, cols = query.shape[0], query.shape[1], key.shape[1]

        mu = uniform_marginal(query_mask, batch, rows, query)
        nu = uniform_marginal(key_mask, batch, cols, query)
        support = (mu[:, :, None] > 0) & (nu[:, None, :] > 0)
        affinity = self.affinity(query, key, key_mask)
        affinity = torch.where(support, affinity, torch.zeros_like(affinity))
        cost = nn.functional.softplus(-affinity) if self.cost_map is CostMap.SOFTPLUS else torch.exp(-affinity)
        cost = torch.where(support, cost, torch.zeros_like(cost))
        plan = sinkhorn_log(
            cost, self.epsilon, mu, nu, iterations=self.iterations, tol=self.tol, max_iterations=self.max_iterations
        ).plan

        fused_query = _masked(self.query_fusion(query_values, barycentric_projection(plan, key_values, mu)), query_mask)
        if self.key_fusion is None:
            fused_key = key_values
        else:
            transported = barycentric_projection(plan.transpose(1, 2), query_values, nu)
            fused_key = _masked(self.key_fusion(key_values, transported), key_mask)
        distance = squared_euclidean_cost(query, key, normalize=self.normalize_alignment)
        return AGOTOutput(
            query=fused_query,
            key=fused_key,
            plan=plan,
            affinity=affinity,
            cost=cost,
            query_marginal=mu,
            key_marginal=nu,
            token_sq_distance=torch.where(support, distance, torch.zeros_like(distance)),
        )

    def regularization_loss(self) -> Tensor:
        """``L_reg`` of this module's kernel weight (:func:`kernel_regularization`)."""
        return kernel_regularization(self.kernel_matrix())

    def transport_loss(self, out: AGOTOutput) -> Tensor:
        """``L_ot`` of one forward output (:func:`transport_loss`)."""
        return transport_loss(out.plan, out.query_marginal, out.key_marginal, out.token_sq_distance)
