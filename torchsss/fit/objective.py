"""The fit's objective: the data term (``impulse_loss``) and the regularizers.

The loss (``impulse_loss``) compares the prediction ``p`` and the observation ``y`` at observed
texels through ``z = asinh(p / sigma) - asinh(y / sigma)``, with ``sigma`` the texel's noise std.
``asinh(x / sigma)`` is linear for ``|x| << sigma`` and ``log(2 x / sigma)`` for ``x >> sigma``,
so ``z`` is the noise-normalised residual ``(p - y) / sigma`` at the noise floor and the log
ratio ``log(p / y)`` above it: a texel at 1e-6 of the peak counts as much as the peak when both
are measured to the same relative precision, and a texel lost in noise cannot dominate. The
noise of ``asinh(y / sigma)`` has variance ``sigma^2 / (y^2 + sigma^2)`` (delta method); adding a
model-error floor ``delta^2`` gives the per-texel weight ``1 / (sigma^2 / (y^2 + sigma^2) +
delta^2)``: plain chi-square where noise dominates, relative error with tolerance ``delta``
where the signal does, so neither end of a 1:1e6 dynamic range takes over the fit.

``regularization(model, cfg, edges, init_log)`` is the weighted sum of the terms of
``RegularizationConfig``; ``neighbour_edges(model)`` gives the 4-neighbour texel pairs (through
the seam table) that its smoothness terms run over.

Imports torch, ``torchsss.model`` and, of the fit room, ``torchsss.fit.config`` only: never the
loop, the checkpoints, the evaluation or the report.
"""

from __future__ import annotations

import functools

import torch

from torchsss.fit.config import RegularizationConfig
from torchsss.model import HierarchicalTransfer

__all__ = ["impulse_loss", "energy_loss", "data_loss", "neighbour_edges", "regularization"]


def impulse_loss(pred, obs, sigma, mask, model_error_floor: float = 0.02) -> torch.Tensor:
    """Mean over impulses of the mean over observed texels of the weighted asinh residual.

    ``z = asinh(pred / sigma) - asinh(obs / sigma)``, weight ``1 / (sigma^2 / (obs^2 + sigma^2)
    + delta^2)`` (see the module docstring: chi-square at the noise floor, relative error with
    tolerance ``delta = model_error_floor`` above it). All ``(n, N)``; returns a scalar.
    """
    s = torch.where(mask, sigma, torch.ones_like(sigma))
    z = torch.asinh(pred / s) - torch.asinh(obs / s)
    var = s * s / (obs * obs + s * s)
    w = mask.to(pred.dtype) / (var + model_error_floor**2)
    per = (w * z * z).sum(1) / mask.sum(1).clamp(min=1).to(pred.dtype)
    return per.mean()


def energy_loss(pred, obs, sigma, mask, robust_scale: float = 0.0,
                censored: bool = False) -> torch.Tensor:
    """Mean over impulses of the squared relative L2 error over observed texels, noise-aware:

        L_i = sum_m (p_m - y_m)^2 / sum_m (y_m^2 + sigma_m^2)

    the held-out metric's own weighting (texels count by their share of the impulse's energy,
    so the 1-2 mm around the hit that carry most of it decide, and a far texel the profile cannot
    follow -- an edge, the far side of a thin plate -- cannot pull the maps). All ``(n, N)``.

    ``robust_scale = s > 0`` takes the Cauchy (Lorentzian) form per impulse,

        rho(L_i) = s^2 log(1 + L_i / s^2),

    whose gradient is the plain one weighted by ``1 / (1 + L_i / s^2)``: an impulse the model
    cannot describe (a hit on an edge, where no half-space profile holds; an outlier frame) is
    fitted less the larger its relative error ``sqrt(L_i)`` is against ``s``, instead of pulling
    the coefficients every other hit agrees on. ``s = 0``: the plain mean.

    With ``censored``, censored texels (``mask`` false, ``obs > 0``: a saturated texel's clip
    level, the lower bound a censored dataset stores, ``torchsss.data.dataset``) add
    ``relu(y_m - p_m)^2`` to the numerator and ``y_m^2`` to the denominator: a prediction
    above the bound costs nothing, one below it what a measured texel would. Without, an
    unobserved texel counts in neither sum.
    """
    m = mask.to(pred.dtype)
    num = (m * (pred - obs) ** 2).sum(1)
    den = (m * (obs * obs + sigma * sigma)).sum(1)
    if censored:  # unobserved with obs > 0: a lower bound (docstring)
        cen = (~mask & (obs > 0)).to(pred.dtype)
        num = num + (cen * torch.relu(obs - pred) ** 2).sum(1)
        den = den + (cen * obs * obs).sum(1)
    den = den.clamp(min=torch.finfo(pred.dtype).tiny)
    L = num / den
    if robust_scale > 0:
        s2 = float(robust_scale) ** 2
        L = s2 * torch.log1p(L / s2)
    return L.mean()


