"""Relighting with an exported transfer model: the renderer's side, in onnxruntime.

The chain, per spectral channel ``c`` (units: mm, W, sr):

1. **Irradiance on the surface** ``E_s(x) = E_perp(x) cos(theta_i) V(x)`` [W mm^-2] at each
   texel's 3D point ``x`` with normal ``n``: ``E_perp`` is the irradiance on a plane facing the
   light (point, spot and projector lights: ``I(omega) / d^2`` with the radiant intensity ``I``
   [W sr^-1] and the distance ``d`` [mm]; a laser: the Gaussian beam profile
   ``2 P / (pi w^2) exp(-2 rho^2 / w^2)`` with power ``P`` [W], ``1/e^2`` radius ``w`` and the
   distance ``rho`` from the beam axis), ``cos(theta_i) = n . l`` with ``l`` the unit vector
   towards the light, and ``V`` the visibility from a shadow ray cast with trimesh + embree
   (origins offset by ``eps`` along ``l``).
2. **Entry Fresnel term**: the flux entering per texel ``Phi(x) = E_s(x) F_t(cos theta_i, eta)
   A(x)`` [W], with ``A`` the texel's surface area [mm^2] from the atlas — the model's input.
3. **The model** (onnxruntime, CPU): ``B = model(Phi)``, the exitant radiant exitance per texel
   [W mm^-2].
4. **Exit Fresnel term, radiance**: ``L_o(x, omega_o) = B(x) F_t(cos theta_o, eta) /
   (pi (1 - F_dr,ext(eta)))`` [W mm^-2 sr^-1] with ``F_dr,ext = 2 int_0^1 F_r(mu) mu dmu`` the
   hemispherical Fresnel reflectance for light from outside (``fresnel_moment(eta, 1,
   internal=False)``). Why this form: the dataset contract defines ``B`` (the simulator's
   ``response``, the model's output) as the radiant exitance that *leaves* the surface — the
   boundary's internal reflection is already inside it (the partial-current / ``A`` boundary
   condition). The angular shape of the escaping light is the Fresnel transmittance lobe
   ``F_t(cos theta_o) cos theta_o`` (the diffusion radiance just inside the boundary is nearly
   isotropic, and by reciprocity the transmittance towards the outside angle ``theta_o`` equals
   ``F_t(cos theta_o, eta)`` for light coming in at that angle), so the radiance is that lobe
   normalized to integrate to ``B``: ``int L_o cos dOmega = B``. Jensen et al. (2001)'s
   ``S_d = (1/pi) F_t R_d F_t`` uses the same lobe without the normalization, so it loses the
   fraction ``F_dr,ext`` (5-10% for eta 1.3-1.5) a second time; the normalized lobe is pbrt-v3's
   ``SeparableBSSRDF::Sw`` (Pharr, Jakob, Humphreys 2016, sec. 11.4.1; d'Eon and Irving 2011).
5. **Camera**: a pinhole camera ray cast against the mesh; each hit's UV (barycentric
   interpolation of the atlas UVs) is looked up in the texel grid by bilinear interpolation over
   valid texels only (gutters never leak in).

The lights are :mod:`torchsss.render.lights`, the camera :mod:`torchsss.render.camera`, the
model in onnxruntime :mod:`torchsss.render.runtime`; this module holds the chain that joins them
(:func:`illuminate`, :func:`entering_flux`, :func:`view`, :func:`render`, :func:`relight`) and the
image writing.

Everything here is numpy + trimesh + onnxruntime; torch is used only for the Fresnel functions of
:mod:`torchsss.physics.optics` (plain tensor math), never to run the model. Imports
``torchsss.physics``, ``torchsss.geometry``, ``torchsss.io`` and the other render modules; never
``torchsss.demo`` or ``torchsss.cli``.
"""

from __future__ import annotations

import math
import time
import weakref
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from torchsss.render.camera import Camera, CameraView
from torchsss.render.lights import Illumination, LaserSpot, PointLight, ProjectedPattern, SpotLight
from torchsss.render.vectors import RelightError, look_at_frame, per_channel, unit_vector, vec3

__all__ = [
    "scene_mesh",
    "atlas_bounds",
    "illuminate",
    "entering_flux",
    "flux_summary",
    "exit_radiance_factor",
    "default_camera",
    "default_light_position",
    "view",
    "render",
    "rel_l2",
    "orbit",
    "load_atlas_for_mesh",
    "relight",
    "to_display",
    "write_gif",
]

_EPS_REL = 1e-4  # shadow-ray origin offset, relative to the bounding-box diagonal


def _plain(v):
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (tuple, list)):
        return [_plain(x) for x in v]
    if isinstance(v, np.generic):
        return v.item()
    return v


def _light_dict(light) -> dict:
    d = asdict(light)
    if isinstance(light, ProjectedPattern):
        d["pattern"] = f"array{tuple(np.shape(light.pattern))}"
    return {k: _plain(v) for k, v in d.items()}


# ---------------------------------------------------------------------------------------------
# geometry


def scene_mesh(atlas):
    """The atlas's welded mesh as a ``trimesh.Trimesh`` (same face order as ``atlas.faces``), for
    ray casting; embree is used when installed."""
    import trimesh

    return trimesh.Trimesh(np.asarray(atlas.mesh_vertices, np.float64),
                           np.asarray(atlas.mesh_faces, np.int64), process=False)


