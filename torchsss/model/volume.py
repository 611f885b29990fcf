"""The volume prior: the material under the surface as per-voxel coefficients, and the impulse
response as the solution of the heterogeneous diffusion equation (issue 17).

A local-homogeneous profile evaluates ``R_d`` with the coefficients at the two ends of a path;
light that crosses a vein between entry and exit is not described by them. :class:`VolumePrior`
holds instead ``log sigma_a`` and ``log sigma_s'`` per voxel and channel [mm^-1] and one ``eta``,
and predicts the exitance of a unit flux entering at valid texel ``t`` of channel ``c`` as

    M(x_j) = sum_f R_jf (g_f / h^2) phi_i(f) + Delta_t(x_j),     K(sigma_a, sigma_s', A) phi = q_t,

the finite-volume solve of :mod:`torchsss.physics.diffusion` (``q_t`` the unit source one reduced
mean free path under the texel, spread trilinearly; ``R`` the simulator's surface readout from
boundary faces to texels; ``A`` from ``eta``), differentiable in every coefficient by the adjoint
method. ``Delta_t`` is the near-field correction: a voxel solve does not resolve the source
(0.4 mm deep, under one 0.5 mm voxel: the peak texel 10-80 % off), so each hit carries the
difference between the exact (analytic near field) and the plain voxel response of a homogeneous
medium with reference coefficients (the homogeneous start's), computed once by the simulator
(:class:`torchsss.simulate.surface.SurfaceSimulator`) and held fixed: the correction the grid
needs near the hit, which depends on the local medium only weakly.

The geometry (valid texels, their surface points and normals, the sources and the readout) is a
:class:`SurfaceSimulator` of the reference medium, so the prior and the simulator discretize alike.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from torchsss._checks import TorchSSSValueError
from torchsss.physics.diffusion import DiffusionOperator
from torchsss.physics.optics import boundary_factor_A
from torchsss.simulate.fields import MaterialField

__all__ = ["VolumePrior", "ConstantField", "hierarchical_from_volume"]


@dataclass(frozen=True)
class ConstantField(MaterialField):
    """One coefficient pair per channel everywhere: ``sa``, ``ss`` [mm^-1], ``(C,)`` tuples."""

    sa: tuple = ()
    ss: tuple = ()

    def _evaluate(self, p):
        one = np.ones(p.shape[0])
        return (np.asarray(self.sa, np.float64)[:, None] * one,
                np.asarray(self.ss, np.float64)[:, None] * one)


def _reference_simulators(grid, atlas, wavelengths_nm, eta, sigma_a, sigma_s_prime,
                          fresnel_method):
    from torchsss.simulate.surface import SurfaceSimulator

    f = ConstantField("reference", float(eta), tuple(float(w) for w in wavelengths_nm), 0,
                      tuple(float(v) for v in sigma_a), tuple(float(v) for v in sigma_s_prime))
    exact = SurfaceSimulator(grid, f, atlas, fresnel_method=fresnel_method)
    voxel = SurfaceSimulator(grid, f, atlas, fresnel_method=fresnel_method, near_field="voxel")
    return exact, voxel


class VolumePrior(nn.Module):
    """Per-voxel coefficients and the diffusion solve as the impulse response.

    Args:
        grid: the object's :class:`~torchsss.simulate.diffusion.VoxelGrid` (mm).
        atlas: the texel atlas (:class:`~torchsss.geometry.atlas.Atlas`) of the dataset.
        wavelengths_nm: the channels.
        sigma_a, sigma_s_prime: ``(C,)`` reference (starting) coefficients [mm^-1]: every voxel
            starts there, and they fix the source depth and the near-field correction.
        eta: starting relative refractive index.
        dtype: the solves' type (float32: 5-20x faster CSR products on the CPU).
        rtol: the conjugate gradient's relative residual.
        follow_depth: place each source at the depth ``1 / sigma_t'`` of the current
            coefficients at the hit (without a gradient) rather than the reference medium's
            (the default, which matches the near-field correction and keeps the loss smooth).
        refresh_every: the multigrid preconditioner of a channel is rebuilt after this many
            solves (the coefficients move little per step; a stale preconditioner costs a few
            iterations, a rebuild 0.3-0.4 s at 150k voxels).
    """

    def __init__(self, grid, atlas, wavelengths_nm, sigma_a, sigma_s_prime, eta: float = 1.4, *,
                 fresnel_method: str = "polynomial", dtype=torch.float32, rtol: float = 1e-5,
                 refresh_every: int = 10, follow_depth: bool = False):
        super().__init__()
        C = len(wavelengths_nm)
        sa0 = np.broadcast_to(np.asarray(sigma_a, np.float64), (C,))
        ss0 = np.broadcast_to(np.asarray(sigma_s_prime, np.float64), (C,))
        if not (np.all(sa0 > 0) and np.all(ss0 > 0) and float(eta) > 1.0):
            raise TorchSSSValueError(
                f"VolumePrior(): sigma_a, sigma_s_prime must be > 0 and eta > 1; got "
                f"{sa0.tolist()}, {ss0.tolist()}, {eta}")
        self.grid, self.atlas, self.channels = grid, atlas, C
        self.fresnel_method = fresnel_method
        self.wavelengths_nm = [float(w) for w in wavelengths_nm]
        self._delta: dict[tuple[int, int], torch.Tensor] = {}
        self.set_reference(sa0, ss0, eta)
        sim = self.exact
        self.op = DiffusionOperator(grid.inside, grid.pitch, dtype=dtype, rtol=rtol)
        n = self.op.n
        self.log_sigma_a = nn.Parameter(torch.log(torch.as_tensor(sa0.copy()))[:, None]
                                        .repeat(1, n).to(dtype))
        self.log_sigma_s_prime = nn.Parameter(torch.log(torch.as_tensor(ss0.copy()))[:, None]
                                              .repeat(1, n).to(dtype))
        self.log_eta_minus_1 = nn.Parameter(torch.log(torch.tensor(float(eta) - 1.0,
                                                                   dtype=torch.float64)))
        self.register_buffer("valid_index", torch.as_tensor(sim.valid, dtype=torch.long))
        R = sim.readout.tocoo()
        self._r_row = torch.as_tensor(R.row, dtype=torch.long)
        self._r_col = torch.as_tensor(R.col, dtype=torch.long)
        self._r_val = torch.as_tensor(R.data, dtype=dtype)
        self.refresh_every = int(refresh_every)
        self.follow_depth = bool(follow_depth)
        self._precond: dict[int, list] = {}
        self.dtype = dtype

    def set_reference(self, sigma_a, sigma_s_prime, eta) -> None:
        """Make ``(sigma_a, sigma_s_prime) (C,)`` [mm^-1] and ``eta`` the reference medium: the
        sources' depth and the near-field corrections (recomputed on next use) follow it."""
        self.reference = {"sigma_a": [float(v) for v in sigma_a],
                          "sigma_s_prime": [float(v) for v in sigma_s_prime], "eta": float(eta)}
        self.exact, self.voxel = _reference_simulators(
            self.grid, self.atlas, self.wavelengths_nm, eta, sigma_a, sigma_s_prime,
            self.fresnel_method)
        self._delta.clear()

    def homogeneous_reference(self) -> None:
        """The reference medium := the geometric mean of the current maps per channel (after
        the homogeneous stage: the maps themselves) and the current eta."""
        with torch.no_grad():
            sa = self.log_sigma_a.double().mean(1).exp().tolist()
            ss = self.log_sigma_s_prime.double().mean(1).exp().tolist()
        self.set_reference(sa, ss, float(self.eta))

    @property
    def n_texels(self) -> int:
        return int(self.valid_index.numel())

    @property
    def eta(self) -> torch.Tensor:
        return 1.0 + self.log_eta_minus_1.exp()

    # -- pieces --------------------------------------------------------------------------------
    def near_correction(self, texel: int, channel: int) -> torch.Tensor:
        """``Delta_t``: exact minus plain-voxel response of the reference medium, ``(T,)`` per
        unit flux (computed by the simulator on first use, then kept)."""
        key = (int(texel), int(channel))
        if key not in self._delta:
            self.precompute_near([texel], [channel])
        return self._delta[key]

    def precompute_near(self, texels, channels) -> None:
        """Compute the near-field corrections of many hits at once (batched solves)."""
        texels = np.asarray(texels, np.int64).reshape(-1)
        channels = np.asarray(channels, np.int64).reshape(-1)
        sim = self.exact
        for c in np.unique(channels):
            ts = np.unique(texels[channels == c])
            ts = np.array([t for t in ts if (int(t), int(c)) not in self._delta], np.int64)
            if ts.size == 0:
                continue
            flat = sim.valid[ts]
            rc = np.stack([flat // sim.W, flat % sim.W], 1)
            ex = self.exact.impulse_responses(int(c), rc, np.ones(ts.size)).reshape(ts.size, -1)
            vx = self.voxel.impulse_responses(int(c), rc, np.ones(ts.size)).reshape(ts.size, -1)
            d = (ex - vx)[:, sim.valid]
            for k, t in enumerate(ts):
                self._delta[(int(t), int(c))] = torch.as_tensor(d[k], dtype=self.dtype)

    def sources(self, c: int, texels) -> torch.Tensor:
        """``(N, k)`` unit sources of the hits at valid texels ``texels``: one reduced mean free
        path ``1 / sigma_t'`` under each texel's surface point, with the current coefficients of
        the voxel there (detached: the depth follows the fit, its gradient is not taken), spread
        trilinearly as the simulator does."""
        sim = self.exact
        ts = np.asarray(texels, np.int64)
        if not self.follow_depth:
            return torch.as_tensor(sim.sources(c)[:, ts].toarray(), dtype=self.dtype)
        x, n = sim.positions[ts], sim.normals[ts]
        _, vox = self.grid._tree.query(x - 0.25 * self.grid.pitch * n)
        with torch.no_grad():
            st = (self.log_sigma_a[c, vox].exp() + self.log_sigma_s_prime[c, vox].exp())
        depth = (1.0 / st.double()).numpy()
        Q = self.grid.trilinear(x - n * depth[:, None])
        return torch.as_tensor(Q.toarray(), dtype=self.dtype)

    def assemble(self, c: int):
        """``K`` of channel ``c`` for the current coefficients (with autograd)."""
        A = boundary_factor_A(self.eta, method=self.fresnel_method).to(self.dtype)
        K = self.op.assemble(self.log_sigma_a[c].exp(), self.log_sigma_s_prime[c].exp(), A)
        slot = self._precond.get(c)
        if slot is not None and slot[1] < self.refresh_every:
            K.set_preconditioner(slot[0])
            slot[1] += 1
        else:
            self._precond[c] = [K.preconditioner(), 1]
        return K

    def _readout(self, K, phi: torch.Tensor) -> torch.Tensor:
        """Valid-texel exitance ``(T, k)`` from the fluence ``phi (N, k)``."""
        M = self.op.face_exitance(K, phi)  # (Nf, k)
        out = torch.zeros(self.n_texels, phi.shape[1], dtype=phi.dtype, device=phi.device)
        return out.index_add(0, self._r_row, self._r_val[:, None] * M[self._r_col])

    def impulse_response(self, texel: torch.Tensor, channel: torch.Tensor) -> torch.Tensor:
        """Exitance ``(k, T)`` per unit entering flux [mm^-2] of the hits at valid texels
        ``texel (k,)`` of ``channel (k,)``."""
        texel = torch.as_tensor(texel, dtype=torch.long).reshape(-1)
        channel = torch.as_tensor(channel, dtype=torch.long).reshape(-1)
        out = torch.zeros(texel.numel(), self.n_texels, dtype=self.dtype)
        rows = []
        for c in torch.unique(channel).tolist():
            sel = (channel == c).nonzero()[:, 0]
            ts = texel[sel].numpy()
            self.precompute_near(ts, np.full(ts.size, c))  # batched: two solves per hit otherwise
            Q = self.sources(c, ts)
            K = self.assemble(c)
            resp = self._readout(K, self.op.solve(K, Q)).T  # (k_c, T)
            delta = torch.stack([self.near_correction(int(t), c) for t in ts])
            rows.append((sel, resp + delta))
        for sel, r in rows:
            out = out.index_copy(0, sel, r)
        return out

    @torch.no_grad()
    def set_maps(self, sigma_a, sigma_s_prime) -> None:
        """Set every voxel to the coefficients of the valid texel nearest to its centre: the
        surface maps ``sigma_a, sigma_s_prime (C, T)`` [mm^-1] at the valid texels extruded
        along the inward normal (the volume a local-homogeneous fit describes). On the 40 mm
        veined plate the TRUE maps extruded give held-out 0.062 / 0.122 (whole face / >= 2 mm)
        against the TRUE voxels' 0.060 / 0.060 and the local-homogeneous profile's 0.095 / 0.346
        with the same maps (``scripts/bench_volume.py --oracle-maps``): a hit's light samples
        the top millimetre, and the solve describes the veins it crosses.
        """
        C, T = self.channels, self.n_texels
        sa = np.asarray(sigma_a, np.float64)
        ss = np.asarray(sigma_s_prime, np.float64)
        for name, v in (("sigma_a", sa), ("sigma_s_prime", ss)):
            if v.shape != (C, T) or not (np.isfinite(v).all() and (v > 0).all()):
                raise TorchSSSValueError(
                    f"VolumePrior.set_maps(): {name} must be ({C}, {T}) (channels, valid "
                    f"texels), finite and > 0; got shape {v.shape}, min "
                    f"{float(np.nanmin(v)) if v.size else 'n/a'}")
        _, near = self.exact._texel_tree.query(self.grid.centers)  # the simulator's k-d tree
        dt = self.log_sigma_a.dtype
        self.log_sigma_a.copy_(torch.as_tensor(np.log(sa[:, near]), dtype=dt))
        self.log_sigma_s_prime.copy_(torch.as_tensor(np.log(ss[:, near]), dtype=dt))

    def total_variation(self, eps: float = 1e-2) -> torch.Tensor:
        """Mean over voxel faces and channels of ``sqrt(|d log sigma|^2 + eps^2)`` for both maps:
        the edge-preserving regularizer that keeps veins sharp and the inverse problem posed."""
        i, j = self.op.pair_i, self.op.pair_j
        tv = 0.0
        for x in (self.log_sigma_a, self.log_sigma_s_prime):
            d = x[:, i] - x[:, j]
            tv = tv + torch.sqrt(d * d + eps * eps).mean()
        return tv


def _top_layer_voxels(volume: VolumePrior) -> np.ndarray:
    """The voxel under each valid texel: the one holding the point a quarter pitch inside."""
    sim = volume.exact
    _, vox = volume.grid._tree.query(sim.positions - 0.25 * volume.grid.pitch * sim.normals)
    return np.asarray(vox, np.int64)


@torch.no_grad()
def hierarchical_from_volume(volume: VolumePrior, model, *, batch: int = 48,
                             log=None) -> dict:
    """Set the physical side of a ``HierarchicalTransfer`` from a fitted volume (issue 17, 3).

    - maps: each valid texel takes the coefficients of the voxel under it (the volume's top
      layer; a homogeneous prior their mean), ``eta`` the volume's;
    - far throughput ``T``: for every mesh vertex ``u`` a unit source under the valid texel
      nearest to it (the volume's sources: one reduced mean free path deep), solved in the
      volume, the exitance read at every vertex ``v`` as the ``Q``-weighted mean of the texel
      responses around it, ``G(u -> v)`` [mm^-2 per unit flux]; the stored (unordered) pair takes
      the reciprocal mean ``T(u, v) = (G(u -> v) + G(v -> u)) / 2`` and enters as the fixed
      pair residual ``r_uv = log(T(u, v) / T_phys(u, v))`` over the model's own physical value,
      so the exported ONNX graph carries it unchanged; pairs within the split radius keep the
      profile's value (``r_uv = 0``: the voxel solve is not corrected near its source);
    - the local kernels stay the profile's with the top-layer maps (within the split radius the
      half-space solution of the local medium holds; the volume's vein crossings act on the far
      term).

    The model must have a pair residual (``build_transfer(..., pair_residual=True)``) and the
    volume's valid texels. Every vertex costs one solve per channel (batched ``batch`` at a
    time): 2,402 vertices x 3 channels at 153,600 voxels take minutes on 2 CPU cores. Returns
    ``{"solves", "seconds", "vertex_source_offset_mm"}`` (the largest vertex-to-source-texel
    distance).
    """
    import time

    fn = "hierarchical_from_volume"
    g = model.global_
    if g.pair_residual is None:
        raise TorchSSSValueError(f"{fn}(): the model needs a pair residual (build it with "
                                 "pair_residual=True) to hold the volume's throughput")
    if model.channels != volume.channels or not torch.equal(
            model.valid_index.cpu(), torch.as_tensor(volume.exact.valid, dtype=torch.long)):
        raise TorchSSSValueError(f"{fn}(): model and volume must share the atlas's valid texels "
                                 f"and channels; got {model.n_texels} texels / {model.channels} "
                                 f"channels and {volume.n_texels} / {volume.channels}")
    t0 = time.perf_counter()
    say = log or (lambda s: None)
    dev, dt = g.vertices.device, g.pair_residual.dtype
    # -- maps: the voxel under each texel --------------------------------------------------
    vox = torch.as_tensor(_top_layer_voxels(volume))
    p = model.prior
    for dst, src in ((p.log_sigma_a, volume.log_sigma_a), (p.log_sigma_s_prime,
                                                           volume.log_sigma_s_prime)):
        top = src.detach()[:, vox].to(dst.dtype)
        dst.copy_((top.mean(1, keepdim=True) if dst.shape[1] == 1 else top).to(dst.device))
    p.log_eta_minus_1.copy_(volume.log_eta_minus_1.detach().to(p.log_eta_minus_1.dtype))
    g.pair_residual.zero_()
    T_phys = g.values().detach().double().cpu()  # (C, P) with the pair residual at zero
    # -- G(u -> v): sources under the texels nearest the vertices ---------------------------
    verts = g.vertices.detach().double().cpu()
    pos = torch.as_tensor(volume.exact.positions)
    src = torch.cdist(verts, pos).argmin(1)
    offset = float((verts - pos[src]).norm(dim=1).max())
    V, N = g.n_vertices, model.n_texels
    # the Q-weighted mean over the texels around each vertex: weight (barycentric x area) of
    # every (texel, corner), normalized per vertex
    corner_v = g.texel_vertices.cpu().reshape(-1)
    corner_t = torch.arange(N).repeat_interleave(3)
    wa = (g.texel_weights.double() * g.texel_area.double()[:, None]).cpu().reshape(-1)
    tot = torch.zeros(V, dtype=torch.float64).index_add_(0, corner_v, wa)
    wn = wa / tot.clamp(min=1e-300)[corner_v]
    u, v = g.pair_u.cpu(), g.pair_v.cpu()
    # pairs within the split radius keep the profile's value: the local kernels give their share
    # back inside the window, and a voxel solve is 10-80 % off near its own source
    far = g.pair_dist.cpu() > model.split_radius_mm
    res = torch.zeros(model.channels, u.numel(), dtype=torch.float64)
    solves = 0
    for c in range(model.channels):
        K = volume.assemble(c)
        G = torch.zeros(V, V, dtype=torch.float64)  # G[v, u]: at v from a source at u
        for a in range(0, V, batch):
            Q = volume.sources(c, src[a:a + batch].numpy())
            M = volume._readout(K, volume.op.solve(K, Q)).double()  # (N, k)
            G[:, a:a + batch] = torch.zeros(V, M.shape[1], dtype=torch.float64).index_add_(
                0, corner_v, wn[:, None] * M[corner_t])
            solves += Q.shape[1]
        T = 0.5 * (G[v, u] + G[u, v])
        res[c] = torch.where(far, torch.log(T.clamp(min=1e-300) / T_phys[c].clamp(min=1e-300)),
                             torch.zeros_like(T))
        say(f"  volume -> T: channel {c} ({solves} solves, {time.perf_counter() - t0:.0f} s)")
    g.pair_residual.copy_(res.to(device=dev, dtype=dt))
    return {"solves": solves, "seconds": time.perf_counter() - t0,
            "vertex_source_offset_mm": offset}