def data_loss(pred, obs, sigma, mask, form: str = "asinh",
              model_error_floor: float = 0.02, robust_scale: float = 0.0,
              censored: bool = False) -> torch.Tensor:
    """The data term of ``loss.form``: ``asinh`` (:func:`impulse_loss`), ``energy``
    (:func:`energy_loss`) or ``both`` (their sum).

    The energy form is not rescaled by ``1 / delta^2``: against the default regularizers that
    makes the maps follow the training hits and not transfer (measured on a veined plate: the
    prior's held-out error 1.18 scaled against 0.31 unscaled, the homogeneous fit's 0.28)."""
    if form == "asinh":
        return impulse_loss(pred, obs, sigma, mask, model_error_floor)
    energy = energy_loss(pred, obs, sigma, mask, robust_scale, censored)
    if form == "energy":
        return energy
    return impulse_loss(pred, obs, sigma, mask, model_error_floor) + energy


def neighbour_edges(model: HierarchicalTransfer) -> torch.Tensor:
    """``(2, M)`` 4-neighbour texel pairs through the seam table (each once)."""
    loc = model.local
    k, r = loc.kernel_size, loc.kernel_size // 2
    if k == 1:
        return torch.zeros(2, 0, dtype=torch.long, device=loc.table.device)
    cols = [r * k + r + 1, (r + 1) * k + r]  # (dy, dx) = (0, 1), (1, 0)
    t = torch.arange(loc.n_texels, device=loc.table.device)
    out = []
    for j in cols:
        s = loc.table[:, j]
        ok = (s >= 0) & (s != t)
        out.append(torch.stack([t[ok], s[ok]]))
    e = torch.cat(out, 1)
    e = torch.sort(e, 0).values
    return torch.unique(e, dim=1)


def _smooth(x: torch.Tensor, edges: torch.Tensor) -> torch.Tensor:
    # x (..., N): mean squared difference across the edges
    if edges.shape[1] == 0:
        return x.sum() * 0
    return ((x[..., edges[0]] - x[..., edges[1]]) ** 2).mean()


@functools.lru_cache(maxsize=8)
def edge_laplacian(edges: torch.Tensor, n: int, dtype, device) -> torch.Tensor:
    """The graph Laplacian ``L = D - A`` of ``edges (2, M)`` (each pair once) on ``n`` nodes, a
    coalesced sparse COO ``(n, n)`` tensor: ``sum_edges (x_s - x_t)^2 = x^T L x``.

    Cached per ``edges`` object (a fit builds its edges once; the cache holds a reference, so
    an identity-hashed tensor key cannot be reused by another tensor)."""
    s, t = edges[0], edges[1]
    deg = torch.zeros(n, dtype=dtype, device=device)
    ones = torch.ones(s.numel(), dtype=dtype, device=device)
    deg.index_add_(0, s, ones).index_add_(0, t, ones)
    node = torch.arange(n, device=device)
    idx = torch.cat([torch.stack([node, node]), torch.stack([s, t]), torch.stack([t, s])], 1)
    val = torch.cat([deg, -ones, -ones])
    return torch.sparse_coo_tensor(idx, val, (n, n), check_invariants=False).coalesce()


def _smooth_rows(x: torch.Tensor, edges: torch.Tensor, channels=None) -> torch.Tensor:
    # x (C, N, K): the mean squared difference across the edges of whole rows x[:, t, :], i.e.
    # the value of ``_smooth(x.transpose(1, 2), edges)``, as the quadratic form
    # sum_{c,k} x_ck^T L x_ck / (C M K) through one sparse product (its gradient is another):
    # gathering and scatter-adding C M K differences instead cost 1.1 s a step on a 40 mm plate
    # at k = 13 (10.5 M kernel entries), 13x the data term. ``channels``: only these channels'
    # share of the sum (the ranks of a distributed fit split the channels).
    C, N, K = x.shape
    chans = list(range(C)) if channels is None else list(channels)
    if edges.shape[1] == 0 or not chans:
        return x.sum() * 0
    L = edge_laplacian(edges, N, x.dtype, x.device)
    return _LaplacianQuadratic.apply(x, L, tuple(chans)) / (C * edges.shape[1] * K)


class _SumSquares(torch.autograd.Function):
    """``sum(q^2)`` with the gradient ``2 q`` in one pass (autograd's ``(q * q).mean()`` takes
    several over the kernels' 10 M entries)."""

    @staticmethod
    def forward(ctx, q):
        ctx.save_for_backward(q)
        flat = q.reshape(-1)
        return torch.dot(flat, flat)

    @staticmethod
    def backward(ctx, grad):
        (q,) = ctx.saved_tensors
        return q * (2.0 * grad)


