"""Shared fixtures for the model tests (tests/test_model_*.py, test_deploy_frozen.py,
test_export.py): a flat plane in texel space, a randomized model on it, and naive loop references
for both terms."""

from __future__ import annotations

import contextlib
import math

import numpy as np
import torch

from torchsss.model import (
    GlobalTransfer,
    HierarchicalTransfer,
    LocalTransfer,
    ModulationTexture,
    PhysicalPrior,
)
from torchsss.physics.profiles import profile_rd

DT = torch.float64


# -- fixtures: a flat plane in texel space, optionally split into two charts --------------------


def plane_geometry(H=6, W=7, pitch=0.5, vstep=2, k=3, two_charts=False, gap=2):
    """A flat plane z=0 of H x W surface texels (centre of (i, j) at ((j+.5)p, (i+.5)p)).

    Vertices on a grid every ``vstep`` texels, two triangles per cell. With ``two_charts`` the
    right half (columns >= W//2) is stored in the atlas upside down, ``gap`` columns to the right,
    so every window crossing the middle goes through the seam table.
    """
    ys, xs = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    pos = np.stack([(xs + 0.5) * pitch, (ys + 0.5) * pitch, np.zeros((H, W))], -1)
    nvy, nvx = H // vstep + 1, W // vstep + 1
    vy, vx = np.meshgrid(np.arange(nvy), np.arange(nvx), indexing="ij")
    verts = np.stack([vx * vstep * pitch, vy * vstep * pitch, 0 * vx], -1).reshape(-1, 3)
    c = vstep * pitch
    cx = np.minimum(np.floor(pos[..., 0] / c).astype(int), nvx - 2)
    cy = np.minimum(np.floor(pos[..., 1] / c).astype(int), nvy - 2)
    fx, fy = pos[..., 0] / c - cx, pos[..., 1] / c - cy
    v00 = cy * nvx + cx
    lower = (fx >= fy)[..., None]
    tv = np.where(lower, np.stack([v00, v00 + 1, v00 + nvx + 1], -1),
                  np.stack([v00, v00 + nvx, v00 + nvx + 1], -1))
    tw = np.where(lower, np.stack([1 - fx, fx - fy, fy], -1), np.stack([1 - fy, fy - fx, fx], -1))
    half = W // 2

    def atlas_of(i, j):  # surface texel -> atlas (row, col), and whether the chart is flipped
        if two_charts and j >= half:
            return H - 1 - i, j + gap, True
        return i, j, False

    Wa = W + (gap if two_charts else 0)
    flat = np.array([[atlas_of(i, j)[0] * Wa + atlas_of(i, j)[1] for j in range(W)]
                     for i in range(H)])
    order = np.argsort(flat.reshape(-1))  # valid texels numbered in atlas row-major order
    rank = np.empty(H * W, dtype=np.int64)
    rank[order] = np.arange(H * W)  # surface texel (flat i*W+j) -> valid index
    r = k // 2
    table = np.full((H * W, k * k), -1, dtype=np.int64)
    for i in range(H):
        for j in range(W):
            flip = atlas_of(i, j)[2]
            for s in range(k * k):
                dy, dx = s // k - r, s % k - r
                si, sj = i + (-dy if flip else dy), j + dx
                if 0 <= si < H and 0 <= sj < W:
                    table[rank[i * W + j], s] = rank[si * W + sj]
    inv = order  # valid index -> surface flat index
    return {
        "valid_index": torch.as_tensor(np.sort(flat.reshape(-1))),
        "texture_size": (H, Wa),
        "position": torch.as_tensor(pos.reshape(-1, 3)[inv], dtype=DT),
        "area": torch.full((H * W,), pitch**2, dtype=DT),
        "texel_vertices": torch.as_tensor(tv.reshape(-1, 3)[inv]),
        "texel_weights": torch.as_tensor(tw.reshape(-1, 3)[inv], dtype=DT),
        "vertices": torch.as_tensor(verts, dtype=DT),
        "neighbours": torch.as_tensor(table),
        "surface_of_valid": torch.as_tensor(inv),
        "k": k,
    }


def all_pairs_beyond(verts, split):
    iu, iv = torch.triu_indices(len(verts), len(verts), 1)
    d = (verts[iu] - verts[iv]).norm(dim=-1)
    keep = d > split
    return iu[keep], iv[keep]


@contextlib.contextmanager
def default_dtype(dtype):
    old = torch.get_default_dtype()
    torch.set_default_dtype(dtype)
    try:
        yield
    finally:
        torch.set_default_dtype(old)