def _first_hit_distance(scene, origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Distance along each ray to its first hit (``inf`` for none)."""
    t = np.full(len(origins), np.inf)
    if len(origins) == 0:
        return t
    loc, ray, _ = scene.ray.intersects_location(origins, dirs, multiple_hits=False)
    if len(ray):
        t[ray] = np.einsum("nd,nd->n", loc - origins[ray], dirs[ray])
    return t


def atlas_bounds(atlas) -> tuple[np.ndarray, float]:
    """Centre (3,) [mm] and diagonal [mm] of the bounding box of the atlas's mesh."""
    v = np.asarray(atlas.mesh_vertices, np.float64)
    lo, hi = v.min(0), v.max(0)
    return 0.5 * (lo + hi), float(np.linalg.norm(hi - lo))



# ---------------------------------------------------------------------------------------------
# texel footprints: each texel's square in the atlas, sampled on the surface it covers

_BASE_RATE = 2       # sub-samples per texel side for point, spot and projector lights
_FINE_RATE = 16      # ... where those differ within a texel (shadow, cone and pattern edges)
_LASER_RATE = 8      # laser: at least this many, and a sub-pitch <= 0.4 w
_MAX_RATE = 256      # ... up to this many
_EDGE_SPREAD = 0.25  # refine a texel whose samples differ by more than this fraction
_LASER_REACH = 4.0   # the Gaussian beam is cut at this many radii w (exp(-32) beyond)
_FOOTPRINTS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


class _Footprints:
    """Per-atlas geometry for sampling texel footprints (built once per atlas, cached).

    Texel-space coordinates are ``x = u W`` (columns), ``y = (1 - v) H`` (rows); texel
    ``(i, j)`` is the square ``[j, j + 1] x [i, i + 1]``. Squares to sample: the valid texels and
    the invalid ones 8-adjacent to them (the strip between a chart's outer texel squares and its
    edge: their surface goes to the nearest valid texel of the same chart, as the atlas gives that
    strip's area to the chart's border texels).
    """

    def __init__(self, atlas):
        H, W = atlas.mask.shape
        self.H, self.W = H, W
        faces = np.asarray(atlas.faces, np.int64)
        uv = np.asarray(atlas.uv, np.float64)
        px = np.stack([uv[:, 0] * W, (1.0 - uv[:, 1]) * H], 1)[faces]  # (F, 3, 2)
        mm = np.asarray(atlas.vertices, np.float64)[faces]  # (F, 3, 3)
        e2 = np.stack([px[:, 1] - px[:, 0], px[:, 2] - px[:, 0]], 2)  # (F, 2, 2) columns
        det = e2[:, 0, 0] * e2[:, 1, 1] - e2[:, 0, 1] * e2[:, 1, 0]
        ok = np.abs(det) > 1e-14
        inv = np.zeros_like(e2)
        d = np.where(ok, det, 1.0)
        inv[:, 0, 0], inv[:, 1, 1] = e2[:, 1, 1] / d, e2[:, 0, 0] / d
        inv[:, 0, 1], inv[:, 1, 0] = -e2[:, 0, 1] / d, -e2[:, 1, 0] / d
        e3 = np.stack([mm[:, 1] - mm[:, 0], mm[:, 2] - mm[:, 0]], 2)  # (F, 3, 2)
        jac = e3 @ inv  # (F, 3, 2): d(3D point) / d(texel coordinates) [mm per texel]
        cr = np.cross(e3[..., 0], e3[..., 1])
        a3 = 0.5 * np.linalg.norm(cr, axis=1)
        # 3D area per texel^2 of each face, its largest stretch and its geometric normal
        self.ratio = np.where(ok, a3 / np.maximum(0.5 * np.abs(det), 1e-300), 0.0)
        self.pitch = np.where(ok, np.linalg.svd(jac, compute_uv=False)[:, 0], 0.0)
        self.normal = cr / np.maximum(2 * a3, 1e-300)[:, None]
        self.origin, self.inv, self.mm, self.ok = px[:, 0], inv, mm, ok
        self.face_chart = np.asarray(atlas.face_chart, np.int64)
        # (square, face) pairs whose boxes overlap, sorted by square
        lo = np.floor(px.min(1)).astype(np.int64)
        hi = np.floor(px.max(1)).astype(np.int64)
        lo = np.clip(lo, 0, [W - 1, H - 1])
        hi = np.clip(hi, 0, [W - 1, H - 1])
        nx, ny = hi[:, 0] - lo[:, 0] + 1, hi[:, 1] - lo[:, 1] + 1
        cnt = np.where(ok, nx * ny, 0)
        f = np.repeat(np.arange(len(faces)), cnt)
        k = np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        sq = (lo[f, 1] + k // nx[f]) * W + lo[f, 0] + k % nx[f]
        order = np.argsort(sq, kind="stable")
        self.pair_sq, self.pair_face = sq[order], f[order]
        mask = np.asarray(atlas.mask, bool)
        self.squares = np.flatnonzero(_dilate(mask).reshape(-1))
        self.mask = mask.reshape(-1)
        self.chart = np.asarray(atlas.chart_id, np.int64).reshape(-1)
        self.area = np.asarray(atlas.area_mm2, np.float64).reshape(-1)

    def _lattice(self, squares: np.ndarray, S: int):
        """The ``S x S`` midpoint lattice points of texel squares ``squares`` that lie in a face:
        ``(square, face, point (N, 2) in texel space, barycentrics (N, 3))``."""
        W = self.W
        lo = np.searchsorted(self.pair_sq, squares, "left")
        hi = np.searchsorted(self.pair_sq, squares, "right")
        n_c = hi - lo
        q = np.repeat(np.arange(len(squares)), n_c)
        pf = self.pair_face[np.repeat(lo, n_c) + np.arange(int(n_c.sum()))
                            - np.repeat(np.cumsum(n_c) - n_c, n_c)]
        t = (np.arange(S) + 0.5) / S
        oy, ox = (a.reshape(-1) for a in np.meshgrid(t, t, indexing="ij"))
        sub = np.tile(np.arange(S * S), len(q))
        qq, ff = np.repeat(q, S * S), np.repeat(pf, S * S)
        sqq = squares[qq]
        p = np.stack([sqq % W + ox[sub], sqq // W + oy[sub]], 1)
        # barycentric coordinates of p in its candidate face (texel space)
        lam12 = np.einsum("nij,nj->ni", self.inv[ff], p - self.origin[ff])
        lam = np.concatenate([1.0 - lam12.sum(1, keepdims=True), lam12], 1)
        score = lam.min(1)
        keep = score >= -1e-9
        qq, ff, sub, p, lam, score = qq[keep], ff[keep], sub[keep], p[keep], lam[keep], score[keep]
        # a point on an edge shared by two faces goes to the one it lies deeper in
        key = qq * (S * S) + sub
        order = np.lexsort((-score, key))
        first = order[np.r_[True, key[order][1:] != key[order][:-1]]] if len(order) else order
        return squares[qq[first]], ff[first], p[first], np.clip(lam[first], 0.0, 1.0)

    def samples(self, squares: np.ndarray, S: int) -> dict:
        """The ``S x S`` midpoint sub-samples of texel squares ``squares`` (flat indices) that
        lie on the surface: ``sq`` (the square), ``texel`` (the valid texel it counts for),
        ``x`` (N, 3) [mm], ``n`` (N, 3) geometric normal, ``a`` (N,) surface area [mm^2] (its
        face's area per texel^2 over ``S^2``: a lattice point's share of the surface; sharing
        each face's exact area among its points instead converges more slowly for a spot)."""
        H, W = self.H, self.W
        squares = np.unique(np.asarray(squares, np.int64))
        sq, ff, p, lam = self._lattice(squares, S)
        a = self.ratio[ff] / (S * S)
        texel = np.where(self.mask[sq], sq, -1)
        # a point in an invalid square: the nearest valid texel of the same chart around it
        out = np.flatnonzero(texel < 0)
        if len(out):
            i0, j0 = sq[out] // W, sq[out] % W
            best = np.full(len(out), np.inf)
            chart = self.face_chart[ff[out]]
            for di in (-1, 0, 1):
                for dj in (-1, 0, 1):
                    i, j = i0 + di, j0 + dj
                    inb = (i >= 0) & (i < H) & (j >= 0) & (j < W)
                    nb = np.clip(i, 0, H - 1) * W + np.clip(j, 0, W - 1)
                    good = inb & self.mask[nb] & (self.chart[nb] == chart)
                    dist = (p[out, 0] - j - 0.5) ** 2 + (p[out, 1] - i - 0.5) ** 2
                    better = good & (dist < best)
                    best = np.where(better, dist, best)
                    texel[out[better]] = nb[better]
        ok = texel >= 0
        ff = ff[ok]
        x = np.einsum("nk,nkd->nd", lam[ok], self.mm[ff])
        return {"sq": sq[ok], "texel": texel[ok], "x": x, "n": self.normal[ff], "a": a[ok],
                "pitch": self.pitch[ff]}


def _dilate(m: np.ndarray) -> np.ndarray:
    """``(H, W)`` bool grown by one texel (8-neighbourhood)."""
    H, W = m.shape
    g = np.zeros((H + 2, W + 2), bool)
    for di in range(3):
        for dj in range(3):
            g[di:di + H, dj:dj + W] |= m
    return g[1:-1, 1:-1]


def _footprints(atlas) -> _Footprints:
    try:
        fp = _FOOTPRINTS.get(atlas)
    except TypeError:  # not weak-referenceable
        return _Footprints(atlas)
    if fp is None:
        fp = _Footprints(atlas)
        _FOOTPRINTS[atlas] = fp
    return fp


def _check_outside(fn: str, name: str, pos: np.ndarray, scene) -> None:
    """A light must not sit inside a closed mesh (it would light the inside of the surface)."""
    if scene is None or not scene.is_watertight:
        return
    lo, hi = scene.bounds
    if not ((pos > lo).all() and (pos < hi).all()):
        return
    if bool(scene.contains(pos[None])[0]):
        raise RelightError(f"{fn}(): {name} must lie outside the object; got "
                           f"({pos[0]:g}, {pos[1]:g}, {pos[2]:g}) mm, inside the mesh")


class _Light:
    """One light checked once, evaluated at any surface points: the irradiance on the surface
    ``E_s = E_perp cos(theta_i) V`` (C, N) [W mm^-2] and ``cos(theta_i)`` (N,)."""

    def __init__(self, fn: str, light, C: int, scene, eps: float, shadows: bool):
        self.light, self.C, self.scene, self.eps, self.shadows = light, C, scene, eps, shadows
        if isinstance(light, LaserSpot):
            self.o = vec3(fn, "origin_mm", light.origin_mm)
            self.d = unit_vector(fn, "direction", light.direction)
            self.P = per_channel(fn, "power_w", light.power_w, C)
            self.w = float(light.radius_mm)
            if not (math.isfinite(self.w) and self.w > 0):
                raise RelightError(f"{fn}(): radius_mm must be > 0; got {light.radius_mm!r}")
            _check_outside(fn, "origin_mm", self.o, scene)
            return
        if not isinstance(light, (PointLight, SpotLight, ProjectedPattern)):
            raise RelightError(f"{fn}(): light must be a PointLight, SpotLight, LaserSpot or "
                               f"ProjectedPattern; got {type(light).__name__}")
        self.pos = vec3(fn, "position_mm", light.position_mm)
        self.I0 = per_channel(fn, "intensity_w_sr", light.intensity_w_sr, C)
        if isinstance(light, SpotLight):
            self.axis = unit_vector(fn, "direction", light.direction)
            self.cone, self.soft = math.radians(light.cone_deg), math.radians(light.falloff_deg)
            if not (0 < self.cone < math.pi and 0 <= self.soft <= self.cone):
                raise RelightError(f"{fn}(): cone_deg must be in (0, 180) and falloff_deg in "
                                   f"[0, cone_deg]; got {light.cone_deg}, {light.falloff_deg}")
        elif isinstance(light, ProjectedPattern):
            _pattern_gain(fn, light, self.pos[None] + 1.0, C)  # checks the pattern once
        _check_outside(fn, "position_mm", self.pos, scene)
        self.fn = fn

    def __call__(self, x: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        C = self.C
        if isinstance(self.light, LaserSpot):
            rel = x - self.o
            along = rel @ self.d
            rho2 = np.maximum(np.einsum("nd,nd->n", rel, rel) - along**2, 0.0)
            l_dir = np.broadcast_to(-self.d, x.shape)
            cos = n @ -self.d
            # Gaussian beam: E_perp = 2 P / (pi w^2) exp(-2 rho^2 / w^2), cut at 4 w
            lit = (along > 0) & (rho2 < (_LASER_REACH * self.w) ** 2) & (cos > 0)
            e_perp = np.zeros((C, len(x)))
            prof = np.exp(-2.0 * rho2[lit] / self.w**2) * 2.0 / (math.pi * self.w**2)
            e_perp[:, lit] = self.P[:, None] * prof[None]
            d_light = along  # the beam starts at its origin's plane
        else:
            to_l = self.pos - x
            d_light = np.linalg.norm(to_l, axis=1)
            l_dir = to_l / np.maximum(d_light, 1e-300)[:, None]
            cos = np.einsum("nd,nd->n", n, l_dir)
            gain = np.ones((1, len(x)))
            if isinstance(self.light, SpotLight):
                ang = np.arccos(np.clip(-l_dir @ self.axis, -1.0, 1.0))
                t = np.clip((self.cone - ang) / max(self.soft, 1e-12), 0.0, 1.0)
                gain = (t * t * (3 - 2 * t))[None]  # smoothstep edge
            elif isinstance(self.light, ProjectedPattern):
                gain = _pattern_gain(self.fn, self.light, x, C)[0]
            # point source: E_perp = I(omega) / d^2
            e_perp = self.I0[:, None] * gain / np.maximum(d_light, 1e-12)[None] ** 2
            lit = (cos > 0) & (gain.max(0) > 0)
        if self.shadows and lit.any():
            idx = np.flatnonzero(lit)
            eps = self.eps
            t = _first_hit_distance(self.scene, x[idx] + eps * l_dir[idx],
                                    np.ascontiguousarray(l_dir[idx]))
            lit = lit.copy()
            lit[idx[t < (d_light[idx] - 2 * eps)]] = False
        cos_lit = np.where(lit, np.clip(cos, 0.0, 1.0), 0.0)
        return e_perp * cos_lit[None], cos_lit


def _sample_rates(fp: _Footprints, ev: _Light, squares: np.ndarray) -> tuple[int, int]:
    """Sub-samples per texel side: first pass, and the texels refined after it."""
    near = np.isin(fp.pair_sq, squares)
    pitch = float(fp.pitch[fp.pair_face[near]].max()) if near.any() else 1.0
    if isinstance(ev.light, LaserSpot):
        # midpoint rule on a Gaussian of std w / 2: a sub-pitch of 0.4 w is exact to 1e-6 on
        # one plane; 8 per side at least, as a lattice point carries its face's area per
        # texel^2 and faces split a texel's points unevenly (+1.2% at 2 per side on the sphere)
        s = int(min(_MAX_RATE, max(_LASER_RATE, math.ceil(pitch / (0.4 * ev.w)))))
        return s, s
    return _BASE_RATE, _FINE_RATE


def _pattern_rate(ev: _Light, x: np.ndarray, pitch: float) -> int:
    """Sub-samples per texel side that put two on each projector pixel at the nearest of the
    points ``x`` (N, 3) [mm]."""
    pat = np.asarray(ev.light.pattern)
    px_rad = 2 * math.tan(math.radians(ev.light.fov_deg) / 2) / pat.shape[-1]
    dmin = float(np.linalg.norm(x - ev.pos, axis=1).min())
    return int(min(32, max(_FINE_RATE, math.ceil(2 * pitch / max(dmin * px_rad, 1e-12)))))


def illuminate(atlas, light, channels: int, *, scene=None, shadows: bool = True) -> Illumination:
    """Irradiance on every valid texel of ``atlas`` from one light, integrated over each
    texel's footprint.

    Each texel's square in the atlas is sampled on the surface it covers (midpoint rule on an
    ``S x S`` grid in texel space, each sample on its own face with that face's geometric
    normal and area; the sliver between a chart's outer texel squares and its edge counts for
    the nearest texel of the chart): a texel's irradiance is the flux on its footprint over
    its atlas area ``A_t``, ``E_t = sum_s a_s E_s / A_t``, so ``A_t E_t`` is the flux on the
    texel's surface and ``sum_t A_t E_t`` the flux on the whole surface, whatever the size of
    the spot (under even light ``E_t`` differs from ``E`` by the ratio of the footprint's area
    to ``A_t``: at a chart's border ``A_t`` is a share of the chart's area). ``S``: a laser of
    ``1/e^2`` radius ``w`` gets at least 8 per side and a sub-pitch of at most ``0.4 w`` (up
    to 256 per side) on the texels within ``4 w`` of its axis; other lights get 2 per side,
    refined to 16 (with their neighbours) where those differ by more than 25% or a lit / unlit
    boundary passes (shadow, cone and pattern edges, a light close to the surface), a
    projector to two samples per pattern pixel where its pixels are smaller (at most 32).

    Args:
        atlas: :class:`torchsss.geometry.atlas.Atlas`.
        light: :class:`PointLight`, :class:`SpotLight`, :class:`LaserSpot` or
            :class:`ProjectedPattern`; a light inside the (closed) mesh is an error.
        channels: number of spectral channels ``C``.
        scene: the ray-casting mesh (default :func:`scene_mesh`; pass one to reuse it).
        shadows: cast shadow rays (``False``: every front-facing sample is lit).

    Returns:
        :class:`Illumination` (with its ``samples``, for :func:`entering_flux`).
    """
    fn = "illuminate"
    H, W = atlas.mask.shape
    C = int(channels)
    scene = scene_mesh(atlas) if scene is None else scene
    eps = _EPS_REL * atlas_bounds(atlas)[1]
    ev = _Light(fn, light, C, scene, eps, shadows)
    fp = _footprints(atlas)
    squares = fp.squares
    sel = None
    if isinstance(light, LaserSpot):
        # only the texels within reach of the beam (and their neighbours' slivers)
        vi = atlas.valid_index
        x = np.asarray(atlas.position, np.float64).reshape(-1, 3)[vi]
        rel = x - ev.o
        along = rel @ ev.d
        rho2 = np.einsum("nd,nd->n", rel, rel) - along**2
        reach = _LASER_REACH * ev.w + 2.0 * float(fp.pitch[fp.ok].max(initial=0.0))
        sel = np.zeros(H * W, bool)
        sel[vi[(rho2 < reach**2) & (along > -reach)]] = True
        squares = np.flatnonzero(_dilate(sel.reshape(H, W)).reshape(-1) & np.isin(
            np.arange(H * W), fp.squares))
    s1, s2 = _sample_rates(fp, ev, squares)
    smp = fp.samples(squares, s1)
    e, cos = ev(smp["x"], smp["n"])
    if s2 > s1 and len(e[0]):
        # refine the squares whose samples differ (edges), and under a projector whose pixels
        # are finer than the first pass, every lit square
        tot = e.sum(0)
        k = np.searchsorted(squares, smp["sq"])
        hi = np.zeros(len(squares))
        lo = np.full(len(squares), np.inf)
        np.maximum.at(hi, k, tot)
        np.minimum.at(lo, k, tot)
        # ... and, as an edge can cross a texel between its first samples, the squares around
        # them and around every lit / unlit boundary
        grid = np.zeros((2, H * W), bool)
        grid[0, squares] = hi - lo > _EDGE_SPREAD * hi
        grid[1, squares] = hi > 0
        lit_sq = grid[1].reshape(H, W)
        edge = _dilate(lit_sq) & _dilate(~lit_sq)
        redo = _dilate(grid[0].reshape(H, W) | edge).reshape(-1)[squares]
        if isinstance(light, ProjectedPattern) and (hi > 0).any():
            lit_x = smp["x"][tot > 0]
            s2 = _pattern_rate(ev, lit_x, float(smp["pitch"].max()))
            pat_px = np.linalg.norm(lit_x - ev.pos, axis=1).min() * 2 * math.tan(
                math.radians(light.fov_deg) / 2) / np.asarray(light.pattern).shape[-1]
            if pat_px < 2.0 * float(smp["pitch"].max()) / s1:
                redo |= hi > 0
        if redo.any():
            keep = ~redo[k]
            fine = fp.samples(squares[redo], s2)
            e2, cos2 = ev(fine["x"], fine["n"])
            smp = {key: np.concatenate([smp[key][keep], fine[key]]) for key in smp}
            e, cos = np.concatenate([e[:, keep], e2], 1), np.concatenate([cos[keep], cos2])
    texel, a = smp["texel"], smp["a"]
    if sel is not None:  # a sliver counted for a texel out of the beam's reach: not sampled
        ok = sel[texel]
        texel, a, e, cos = texel[ok], a[ok], e[:, ok], cos[ok]
    # the flux on each texel's footprint over its atlas area: E_t = sum_s a_s E_s / A_t (the
    # atlas's A_t at a chart's border is its share of the chart's area, not its footprint's:
    # dividing by the samples' own area instead would scale the flux of a small spot there)
    a_t = np.asarray(atlas.area_mm2, np.float64).reshape(-1)
    a_t = np.where(a_t > 0, a_t, np.bincount(texel, a, H * W))
    wgt = e * (a / np.where(a_t > 0, a_t, 1.0)[texel])[None]
    lit = e.sum(0) > 0
    texel, wgt, cos = texel[lit], wgt[:, lit], cos[lit]
    irr = np.stack([np.bincount(texel, wgt[c], H * W) for c in range(C)])
    wsum = wgt.sum(0)
    tot = np.bincount(texel, wsum, H * W)
    cos_map = np.where(tot > 0, np.bincount(texel, wsum * cos, H * W) / np.where(
        tot > 0, tot, 1.0), 0.0)
    return Illumination(irr.reshape(C, H, W).astype(np.float32),
                        cos_map.reshape(H, W).astype(np.float32), samples=(texel, wgt, cos))


def _pattern_gain(fn: str, light: ProjectedPattern, x: np.ndarray, C: int):
    pat = np.asarray(light.pattern, np.float64)
    if pat.ndim == 2:
        pat = pat[None]
    if pat.ndim != 3 or pat.shape[0] not in (1, C) or not np.isfinite(pat).all():
        raise RelightError(f"{fn}(): pattern must be (h, w) or ({C}, h, w) finite values; got "
                           f"shape {pat.shape}")
    pos = vec3(fn, "position_mm", light.position_mm)
    f, r, u = look_at_frame(fn, pos, vec3(fn, "look_at_mm", light.look_at_mm), light.up)
    h, w = pat.shape[1:]
    rel = x - pos
    z = rel @ f
    tan_h = math.tan(math.radians(light.fov_deg) / 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        sx = (rel @ r) / z / tan_h  # in [-1, 1] across the width
        sy = (rel @ u) / z / (tan_h * h / w)
    inside = (z > 0) & (np.abs(sx) < 1) & (np.abs(sy) < 1)
    col = np.clip(((sx + 1) / 2 * w).astype(np.int64, copy=False), 0, w - 1)
    row = np.clip(((1 - sy) / 2 * h).astype(np.int64, copy=False), 0, h - 1)
    g = np.zeros((C, len(x)))
    vals = pat[:, row[inside], col[inside]]
    g[:, inside] = np.broadcast_to(vals, (C, int(inside.sum())))
    return g, inside


def entering_flux(illum: Illumination, area_mm2, eta: float) -> np.ndarray:
    """The model's input: flux entering per texel ``Phi = A int F_t(cos theta_i, eta) E_s``
    [W], the Fresnel transmittance taken at each footprint sample of :func:`illuminate` (with no
    samples: ``E_s F_t(cos_i) A`` per texel).

    Args:
        illum: from :func:`illuminate`.
        area_mm2: ``(H, W)`` texel areas [mm^2] (``atlas.area_mm2``).
        eta: the object's index of refraction.

    Returns:
        ``(C, H, W)`` float32.
    """
    import torch

    from torchsss.physics.optics import fresnel_transmittance

    area = np.asarray(area_mm2, np.float64)
    if illum.samples is None:
        ft = fresnel_transmittance(torch.from_numpy(np.asarray(illum.cos_i, np.float64)),
                                   float(eta)).numpy()
        return (illum.irradiance * ft[None] * area[None]).astype(np.float32)
    texel, wgt, cos = illum.samples
    C, H, W = illum.irradiance.shape
    ft = fresnel_transmittance(torch.from_numpy(np.asarray(cos, np.float64)), float(eta)).numpy()
    out = np.stack([np.bincount(texel, wgt[c] * ft, H * W) for c in range(C)])
    return (out.reshape(C, H, W) * area[None]).astype(np.float32)


def flux_summary(result: dict) -> str:
    """``"flux entering L635nm 0.972 mW, L532nm 0.972 mW, L476nm 0.972 mW"``: the entering flux
    of a :func:`relight` result per channel (channels are never added: each is its own
    wavelength's power)."""
    names = result.get("channels") or [f"c{i}" for i in range(len(result["flux_entering_w"]))]
    parts = []
    for name, w in zip(names, result["flux_entering_w"], strict=False):
        for unit, f in (("W", 1.0), ("mW", 1e3), ("uW", 1e6), ("nW", 1e9)):
            if abs(w) * f >= 0.1 or unit == "nW":
                break
        parts.append(f"{name} {w * f:.4g} {unit}")
    return "flux entering " + ", ".join(parts)


def exit_radiance_factor(cos_o, eta: float) -> np.ndarray:
    """``F_t(cos theta_o, eta) / (pi (1 - F_dr,ext(eta)))`` [sr^-1]: radiance per unit radiant
    exitance in direction ``theta_o`` (see the module docstring); integrates to 1 over the
    hemisphere with weight ``cos theta_o``."""
    import torch

    from torchsss.physics.optics import fresnel_moment, fresnel_transmittance

    c = torch.as_tensor(np.clip(np.asarray(cos_o, np.float64), 0.0, 1.0))
    f_dr_ext = float(2.0 * fresnel_moment(torch.tensor(float(eta), dtype=torch.float64), 1,
                                          internal=False))
    return (fresnel_transmittance(c, float(eta)).numpy() / (math.pi * (1.0 - f_dr_ext)))


# ---------------------------------------------------------------------------------------------
# camera view


def default_light_position(atlas, azimuth_deg: float = -60.0, elevation_deg: float = 40.0,
                           distance: float = 2.0) -> np.ndarray:
    """A position ``distance`` bounding-box diagonals from the object's centre, at the given
    azimuth (about +z, from +x) and elevation [degrees]."""
    c, diag = atlas_bounds(atlas)
    a, e = math.radians(azimuth_deg), math.radians(elevation_deg)
    return c + distance * diag * np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a),
                                           math.sin(e)])


def default_camera(atlas, width_px: int = 256, height_px: int = 256, *,
                   azimuth_deg: float = -70.0, elevation_deg: float = 30.0) -> Camera:
    """A camera looking at the object's centre, framing its bounding sphere."""
    c, diag = atlas_bounds(atlas)
    fov = 30.0
    radius = float(np.linalg.norm(np.asarray(atlas.mesh_vertices) - c, axis=1).max())
    dist = radius / math.sin(math.radians(fov) / 2) * 1.08
    eye = default_light_position(atlas, azimuth_deg, elevation_deg, dist / diag)
    return Camera(tuple(float(v) for v in eye), tuple(float(v) for v in c), fov, int(width_px),
                  int(height_px))


def view(atlas, camera: Camera, *, scene=None) -> CameraView:
    """Ray cast ``camera`` against the atlas's mesh and map the hits to texels."""
    import trimesh

    scene = scene_mesh(atlas) if scene is None else scene
    o, d = camera.rays()
    loc, ray, tri = scene.ray.intersects_location(o, d, multiple_hits=False)
    h, w = int(camera.height_px), int(camera.width_px)
    H, W = atlas.mask.shape
    faces = np.asarray(atlas.faces)
    bary = trimesh.triangles.points_to_barycentric(
        np.asarray(atlas.vertices, np.float64)[faces[tri]], loc)
    uv = np.einsum("nk,nkd->nd", bary, np.asarray(atlas.uv, np.float64)[faces[tri]])
    # texel (i, j) centre at u = (j + 0.5) / W, v = 1 - (i + 0.5) / H
    fx = uv[:, 0] * W - 0.5
    fy = (1.0 - uv[:, 1]) * H - 0.5
    j0, i0 = np.floor(fx).astype(np.int64), np.floor(fy).astype(np.int64)
    ax, ay = fx - j0, fy - i0
    ii = np.stack([i0, i0, i0 + 1, i0 + 1], 1)
    jj = np.stack([j0, j0 + 1, j0, j0 + 1], 1)
    wt = np.stack([(1 - ay) * (1 - ax), (1 - ay) * ax, ay * (1 - ax), ay * ax], 1)
    inb = (ii >= 0) & (ii < H) & (jj >= 0) & (jj < W)
    ii, jj = np.clip(ii, 0, H - 1), np.clip(jj, 0, W - 1)
    wt = wt * inb * np.asarray(atlas.mask)[ii, jj]
    s = wt.sum(1, keepdims=True)
    wt = np.where(s > 0, wt / np.where(s > 0, s, 1.0), 0.0)
    # shading normal: the smooth vertex normals of the welded mesh
    vn = np.asarray(scene.vertex_normals, np.float64)
    nrm = np.einsum("nk,nkd->nd", bary, vn[np.asarray(scene.faces)[tri]])
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-300)
    cos_o = np.clip(-np.einsum("nd,nd->n", nrm, d[ray]), 0.0, 1.0)
    hit = np.zeros(h * w, bool)
    hit[ray] = True
    order = np.argsort(ray)  # pixel order
    return CameraView(hit=hit.reshape(h, w), texel=(ii * W + jj)[order],
                      weight=wt[order].astype(np.float32), cos_o=cos_o[order].astype(np.float32),
                      camera=camera)


def render(cv: CameraView, exitance: np.ndarray, eta: float) -> np.ndarray:
    """Radiance image of an exitance texture ``(C, H, W)`` [W mm^-2] (or ``(B, C, H, W)``) seen
    by a :class:`CameraView`: ``(C, h, w)`` (or ``(B, C, h, w)``) [W mm^-2 sr^-1], 0 off the
    object."""
    ex = np.asarray(exitance, np.float32)
    batched = ex.ndim == 4
    ex = ex if batched else ex[None]
    flat = ex.reshape(*ex.shape[:2], -1)
    samp = (flat[..., cv.texel] * cv.weight).sum(-1)  # (B, C, N_hit)
    samp = samp * exit_radiance_factor(cv.cos_o, eta).astype(np.float32)
    h, w = cv.hit.shape
    img = np.zeros((*ex.shape[:2], h * w), np.float32)
    img[..., cv.hit.reshape(-1)] = samp
    img = img.reshape(*ex.shape[:2], h, w)
    return img if batched else img[0]


def rel_l2(x, ref, mask=None) -> float:
    """``||x - ref||_2 / ||ref||_2`` over ``mask`` (last two axes; all when None)."""
    a, r = np.asarray(x, np.float64), np.asarray(ref, np.float64)
    if mask is not None:
        m = np.broadcast_to(np.asarray(mask, bool), a.shape)
        a, r = a[m], r[m]
    nr = float(np.linalg.norm(r))
    return float(np.linalg.norm(a - r)) / nr if nr > 0 else float(np.linalg.norm(a - r))


# ---------------------------------------------------------------------------------------------
# display


def to_display(img: np.ndarray, scale: float | None = None) -> tuple[np.ndarray, float]:
    """Tone map ``(C, h, w)`` (C = 3 shown as RGB, otherwise channel mean as grey) or a batch
    ``(B, C, h, w)`` with one scale to 8-bit ``(..., h, w, 3)`` sRGB.

    ``scale`` divides the linear values before the Reinhard curve ``2x / (1 + x)`` (default:
    the 99.5th percentile of the positive values over everything). Returns ``(uint8, scale)``.
    """
    from torchsss.io.exr import tone_map

    a = np.asarray(img, np.float64)
    if a.shape[-3] != 3:
        a = np.repeat(a.mean(axis=-3, keepdims=True), 3, axis=-3)
    if scale is None:
        pos = a[a > 0]
        scale = float(np.percentile(pos, 99.5)) if pos.size else 1.0
    y = tone_map(a / scale, auto=False)
    y = np.where(y <= 0.0031308, 12.92 * y, 1.055 * np.power(np.maximum(y, 0), 1 / 2.4) - 0.055)
    out = np.clip(np.round(np.nan_to_num(y) * 255), 0, 255).astype(np.uint8)
    return np.moveaxis(out, -3, -1), scale


def write_gif(path, frames_u8: np.ndarray, fps: float = 10.0) -> None:
    """Write ``(N, h, w, 3)`` uint8 frames as a looping GIF (atomically)."""
    from PIL import Image

    from torchsss.io.files import atomic_write

    ims = [Image.fromarray(np.ascontiguousarray(f)) for f in frames_u8]
    with atomic_write(path, "wb") as fh:
        ims[0].save(fh, format="GIF", save_all=True, append_images=ims[1:],
                    duration=int(round(1000 / fps)), loop=0)


# ---------------------------------------------------------------------------------------------
# the whole chain


def _rotate_z(v, angle: float, center) -> tuple:
    c, s = math.cos(angle), math.sin(angle)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return tuple(R @ (np.asarray(v, np.float64) - center) + center)


def orbit(light, atlas, n_frames: int) -> list:
    """``n_frames`` copies of ``light`` turned about the vertical (z) axis through the object's
    centre, one full turn (positions and directions rotate together)."""
    c, _ = atlas_bounds(atlas)
    out = []
    for k in range(int(n_frames)):
        a = 2 * math.pi * k / n_frames
        if isinstance(light, LaserSpot):
            out.append(replace(light, origin_mm=_rotate_z(light.origin_mm, a, c),
                               direction=_rotate_z(light.direction, a, np.zeros(3))))
        elif isinstance(light, SpotLight):
            out.append(replace(light, position_mm=_rotate_z(light.position_mm, a, c),
                               direction=_rotate_z(light.direction, a, np.zeros(3))))
        elif isinstance(light, ProjectedPattern):
            out.append(replace(light, position_mm=_rotate_z(light.position_mm, a, c),
                               look_at_mm=_rotate_z(light.look_at_mm, a, c)))
        else:
            out.append(replace(light, position_mm=_rotate_z(light.position_mm, a, c)))
    return out


def load_atlas_for_mesh(mesh_path, atlas_path=None, texture_size=None):
    """The texel grid for a mesh: ``atlas_path``, else ``atlas.npz`` next to the mesh, else
    the mesh's own UVs rasterized at ``texture_size`` (square only)."""
    from torchsss.geometry.atlas import Atlas, build_atlas

    fn = "load_atlas_for_mesh"
    mesh_path = Path(mesh_path)
    if not mesh_path.is_file():
        raise RelightError(f"{fn}(): mesh must name an existing file; got {str(mesh_path)!r}")
    if atlas_path is None and (mesh_path.parent / "atlas.npz").is_file():
        atlas_path = mesh_path.parent / "atlas.npz"
    if atlas_path is not None:
        return Atlas.load(atlas_path)
    if texture_size is None or texture_size[0] != texture_size[1]:
        raise RelightError(f"{fn}(): no atlas.npz next to {str(mesh_path)!r}; pass the atlas "
                           f"(--atlas) for texture size {texture_size}")
    from torchsss.geometry.mesh import load_mesh

    mesh, _ = load_mesh(mesh_path)
    if getattr(getattr(mesh, "visual", None), "uv", None) is None:
        raise RelightError(f"{fn}(): mesh {str(mesh_path)!r} must carry UVs (or pass --atlas); "
                           f"it has none")
    return build_atlas(mesh, texels_per_mm=1.0, resolution=int(texture_size[0]))


def relight(model, atlas, light, out_dir, *, camera: Camera | None = None,
            eta: float | None = None, frames: int = 0, fps: float = 8.0, truth=None,
            shadows: bool = True, prefix: str = "", progress=None) -> dict:
    """Relight one object with one light and write the images.

    Args:
        model: :class:`OnnxTransfer` (or any callable ``(B, C, H, W)`` flux -> exitance numpy).
        atlas: the object's :class:`~torchsss.geometry.atlas.Atlas` (texel grid = the model's).
        light: a light (see :func:`illuminate`).
        out_dir: folder for the outputs (created).
        camera: default :func:`default_camera`.
        eta: index of refraction for the Fresnel terms (default: the model's sidecar ``eta``).
        frames: if > 0, also write ``PREFIXorbit.gif``: the light orbiting the object in that
            many frames.
        truth: optional callable ``(C, H, W)`` flux entering -> ``(C, H, W)`` exitance (the
            ground-truth simulator); gives ``relight_rel_l2`` and the truth images.
        shadows: cast shadow rays.
        prefix: file name prefix.
        progress: optional callable ``(str)`` told about each step.

    Writes ``PREFIXflux.exr`` (model input, W), ``PREFIXexitance.exr`` (W mm^-2),
    ``PREFIXimage.exr`` (radiance, W mm^-2 sr^-1) and ``PREFIXimage.png``; with ``truth`` also
    ``PREFIXtruth_exitance.exr``, ``PREFIXtruth_image.exr/.png``, ``PREFIXerror.png``; and
    ``PREFIXrelight.json`` with the settings, totals, timings and errors.

    Returns:
        the ``relight.json`` dict.
    """
    from torchsss.io.exr import write_exr, write_png_preview
    from torchsss.io.files import write_json

    fn = "relight"
    say = progress or (lambda s: None)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    H, W = atlas.mask.shape
    ts = getattr(model, "texture_size", None)
    C = int(getattr(model, "channels", 3))
    if ts is not None and tuple(ts) != (H, W):
        raise RelightError(f"{fn}(): the model's texture size {tuple(ts)} must be the atlas's "
                           f"({H}, {W}); wrong mesh or atlas for this model")
    if eta is None:
        eta = getattr(model, "eta", None)
    if eta is None:
        raise RelightError(f"{fn}(): eta must be given (the model's sidecar has no eta)")
    eta = float(eta)
    camera = camera or default_camera(atlas)
    names = _channel_names(getattr(model, "meta", {}).get("wavelengths_nm"), C)
    timings = {}
    t0 = time.perf_counter()
    scene = scene_mesh(atlas)
    say("illuminating the texels (ray-cast shadows)")
    illum = illuminate(atlas, light, C, scene=scene, shadows=shadows)
    flux = entering_flux(illum, atlas.area_mm2, eta)
    t1 = time.perf_counter()
    say("running the model in onnxruntime")
    ex = np.asarray(model(flux[None]))[0]
    t2 = time.perf_counter()
    say("rendering the camera view")
    cv = view(atlas, camera, scene=scene)
    img = render(cv, ex, eta)
    t3 = time.perf_counter()
    timings.update(illuminate_s=t1 - t0, model_s=t2 - t1, render_s=t3 - t2)
    write_exr(out / f"{prefix}flux.exr", flux, names, attrs={"units": "W", "eta": eta})
    write_exr(out / f"{prefix}exitance.exr", ex, names, attrs={"units": "W mm^-2"})
    img_names = ["R", "G", "B"] if C == 3 else names
    write_exr(out / f"{prefix}image.exr", img, img_names, attrs={"units": "W mm^-2 sr^-1"})
    u8, scale = to_display(img)
    _write_png(out / f"{prefix}image.png", u8)
    result = {
        "light": _light_dict(light),
        "camera": {k: _plain(v) for k, v in asdict(camera).items()},
        "eta": eta,
        "channels": names,
        "texture_size": [H, W],
        "flux_entering_w": flux.reshape(C, -1).sum(1).tolist(),
        "exitance_total_w": (ex * np.asarray(atlas.area_mm2)[None]).reshape(C, -1).sum(
            1).tolist(),
        "display_scale": scale,
        "radiance_conversion": "L = B F_t(cos_o, eta) / (pi (1 - F_dr,ext(eta)))",
    }
    if truth is not None:
        say("ground truth: simulating the same illumination")
        t4 = time.perf_counter()
        ex_true = np.asarray(truth(flux), np.float32)
        timings["truth_s"] = time.perf_counter() - t4
        img_true = render(cv, ex_true, eta)
        write_exr(out / f"{prefix}truth_exitance.exr", ex_true, names, attrs={"units":
                                                                            "W mm^-2"})
        write_exr(out / f"{prefix}truth_image.exr", img_true, img_names,
                  attrs={"units": "W mm^-2 sr^-1"})
        _write_png(out / f"{prefix}truth_image.png", to_display(img_true, scale)[0])
        err = np.abs(img - img_true).sum(0) / max(float(img_true.sum(0).max()), 1e-30)
        write_png_preview(out / f"{prefix}error.png", err[None], method="clamp", auto=False,
                          srgb=False, cmap="magma")
        result["relight_rel_l2"] = rel_l2(ex, ex_true, atlas.mask)
        result["relight_image_rel_l2"] = rel_l2(img, img_true, cv.hit)
    if frames and frames > 0:
        say(f"orbit animation: {frames} frames")
        t5 = time.perf_counter()
        lights = orbit(light, atlas, frames)
        fl = np.stack([entering_flux(illuminate(atlas, lt, C, scene=scene, shadows=shadows),
                                     atlas.area_mm2, eta) for lt in lights])
        exs = np.concatenate([np.asarray(model(fl[i:i + 4])) for i in range(0, frames, 4)])
        imgs = render(cv, exs, eta)
        write_gif(out / f"{prefix}orbit.gif", to_display(imgs)[0], fps=fps)
        timings["orbit_s"] = time.perf_counter() - t5
        result["orbit_frames"] = int(frames)
    result["timings_s"] = {k: round(v, 4) for k, v in timings.items()}
    write_json(out / f"{prefix}relight.json", result)
    return result


def _channel_names(wavelengths_nm, C: int) -> list[str]:
    if wavelengths_nm and len(wavelengths_nm) == C:
        return [f"L{int(round(w))}nm" for w in wavelengths_nm]
    return [f"c{i}" for i in range(C)]


def _write_png(path, u8: np.ndarray) -> None:
    from PIL import Image

    from torchsss.io.files import atomic_write

    with atomic_write(path, "wb") as fh:
        Image.fromarray(np.ascontiguousarray(u8)).save(fh, format="PNG")