class _LaplacianQuadratic(torch.autograd.Function):
    """``sum_{c in chans} trace(x_c^T L x_c)`` for ``x (C, N, K)`` and a symmetric sparse
    ``L (N, N)``; the gradient ``2 L x_c`` is kept from the forward (no second sparse product)
    and returned as one tensor (zero in the other channels)."""

    @staticmethod
    def forward(ctx, x, L, chans):
        Lx = [torch.sparse.mm(L, x[c]) for c in chans]  # x[c]: (N, K), contiguous
        ctx.chans, ctx.shape = chans, x.shape
        ctx.save_for_backward(*Lx)
        # x_c . (L x_c) as one dot product (no (N, K) temporary: 0.46 GB per channel at DISCO
        # size, 1e6 texels x 121 slots)
        return sum(torch.dot(x[c].reshape(-1), y.reshape(-1)) for c, y in zip(chans, Lx,
                                                                             strict=True))

    @staticmethod
    def backward(ctx, grad):
        Lx = ctx.saved_tensors
        if ctx.chans == tuple(range(ctx.shape[0])):
            return torch.stack(Lx) * (2.0 * grad), None, None
        g = grad.new_zeros(ctx.shape)
        for c, y in zip(ctx.chans, Lx, strict=True):
            g[c] = y * (2.0 * grad)
        return g, None, None


def _group_tv(maps: list[torch.Tensor], edges: torch.Tensor, eps: float) -> torch.Tensor:
    # Edge-preserving smoothness shared across channels and maps: the mean over edges of
    # sqrt(sum_{c, map} (x_s - x_t)^2 + eps^2) - eps (Charbonnier-smoothed group total variation;
    # a vein is one edge in all channels and both coefficients, paid for once).
    if edges.shape[1] == 0:
        return maps[0].sum() * 0
    sq = sum(((m[..., edges[0]] - m[..., edges[1]]) ** 2).reshape(-1, edges.shape[1]).sum(0)
             for m in maps)
    return (torch.sqrt(sq + eps * eps) - eps).mean()


def regularization(model: HierarchicalTransfer, cfg: RegularizationConfig, edges, init_log=None,
                   want=None):
    """The weighted sum of the regularizers and its parts (a dict of floats).

    ``want(name) -> bool`` (default: every term) restricts it to some terms: the ranks of a
    distributed fit share the terms out (``torchsss.fit.distributed.Ranks.owns_term``), their
    sums adding up to the whole.
    """
    want = want or (lambda name: True)
    p = model.prior
    terms = {}
    zero = p.log_sigma_a.sum() * 0
    if not p.homogeneous and cfg.maps_smoothness and want("maps_smoothness"):
        if cfg.maps_smoothness_norm == "group-tv":
            terms["maps_smoothness"] = cfg.maps_smoothness * _group_tv(
                [p.log_sigma_a, p.log_sigma_s_prime], edges, cfg.maps_tv_eps)
        else:
            terms["maps_smoothness"] = cfg.maps_smoothness * (
                _smooth(p.log_sigma_a, edges) + _smooth(p.log_sigma_s_prime, edges))
    if model.modulation.learnable and cfg.rho_smoothness and want("rho_smoothness"):
        terms["rho_smoothness"] = cfg.rho_smoothness * _smooth(model.modulation.log_rho, edges)
    tf = model.local.texel_factor
    if tf is not None and cfg.rho_smoothness and want("factor_smoothness"):
        terms["factor_smoothness"] = cfg.rho_smoothness * _smooth(tf, edges)
    tr = model.local.texel_residual
    if tr is not None and cfg.kernel_smoothness:
        chans = [c for c in range(tr.shape[0]) if want(f"kernel_smoothness:{c}")]
        if chans:
            terms["kernel_smoothness"] = cfg.kernel_smoothness * _smooth_rows(tr, edges, chans)
    if cfg.residual_size and want("residual_size"):
        res = [q for q in model.residual_parameters()
               if q is not p.radial and q.requires_grad]
        if res:
            terms["residual_size"] = cfg.residual_size * sum(
                _SumSquares.apply(q) / q.numel() for q in res)
    if (p.radial is not None and cfg.radial_smoothness and p.radial.shape[1] > 2
            and want("radial_smoothness")):
        g = p.radial
        terms["radial_smoothness"] = cfg.radial_smoothness * (
            (g[:, 2:] - 2 * g[:, 1:-1] + g[:, :-2]) ** 2).mean()
    if cfg.maps_prior and init_log is not None and want("maps_prior"):
        terms["maps_prior"] = cfg.maps_prior * (
            ((p.log_sigma_a - init_log[0]) ** 2).mean()
            + ((p.log_sigma_s_prime - init_log[1]) ** 2).mean())
    total = sum(terms.values(), zero)
    return total, {k: float(v.detach()) for k, v in terms.items()}