def make_model(geo, split=0.8, residuals=True, homogeneous=False, C=2, seed=0, scale=0.2,
               radial_knots=8, medium_mm=0.0):
    with default_dtype(DT):
        return _make_model(geo, split, residuals, homogeneous, C, seed, scale, radial_knots,
                           medium_mm)


def _make_model(geo, split, residuals, homogeneous, C, seed, scale, radial_knots, medium_mm):
    torch.manual_seed(seed)
    N = geo["valid_index"].numel()
    sa = torch.tensor([0.02, 0.05, 0.01][:C], dtype=DT)
    ssp = torch.tensor([1.0, 2.0, 1.5][:C], dtype=DT)
    prior = PhysicalPrior(sa, ssp, 1.3, N, split, homogeneous=homogeneous,
                          radial_scale_mm=0.5, radial_max_mm=10.0,
                          radial_knots=radial_knots if residuals else 0,
                          profile=PROFILE, medium_mm=medium_mm, positions=geo["position"],
                          areas=geo["area"]).to(DT)
    u, v = all_pairs_beyond(geo["vertices"], split)
    glob = GlobalTransfer(prior, geo["valid_index"], geo["texture_size"], geo["texel_vertices"],
                          geo["texel_weights"], geo["area"], geo["vertices"], u, v,
                          pair_residual=residuals, vertex_residual=residuals).to(DT)
    loc = LocalTransfer(prior, geo["valid_index"], geo["texture_size"], geo["position"],
                        geo["area"], geo["neighbours"], texel_residual=residuals).to(DT)
    mod = ModulationTexture(geo["valid_index"], geo["texture_size"], C,
                            learnable=residuals).to(DT)
    model = HierarchicalTransfer(glob, loc, mod)
    with torch.no_grad():
        prior.log_sigma_a.add_(scale * torch.randn_like(prior.log_sigma_a))
        prior.log_sigma_s_prime.add_(scale * torch.randn_like(prior.log_sigma_s_prime))
        for p in model.residual_parameters():
            p.normal_(0.0, scale)
    return model


def delta_textures(model, texel, channel):
    H, W = model.texture_size
    n = len(texel)
    E = torch.zeros(n, model.channels, H * W, dtype=DT)
    E[torch.arange(n), channel, model.valid_index[texel]] = 1.0
    return E.reshape(n, model.channels, H, W)


# -- naive references ----------------------------------------------------------------------------


def naive_medium_logs(prior, pos, area):
    """``(log <sigma_a>, log <sigma_s'>)`` by a double loop over texel pairs: the Gaussian of
    width ``medium_mm`` (cut at 3 widths), area-weighted, arithmetic in sigma; ``None`` when the
    prior has no medium average."""
    if prior.medium_op is None:
        return None
    w = prior.medium_mm
    la, ls = (t.detach().numpy() for t in prior.texel_log_params())
    N = la.shape[1]
    G = np.zeros((N, N))
    for x in range(N):
        for y in range(N):
            d = float(np.linalg.norm(pos[x] - pos[y]))
            if d <= 3.0 * w:
                G[x, y] = math.exp(-0.5 * (d / w) ** 2) * area[y]
    G /= G.sum(1, keepdims=True)
    return np.log(np.exp(la) @ G.T), np.log(np.exp(ls) @ G.T)


def naive_radial(prior, d, c):
    if prior.radial is None:
        return 0.0
    K = prior.radial_knots
    x = np.log1p(np.asarray(d) / prior.radial_scale_mm)
    knots = np.linspace(0.0, math.log1p(prior.radial_max_mm / prior.radial_scale_mm), K)
    # less the energy offset of radial_energy = "preserve" (tested on its own against the
    # closed-form total reflectance in test_model_prior)
    return (np.interp(x, knots, prior.radial[c].detach().numpy())
            - float(prior.radial_offset()[c].detach()))


# The fixture models use the dipole: the naive loops below evaluate the prior's own profile point
# by point, and the closed-form dipole keeps them fast (the tabulated Robin profile costs ~0.3 ms
# a scalar call). The profiles are tested against their references in test_robin/test_dipole,
# and the prior's dispatch to them in test_model_prior.
PROFILE = "dipole"


def rd(d, sa, ssp, eta, profile=PROFILE):
    return float(profile_rd(profile)(torch.tensor(float(d), dtype=DT), sa, ssp, eta))


