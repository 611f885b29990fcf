"""The object on the rig: laser hits on its mesh and which texels each camera pixel sees.

- :class:`MeshScene`: the atlas's mesh (``atlas.vertices``/``faces``, mm, mesh frame) with a ray
  caster (embree through trimesh) and the map from a surface point to its texel (barycentric ->
  UV -> texel; a point whose texel centre lies off the atlas mask goes to the nearest valid
  texel, as chart borders are only partly covered).
- :func:`laser_hit`: a galvo ray (camera frame) intersected with the mesh at a turntable
  reading; a miss (``off object``) or a hit at more than ``max_incidence_deg`` from the normal
  (``grazing``) is reported by reason.
- :func:`view_operator`: what the camera sees of the texels at one table reading. Every pixel
  of the object's image is cast as ``s x s`` rays through the camera model (distortion
  included); the first hit (occlusion) gives the texel each sample sees, with the view angle
  (facing; ``max_view_deg``: grazing texels are left out). ``R[j, t]`` is the fraction of pixel
  ``j`` covered by texel ``t``: the texels' footprints projected into the image.

The texel values ``x`` an image ``y`` shows are the least-squares solution of ``R x = y`` over
the pixels that see only usable texels (:meth:`ViewOperator.estimate`): the footprint integral
of each texel with the pixels it shares with its neighbours attributed by their areas (a plain
footprint mean would mix about a fifth of each neighbour into a texel 5 pixels wide, which at
the laser hit, where neighbours differ 3-10x, is a large error). Its noise:
``Cov(x) = (R^T R)^-1 R^T diag(var y) R (R^T R)^-1``, taken as ``[(R^T R)^-1]_tt`` times the
texel's area-weighted mean pixel variance (exact where the variance is locally uniform).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from torchsss.capture.errors import CalibrationError

__all__ = ["MeshScene", "LaserHit", "laser_hit", "ViewOperator", "view_operator",
           "transform_points"]


def transform_points(T, points) -> np.ndarray:
    """``(N, 3)`` points through the 4 x 4 transform ``T``."""
    T = np.asarray(T, np.float64)
    return np.asarray(points, np.float64) @ T[:3, :3].T + T[:3, 3]


class MeshScene:
    """The atlas's triangle mesh with a ray caster and the surface-point -> texel map.

    Args:
        atlas: a :class:`~torchsss.geometry.atlas.Atlas`.

    Attributes:
        atlas, mesh (``trimesh.Trimesh``, not processed: faces keep the atlas's order),
        face_normals ``(F, 3)`` (outward: oriented like the atlas's vertex normals),
        valid ``(N,)`` flat indices of the valid texels (the order of every per-texel array),
        size_mm: the mesh's largest extent.
    """

    def __init__(self, atlas):
        import trimesh

        self.atlas = atlas
        V = np.asarray(atlas.vertices, np.float64)
        F = np.asarray(atlas.faces, np.int64)
        self.mesh = trimesh.Trimesh(V, F, process=False)
        self.H, self.W = atlas.H, atlas.W
        self.valid = atlas.valid_index
        self.size_mm = float(np.ptp(V, axis=0).max())
        fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
        fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
        # orient each face like the texel normals on it (outward), whatever the winding
        nrm = np.asarray(atlas.normal, np.float64).reshape(-1, 3)
        fid = np.asarray(atlas.face_id).reshape(-1)
        ref = np.zeros_like(fn)
        on = fid >= 0
        np.add.at(ref, fid[on], nrm[on])
        no_texel = np.linalg.norm(ref, axis=1) == 0
        if no_texel.any():  # faces too small for a texel centre: the mesh's volume sign
            sign = 1.0 if self.mesh.volume >= 0 else -1.0
            ref[no_texel] = fn[no_texel] * sign
        self.face_normals = np.where(np.sum(fn * ref, axis=1, keepdims=True) < 0, -fn, fn)
        self.face_uv = np.asarray(atlas.uv, np.float64)[F]  # (F, 3, 2)
        self._tri = V[F]

    @functools.cached_property
    def _nearest_valid(self) -> np.ndarray:
        """``(H * W,)`` the valid-texel index nearest to each texel of the grid."""
        from scipy.ndimage import distance_transform_edt

        mask = np.asarray(self.atlas.mask, bool)
        idx = distance_transform_edt(~mask, return_distances=False, return_indices=True)
        flat = (idx[0] * self.W + idx[1]).reshape(-1)
        lookup = np.full(self.H * self.W, -1, np.int64)
        lookup[self.valid] = np.arange(self.valid.size)
        return lookup[flat]

    def texel_of(self, faces, points=None, bary=None) -> np.ndarray:
        """Valid-texel index ``(N,)`` of surface ``points (N, 3)`` (or barycentric coordinates
        ``bary (N, 3)``) on ``faces (N,)``."""
        import trimesh

        faces = np.asarray(faces, np.int64)
        if bary is None:
            bary = trimesh.triangles.points_to_barycentric(self._tri[faces],
                                                           np.asarray(points, np.float64))
        uv = np.einsum("nk,nkj->nj", bary, self.face_uv[faces])
        col = np.clip(np.floor(uv[:, 0] * self.W), 0, self.W - 1).astype(np.int64)
        row = np.clip(np.floor((1.0 - uv[:, 1]) * self.H), 0, self.H - 1).astype(np.int64)
        return self._nearest_valid[row * self.W + col]

    @functools.cached_property
    def _embree(self):
        """An embree scene of the triangles (embreex), or None where embreex is missing."""
        try:
            from embreex import mesh_construction, rtcore_scene
        except ImportError:
            return None
        scene = rtcore_scene.EmbreeScene()
        mesh_construction.TriangleMesh(scene, self._tri.astype(np.float32))
        return scene

    def first_faces(self, origins, directions):
        """Sample casts: ``(face (N,) int64, -1 for a miss; barycentric (N, 3) float32)`` of
        the first hits, in embree's single precision (enough to find a texel)."""
        d = np.ascontiguousarray(directions, np.float32).reshape(-1, 3)
        o = np.ascontiguousarray(np.broadcast_to(origins, d.shape), np.float32)
        if self._embree is None:
            hit, face, _, bary = self.cast(o, d, barycentric=True)
            return face, bary.astype(np.float32)
        r = self._embree.run(o, d, output=1)
        u, v = r["u"], r["v"]
        return r["primID"].astype(np.int64), np.stack([1.0 - u - v, u, v], axis=1)

    def cast(self, origins, directions, *, barycentric: bool = False):
        """First hits of rays (mesh frame): ``(hit (N,) bool, face (N,), location (N, 3))``,
        and with ``barycentric`` the hits' barycentric coordinates ``(N, 3)`` too. The rays
        start where they are (the camera and the projector lie outside the object).

        embree (single precision) finds the triangle; the location is then the exact float64
        intersection of the ray with that triangle's plane."""
        o = np.ascontiguousarray(np.broadcast_to(origins, np.shape(directions)),
                                 np.float64).reshape(-1, 3)
        d = np.ascontiguousarray(directions, np.float64).reshape(-1, 3)
        n = len(o)
        face = np.full(n, -1, np.int64)
        loc = np.full((n, 3), np.nan)
        bary = np.full((n, 3), np.nan)
        if n and self._embree is not None:
            r = self._embree.run(o.astype(np.float32), d.astype(np.float32), output=1)
            face[:] = r["primID"]
        elif n:
            face[:] = self.mesh.ray.intersects_first(o, d)
        hit = face >= 0
        if hit.any():
            f = face[hit]
            P = self._tri[f]
            nrm = self.face_normals[f]
            # ray-plane intersection in float64: s = n.(v0 - o) / n.d
            s = np.sum(nrm * (P[:, 0] - o[hit]), axis=1) / np.sum(nrm * d[hit], axis=1)
            loc[hit] = o[hit] + s[:, None] * d[hit]
            if barycentric:
                e1, e2 = P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]
                q = loc[hit] - P[:, 0]
                d11 = np.sum(e1 * e1, 1)
                d12 = np.sum(e1 * e2, 1)
                d22 = np.sum(e2 * e2, 1)
                q1 = np.sum(q * e1, 1)
                q2 = np.sum(q * e2, 1)
                det = d11 * d22 - d12 * d12
                b1 = (d22 * q1 - d12 * q2) / det
                b2 = (d11 * q2 - d12 * q1) / det
                bary[hit] = np.stack([1.0 - b1 - b2, b1, b2], axis=1)
        if barycentric:
            return hit, face, loc, bary
        return hit, face, loc


# -- the laser hit ---------------------------------------------------------------------------

@dataclass(frozen=True)
class LaserHit:
    """A galvo ray's hit on the object, mesh frame.

    Attributes:
        position_mm: ``(3,)`` the hit point.
        normal: ``(3,)`` the hit triangle's outward unit normal.
        cos_incidence: cosine of the angle between the normal and the reversed ray.
        face: the atlas face hit.
        texel: valid-texel index of the hit.
        texel_rc: ``(row, col)`` of that texel.
    """

    position_mm: np.ndarray
    normal: np.ndarray
    cos_incidence: float
    face: int
    texel: int
    texel_rc: tuple[int, int]


def laser_hit(scene: MeshScene, origin_cam, direction_cam, T_cam_from_mesh, *,
              max_incidence_deg: float = 75.0):
    """The hit of a laser ray given in the camera frame on the mesh posed by
    ``T_cam_from_mesh``: a :class:`LaserHit`, or the reason there is none (``"off object"``,
    ``"grazing"``)."""
    T_mesh_cam = np.linalg.inv(np.asarray(T_cam_from_mesh, np.float64))
    o = transform_points(T_mesh_cam, np.asarray(origin_cam, np.float64).reshape(1, 3))
    d = np.asarray(direction_cam, np.float64).reshape(1, 3) @ T_mesh_cam[:3, :3].T
    d /= np.linalg.norm(d)
    hit, face, loc = scene.cast(o, d)
    if not hit[0]:
        return "off object"
    f = int(face[0])
    n = scene.face_normals[f]
    cos_i = float(-(d[0] @ n))
    if cos_i < math.cos(math.radians(max_incidence_deg)):
        return "grazing"
    t = int(scene.texel_of([f], loc[:1])[0])
    flat = int(scene.valid[t])
    return LaserHit(loc[0], n.copy(), cos_i, f, t, (flat // scene.W, flat % scene.W))


# -- what the camera sees --------------------------------------------------------------------

@dataclass
class ViewOperator:
    """The texels a camera sees at one table reading, and the pixels that see them.

    Attributes:
        roi: ``(r0, r1, c0, c1)`` the image window holding the object.
        pixels: ``(P,)`` flat indices into the window (row-major) of the pixels used.
        texels: ``(T,)`` valid-texel indices of the texels seen.
        R: ``(P, T)`` CSR, the fraction of each pixel each texel covers.
        coverage_px: ``(T,)`` each texel's projected area [px^2] over the pixels used.
        cos_view: ``(T,)`` mean cosine between the texel's normal and the ray to the camera.
        min_coverage_px: texels left with less good area than this are not estimated.
    """

    roi: tuple[int, int, int, int]
    pixels: np.ndarray
    texels: np.ndarray
    R: sp.csr_matrix
    coverage_px: np.ndarray
    cos_view: np.ndarray
    min_coverage_px: float = 1.0

    def __post_init__(self):
        self._lu = None
        self._invdiag = None

    @property
    def n_pixels(self) -> int:
        return int(self.pixels.size)

    def window(self, image) -> np.ndarray:
        r0, r1, c0, c1 = self.roi
        return np.asarray(image)[r0:r1, c0:c1]

    def gather(self, image) -> np.ndarray:
        """The used pixels' values ``(P,)`` from a full image or its window."""
        a = np.asarray(image)
        r0, r1, c0, c1 = self.roi
        if a.shape != (r1 - r0, c1 - c0):
            a = a[r0:r1, c0:c1]
        return a.reshape(-1)[self.pixels]

    @staticmethod
    def _normal(R):
        """``R^T R`` (CSC) with a ridge of 1e-9 of its mean diagonal (round-off safety)."""
        N = (R.T @ R).tocsc()
        ridge = 1e-9 * float(N.diagonal().mean()) if N.shape[0] else 0.0
        return (N + ridge * sp.identity(N.shape[0], format="csc")).tocsc()

    @property
    def lu(self):
        from scipy.sparse.linalg import splu

        if self._lu is None:
            self._N = self._normal(self.R)
            self._lu = splu(self._N)
        return self._lu

    @property
    def invdiag(self) -> np.ndarray:
        """``diag((R^T R)^-1)`` ``(T,)``: the noise gain of each texel's estimate."""
        if self._invdiag is None:
            lu = self.lu
            self._invdiag = _inverse_diagonal(lu, self.texels.size, A=self._N)
        return self._invdiag

    def estimate(self, y, var, bad=None):
        """Texel values from pixel values: ``(x (T,), sigma (T,), ok (T,) bool)``.

        Args:
            y: ``(P,)`` the used pixels' values (e.g. counts per ms).
            var: ``(P,)`` their noise variances.
            bad: ``(P,)`` bool, pixels to leave out (saturated in every exposure): texels
                left with less than ``min_coverage_px`` of good pixels are not estimated.
        """
        y = np.asarray(y, np.float64)
        var = np.asarray(var, np.float64)
        R = self.R
        cov = self.coverage_px
        if bad is not None and np.any(bad):
            keep = ~np.asarray(bad, bool)
            Rk = R[keep]
            cov_k = np.asarray(Rk.sum(axis=0)).ravel()
            # texels touched by a bad pixel are unknown (their value is a lower bound there)
            touched = np.asarray(R[~keep].sum(axis=0)).ravel() > 0
            ok = ~touched & (cov_k >= self.min_coverage_px)
            cols = np.flatnonzero(ok)
            Rs = Rk[:, cols]
            x = np.zeros(self.texels.size)
            s = np.zeros(self.texels.size)
            if cols.size:
                rows = np.asarray(abs(Rs).sum(axis=1)).ravel() > 0
                # pixels shared with an unknown texel would misattribute its light: drop them
                other = np.asarray(abs(Rk[:, ~ok]).sum(axis=1)).ravel() > 0
                rows &= ~other
                Rs = Rs[rows]
                from scipy.sparse.linalg import splu

                Ns = self._normal(Rs)
                lu = splu(Ns)
                b = Rs.T @ y[keep][rows]
                x[cols] = lu.solve(b)
                cov_s = np.asarray(Rs.sum(axis=0)).ravel()
                ok[cols] &= cov_s >= self.min_coverage_px
                mvar = (Rs.T @ var[keep][rows]) / np.maximum(cov_s, 1e-300)
                s[cols] = np.sqrt(np.maximum(_inverse_diagonal(lu, cols.size, A=Ns) * mvar, 0.0))
            return x, s, ok
        x = self.lu.solve(R.T @ y)
        mvar = (R.T @ var) / np.maximum(cov, 1e-300)
        s = np.sqrt(np.maximum(self.invdiag * mvar, 0.0))
        return x, s, np.ones(self.texels.size, bool)


def _inverse_diagonal(lu, n: int, block: int = 256, A=None) -> np.ndarray:
    """``diag(A^-1)`` from a sparse LU of ``A`` (blocks of unit vectors; a dense inverse of
    ``A`` when it is given and small)."""
    if A is not None and n <= 2000:
        return np.diag(np.linalg.inv(A.toarray())).copy()
    out = np.empty(n)
    for s in range(0, n, block):
        e = np.zeros((n, min(block, n - s)))
        e[np.arange(s, s + e.shape[1]), np.arange(e.shape[1])] = 1.0
        out[s:s + e.shape[1]] = lu.solve(e)[np.arange(s, s + e.shape[1]), np.arange(e.shape[1])]
    return out


def _sample_offsets(s: int, rng: np.random.Generator | None) -> np.ndarray:
    """``(s * s, 2)`` sample offsets in a pixel (-0.5..0.5).

    Without ``rng``: the canonical multi-jittered grid (Kensler 2013, no shuffles): sample
    ``(i, j)`` at ``((i + (j + 0.5) / s) / s, (j + (i + 0.5) / s) / s)``, one per cell of an
    ``s x s`` grid and all ``s^2`` columns and rows distinct, so an edge along a pixel axis is
    quantized to ``1 / s^2`` of a pixel rather than ``1 / s`` (a regular grid measures texels
    that line up with the pixels 3 % off at ``s = 8``). With ``rng``: stratified jitter, one
    random point per cell (a renderer's sampling).
    """
    i, j = np.meshgrid(np.arange(s), np.arange(s), indexing="ij")
    if rng is None:
        x = (i + (j + 0.5) / s) / s
        y = (j + (i + 0.5) / s) / s
    else:
        x = (i + rng.uniform(size=i.shape)) / s
        y = (j + rng.uniform(size=j.shape)) / s
    return np.stack([x.ravel(), y.ravel()], axis=1) - 0.5


def _roi(camera, scene: MeshScene, T_cam_from_mesh, margin: int = 2):
    """The image window that holds the mesh's projection (``None`` when it is off the image or
    behind the camera)."""
    X = transform_points(T_cam_from_mesh, scene.atlas.vertices)
    if np.any(X[:, 2] <= 1e-6):
        raise CalibrationError("view_operator(): the object must lie in front of the camera; "
                               f"{int(np.sum(X[:, 2] <= 1e-6))} mesh vertices are behind it "
                               "(a wrong mesh pose or calibration?)")
    px = camera.project(X)
    w, h = camera.image_size
    c0 = int(max(np.floor(np.nanmin(px[:, 0])) - margin, 0))
    c1 = int(min(np.ceil(np.nanmax(px[:, 0])) + margin + 1, w))
    r0 = int(max(np.floor(np.nanmin(px[:, 1])) - margin, 0))
    r1 = int(min(np.ceil(np.nanmax(px[:, 1])) + margin + 1, h))
    if c0 >= c1 or r0 >= r1:
        return None
    return r0, r1, c0, c1


def _pixel_rays(camera, roi, off: np.ndarray) -> np.ndarray:
    """Unit camera-frame rays ``(P * S, 3)`` of every sample ``off (S, 2)`` of every pixel of
    ``roi`` (row-major). The distortion is inverted exactly at the pixel centres and at
    +-0.5 px; a sample inside the pixel takes the centre's value plus the central-difference
    Jacobian times its offset (the second-order remainder is below 1e-4 px for any lens the
    calibration fits)."""
    r0, r1, c0, c1 = roi
    vv, uu = np.mgrid[r0:r1, c0:c1]
    u, v = uu.reshape(-1).astype(np.float64), vv.reshape(-1).astype(np.float64)
    P = u.size
    pts = np.concatenate([np.stack([u, v], 1), np.stack([u + 0.5, v], 1),
                          np.stack([u - 0.5, v], 1), np.stack([u, v + 0.5], 1),
                          np.stack([u, v - 0.5], 1)])
    n = camera.normalized(pts)
    n0 = n[:P]
    jx = n[P:2 * P] - n[2 * P:3 * P]  # per pixel of u
    jy = n[3 * P:4 * P] - n[4 * P:]  # per pixel of v
    xy = (n0[:, None, :] + off[None, :, 0, None] * jx[:, None, :]
          + off[None, :, 1, None] * jy[:, None, :]).reshape(-1, 2)
    d = np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d


def sample_texels(camera, T_cam_from_mesh, scene: MeshScene, *, supersample: int = 8,
                  rng: np.random.Generator | None = None, chunk: int = 400_000):
    """Cast ``supersample^2`` rays per pixel of the object's window: ``(roi, texel (P, S),
    cos_view (P, S))``, ``texel`` -1 where a sample sees no surface (``P`` window pixels,
    row-major; ``S`` samples each)."""
    roi = _roi(camera, scene, T_cam_from_mesh)
    if roi is None:
        return None, np.zeros((0, 1), np.int64), np.zeros((0, 1))
    r0, r1, c0, c1 = roi
    off = _sample_offsets(int(supersample), rng)
    P, S = (r1 - r0) * (c1 - c0), off.shape[0]
    T_mesh_cam = np.linalg.inv(np.asarray(T_cam_from_mesh, np.float64))
    origin = T_mesh_cam[:3, 3]
    texel = np.full(P * S, -1, np.int64)
    cosv = np.zeros(P * S, np.float32)
    rows_per = max(1, chunk // (S * (c1 - c0)))
    for a in range(r0, r1, rows_per):
        sub = (a, min(a + rows_per, r1), c0, c1)
        d = _pixel_rays(camera, sub, off)
        ok = np.all(np.isfinite(d), axis=1)
        d = (d @ T_mesh_cam[:3, :3].T).astype(np.float32)
        face, bary = scene.first_faces(origin, d)
        hit = ok & (face >= 0)
        base = (a - r0) * (c1 - c0) * S
        idx = np.flatnonzero(hit) + base
        f = face[hit]
        texel[idx] = scene.texel_of(f, bary=bary[hit])
        cosv[idx] = -np.einsum("ij,ij->i", d[hit], scene.face_normals[f].astype(np.float32))
    return roi, texel.reshape(P, S), cosv.reshape(P, S)


def view_operator(camera, T_cam_from_mesh, scene: MeshScene, *, supersample: int = 8,
                  max_view_deg: float = 80.0, min_coverage_px: float = 1.0,
                  full: bool = False, rng: np.random.Generator | None = None) -> ViewOperator:
    """The :class:`ViewOperator` of a camera (``CameraModel``) looking at the mesh posed by
    ``T_cam_from_mesh`` (mesh -> camera frame).

    Args:
        supersample: rays per pixel side.
        max_view_deg: texels seen at more than this from their normal are grazing: the pixels
            that see them are not used (and the texels not estimated).
        min_coverage_px: texels covering less than this many pixels (over the pixels used) are
            not estimated.
        full: the renderer's operator instead: every pixel that sees any texel, with the
            fraction it covers (partly covered pixels and grazing texels included).
        rng: stratified jitter of the samples (a renderer's sampling, unlike the resampler's
            regular grid).
    """
    roi, texel, cosv = sample_texels(camera, T_cam_from_mesh, scene, supersample=supersample,
                                     rng=rng)
    if roi is None:
        raise CalibrationError("view_operator(): the object is not in the image (a wrong "
                               "mesh pose or calibration?)")
    P, S = texel.shape
    if full:
        use = np.any(texel >= 0, axis=1)
    else:
        good = (texel >= 0) & (cosv >= math.cos(math.radians(max_view_deg)))
        use = np.all(good, axis=1)
    pix = np.flatnonzero(use)
    tx = texel[pix]
    cs = cosv[pix]
    rows = np.repeat(np.arange(pix.size), S)
    cols = tx.reshape(-1)
    keep = cols >= 0
    rows, cols, cs = rows[keep], cols[keep], cs.reshape(-1)[keep]
    seen, cols = np.unique(cols, return_inverse=True)
    R = sp.csr_matrix((np.full(rows.size, 1.0 / S), (rows, cols)), shape=(pix.size, seen.size))
    R.sum_duplicates()
    coverage = np.asarray(R.sum(axis=0)).ravel()
    cos_view = np.bincount(cols, weights=cs, minlength=seen.size) / np.maximum(
        np.bincount(cols, minlength=seen.size), 1)
    op = ViewOperator(roi, pix, seen, R, coverage, cos_view, float(min_coverage_px))
    if full:
        return op
    # texels with too little area: drop them and every pixel that sees them, once
    small = coverage < min_coverage_px
    if np.any(small):
        bad_rows = np.asarray(R[:, np.flatnonzero(small)].sum(axis=1)).ravel() > 0
        R = R[~bad_rows][:, np.flatnonzero(~small)]
        pix = pix[~bad_rows]
        seen = seen[~small]
        cos_view = cos_view[~small]
        coverage = np.asarray(R.sum(axis=0)).ravel()
        live = coverage > 0
        R = R[:, np.flatnonzero(live)]
        op = ViewOperator(roi, pix, seen[live], R.tocsr(), coverage[live], cos_view[live],
                          float(min_coverage_px))
    return op