def naive_local(model, E):
    """Loop over texels and window slots of the (deduplicated) table."""
    loc, prior = model.local, model.prior
    k, r = loc.kernel_size, loc.kernel_size // 2
    la, ls = (t.detach().numpy() for t in prior.texel_log_params())
    eta = float(prior.eta())
    pos, area = loc.position.numpy(), loc.area.numpy()
    table = loc.table.numpy()
    Ev = E.flatten(2)[:, :, loc.valid_index].detach().numpy()
    out = np.zeros_like(Ev)
    n_s = loc.footprint_samples
    # Gauss-Legendre product rule on the unit square [-1/2, 1/2]^2
    xg, wg = np.polynomial.legendre.leggauss(n_s)
    gl = list(zip(xg, wg, strict=True))
    nodes = [(0.5 * xa, 0.5 * xb, 0.25 * wa * wb) for xa, wa in gl for xb, wb in gl]
    res = None if loc.texel_residual is None else loc.texel_residual.detach().numpy()
    med = naive_medium_logs(prior, pos, area)
    for t in range(loc.n_texels):
        for j in range(k * k):
            s = table[t, j]
            if s < 0:
                continue
            d = float(np.linalg.norm(pos[s] - pos[t]))
            if d > prior.split_radius_mm * (1 + 1e-6):
                continue
            dy, dx = j // k - r, j % k - r
            nrm = max(math.hypot(dy, dx), 1.0)
            cphi, sphi = dx / nrm, dy / nrm
            h = math.sqrt(area[s])
            ma, ms = (la, ls) if med is None or d < prior.medium_mm else med
            for c in range(prior.channels):
                sa = math.exp(0.5 * (ma[c, t] + ma[c, s]))
                ssp = math.exp(0.5 * (ms[c, t] + ms[c, s]))
                if abs(dy) <= 1 and abs(dx) <= 1:
                    w = sum(wi * rd(math.sqrt(max(d * d + 2 * d * h * (ai * cphi + bi * sphi)
                                                  + h * h * (ai * ai + bi * bi), 0.0)), sa, ssp,
                                       eta, prior.profile) for ai, bi, wi in nodes)
                else:
                    w = rd(d, sa, ssp, eta, prior.profile)
                lr = naive_radial(prior, d, c) + (0.0 if res is None else res[c, t, j])
                out[:, c, t] += w * math.exp(lr) * Ev[:, c, s]
    return out


def naive_global(model, E):
    """Dense P T P^T with T from a loop over the stored pairs."""
    g, prior = model.global_, model.prior
    N, V, C = g.n_texels, g.n_vertices, prior.channels
    P = np.zeros((N, V))
    for t in range(N):
        for m in range(3):
            P[t, g.texel_vertices[t, m]] += float(g.texel_weights[t, m])
    la, ls = (t.detach().numpy() for t in prior.texel_log_params())
    area = g.texel_area.numpy()
    med = naive_medium_logs(prior, model.local.position.numpy(), model.local.area.numpy())
    wsum = (P * area[:, None]).sum(0)
    eta = float(prior.eta())
    verts = g.vertices.numpy()
    Ev = E.flatten(2)[:, :, g.valid_index].detach().numpy()
    out = np.zeros_like(Ev)
    for c in range(C):
        def at_vertices(m, c=c):
            return (P * area[:, None] * m[c][:, None]).sum(0) / wsum

        ends = at_vertices(la), at_vertices(ls)
        medium = ends if med is None else (at_vertices(med[0]), at_vertices(med[1]))
        T = np.zeros((V, V))
        for p in range(g.n_pairs):
            u, v = int(g.pair_u[p]), int(g.pair_v[p])
            d = float(np.linalg.norm(verts[u] - verts[v]))
            lav, lsv = ends if med is None or d < prior.medium_mm else medium
            val = rd(d, math.exp(0.5 * (lav[u] + lav[v])), math.exp(0.5 * (lsv[u] + lsv[v])), eta,
                     prior.profile)
            lr = naive_radial(prior, d, c)
            if g.vertex_residual is not None:
                lr += float(g.vertex_residual[c, u] + g.vertex_residual[c, v])
            if g.pair_residual is not None:
                lr += float(g.pair_residual[c, p])
            T[u, v] = T[v, u] = val * math.exp(lr)
        rho = model.modulation.rho()[c].detach().numpy()
        out[:, c] = (rho[None] * (P @ T @ P.T @ Ev[:, c].T).T)
    return out


class WithPrior(torch.nn.Module):
    """One term of a ``HierarchicalTransfer`` with the model's prior registered beside it
    (parameters ``prior.*`` and ``term.*``): the term only holds a reference to the prior, and
    ``torch.func.functional_call`` substitutes the parameters of registered modules only."""

    def __init__(self, prior, term):
        super().__init__()
        self.prior = prior
        self.term = term

    def forward(self, E):
        return self.term(E)
