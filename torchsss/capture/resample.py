"""From a capture session to an impulse dataset v1: HDR merge, laser hit, texels, fusion.

:func:`resample_session` reads a ``rig capture`` session with its ``calibration.json``
(geometry), ``radiometry.json`` (counts -> W), the object's mesh and its atlas, and writes an
impulse dataset v1 folder (``torchsss.data`` reads it; docs/capture.md). Per table reading:

1. the dark frames (one per exposure) and the camera's :class:`~torchsss.capture.scene.ViewOperator`
   (calibrated camera and pose, the mesh ray-cast: which texels each pixel sees);

and per exposure bracket (one galvo point at one wavelength):

2. the HDR merge (:func:`~torchsss.capture.hdr.merge_bracket`): counts per ms with sigma,
   pixels clipped in every exposure flagged; a bracket whose object pixels are mostly clipped
   in every exposure is skipped (``every exposure saturates``);
3. the laser hit: the calibrated galvo ray intersected with the mesh (``off object``,
   ``grazing`` skipped), the hit texel seen by the camera (``hit not seen``) and the spot's
   image centroid within ``spot_tolerance_px`` of the hit's projection (``no spot``, ``spot
   off the hit``). More than half of the checked hits failing means the mesh, its pose or the
   calibration does not match the frames: an error, not a dataset;
4. the texel values: the least-squares solution of ``R x = y`` (texel footprints projected into
   the image and integrated, shared pixels attributed by area) with sigma; radiance
   ``L = x / k`` (``k``: the camera's counts per ms per W mm^-2 sr^-1) and the exitant radiant
   exitance ``M = pi L`` (a Lambertian emitter); texels touching a pixel clipped in every
   exposure are masked;
5. the flux entering: ``P * laser_power_scale * F_t(theta_i, eta)`` (the exact unpolarized
   Fresnel transmittance at the hit's incidence angle).

Brackets whose hits fall in one texel at one wavelength (the same hit seen at several readings)
are fused per texel by inverse-variance weighting of the responses per unit flux. Unseen texels
hold 0 in ``response``, ``mask`` and ``sigma``.

Resumable and streaming: ``resample.json`` (the inputs' digests and options) is written first,
each bracket's result goes to ``.views/<frame>.npz`` (or ``.json`` for a skipped one) as soon as
it is done, and only one table reading's darks and one bracket are in memory; a killed run
started again with the same inputs continues with the brackets not yet done. The impulses and
``manifest.json`` are written at the end (its presence marks a finished dataset).
"""

from __future__ import annotations

import hashlib
import json
import math
import shutil
import sys
import time
from collections import Counter
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from torchsss.capture.errors import CalibrationError
from torchsss.io.files import atomic_write, write_json

__all__ = ["ResampleOptions", "resample_session", "check_mesh_matches_atlas", "spot_centroid",
           "fuse_views", "RESAMPLE_FILE", "SKIP_REASONS"]

RESAMPLE_FILE = "resample.json"
RESAMPLE_FORMAT = "torchsss-resample"
VIEWS_DIR = ".views"
#: every reason a bracket is skipped (counted in the summary)
SKIP_REASONS = ("frames missing", "frames unreadable", "no dark frames",
                "every exposure saturates", "off object", "grazing", "hit not seen",
                "no spot", "spot off the hit")
#: a bracket is skipped when more than this fraction of its object pixels clip in every exposure
SATURATED_BRACKET_FRACTION = 0.5


@dataclass(frozen=True)
class ResampleOptions:
    """Options of :func:`resample_session`.

    Attributes:
        eta: the object's refractive index (entry Fresnel term).
        supersample: rays per pixel side of the view operators.
        max_view_deg: texels seen more obliquely are left out (grazing).
        max_incidence_deg: laser hits more oblique than this are dropped (grazing).
        min_coverage_px: texels covering fewer pixels are left out.
        spot_tolerance_px: largest distance between the spot's centroid and the hit's
            projection; 0: automatic (1.5 px plus the hit texel's projected width).
        min_spot_snr: the brightest pixel's signal-to-noise below which there is no spot.
        allow_other_session: accept a calibration made from another session's frames.
    """

    eta: float = 1.4
    supersample: int = 8
    max_view_deg: float = 80.0
    max_incidence_deg: float = 75.0
    min_coverage_px: float = 1.0
    spot_tolerance_px: float = 0.0
    min_spot_snr: float = 20.0
    allow_other_session: bool = False

    def __post_init__(self):
        checks = (("eta", self.eta, 1.0, 4.0), ("supersample", self.supersample, 1, 32),
                  ("max_view_deg", self.max_view_deg, 1.0, 89.9),
                  ("max_incidence_deg", self.max_incidence_deg, 1.0, 89.9),
                  ("min_coverage_px", self.min_coverage_px, 0.01, 1e4),
                  ("spot_tolerance_px", self.spot_tolerance_px, 0.0, 1e4),
                  ("min_spot_snr", self.min_spot_snr, 0.0, 1e9))
        for name, v, lo, hi in checks:
            if not (isinstance(v, (int, float)) and not isinstance(v, bool)
                    and math.isfinite(v) and lo <= v <= hi):
                raise CalibrationError(f"ResampleOptions(): {name} must be in [{lo:g}, {hi:g}]; "
                                       f"got {v!r}")
        if not isinstance(self.supersample, int):
            raise CalibrationError(f"ResampleOptions(): supersample must be an int; got "
                                   f"{self.supersample!r}")


# -- checks of the inputs ----------------------------------------------------------------------

def _sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def check_mesh_matches_atlas(mesh_path, atlas) -> None:
    """Raise :class:`CalibrationError` unless the mesh file is the mesh the atlas was built on:
    the same triangles, in the atlas's face order, to 1e-4 of the mesh's size."""
    import trimesh

    try:
        m = trimesh.load(str(mesh_path), process=False, force="mesh")
    except Exception as exc:  # trimesh raises many types on a bad file
        raise CalibrationError(f"mesh {str(mesh_path)!r} cannot be read: {exc}") from None
    V = np.asarray(m.vertices, np.float64)
    F = np.asarray(m.faces, np.int64)
    Fa = np.asarray(atlas.faces)
    if len(F) != len(Fa):
        raise CalibrationError(f"mesh {str(mesh_path)!r} does not match the atlas: it has "
                               f"{len(F)} triangles, the atlas's mesh {len(Fa)} (an atlas of "
                               f"another mesh?)")
    A = np.sort(np.asarray(atlas.vertices, np.float64)[Fa].round(9), axis=1)
    B = np.sort(V[F].round(9), axis=1)
    size = float(np.ptp(np.asarray(atlas.vertices), axis=0).max())
    err = float(np.abs(A - B).max()) if len(F) else 0.0
    if not err <= 1e-4 * max(size, 1e-9):
        raise CalibrationError(f"mesh {str(mesh_path)!r} does not match the atlas: its triangles "
                               f"are up to {err:.4g} mm from the atlas's (an atlas of another "
                               f"mesh, or another scale?)")


def _check_session_calibration(session, cal, allow_other: bool) -> None:
    w, h = session.image_size
    cal.check_image_size(w, h, f"session {session.folder.name}'s frames")
    sid = cal.source.get("session_id")
    if sid and sid != session.session_id and not allow_other:
        raise CalibrationError(f"the calibration was made from session {sid}'s frames, not "
                               f"this session's ({session.session_id}); pass "
                               f"--allow-other-session if the rig has not moved since")


# -- the spot --------------------------------------------------------------------------------

def spot_centroid(radiance, sigma, *, min_snr: float = 20.0, level: float = 0.5):
    """The laser spot's centre in a merged image: ``(u, v)`` pixel coordinates (OpenCV's), or
    None when no pixel stands ``min_snr`` sigmas above zero. The centroid is weighted by the
    intensity above ``level`` x the peak, over the connected blob of the peak above it (the
    threshold subtracted, so the blob's ragged edge barely pulls it)."""
    import cv2

    r = np.asarray(radiance, np.float64)
    s = np.asarray(sigma, np.float64)
    snr = np.where(np.isfinite(s) & (s > 0), r / np.where(s > 0, s, 1.0), np.inf)
    if not np.any(np.isfinite(r)):
        return None
    k = int(np.nanargmax(r))
    if not (snr.reshape(-1)[k] >= min_snr):
        return None
    peak = r.reshape(-1)[k]
    blob = (r >= level * peak).astype(np.uint8)
    _, labels = cv2.connectedComponents(blob, connectivity=8)
    on = labels == labels.reshape(-1)[k]
    vv, uu = np.nonzero(on)
    w = r[on] - level * peak + 1e-12 * peak
    return float(np.sum(uu * w) / np.sum(w)), float(np.sum(vv * w) / np.sum(w))


# -- fusion ----------------------------------------------------------------------------------

def fuse_views(values, sigmas, masks):
    """Inverse-variance fusion of per-texel estimates from several views.

    Args:
        values, sigmas: ``(V, N)`` per view and texel (per unit flux).
        masks: ``(V, N)`` bool, where each view measured the texel (sigma > 0 there).

    Returns:
        ``(value (N,), sigma (N,), mask (N,))``: ``sum w x / sum w`` with ``w = 1 / sigma^2``,
        ``sigma = 1 / sqrt(sum w)``; 0 where no view measured the texel.
    """
    x = np.asarray(values, np.float64)
    s = np.asarray(sigmas, np.float64)
    m = np.asarray(masks, bool) & np.isfinite(s) & (s > 0) & np.isfinite(x)
    w = np.where(m, 1.0 / np.where(m, s, 1.0) ** 2, 0.0)
    W = w.sum(axis=0)
    seen = W > 0
    val = np.where(seen, (w * np.where(m, x, 0.0)).sum(axis=0) / np.where(seen, W, 1.0), 0.0)
    sig = np.where(seen, 1.0 / np.sqrt(np.where(seen, W, 1.0)), 0.0)
    return val, sig, seen


# -- the run --------------------------------------------------------------------------------

def _config(session, cal_path, mesh_path, atlas_path, radiometry_path, options) -> dict:
    return {"format": RESAMPLE_FORMAT, "version": 1,
            "session": {"folder": str(Path(session.folder).resolve()),
                        "session_id": session.session_id, "frames": len(session.plan)},
            "calibration_sha256": _sha256(cal_path), "mesh_sha256": _sha256(mesh_path),
            "atlas_sha256": _sha256(atlas_path), "radiometry_sha256": _sha256(radiometry_path),
            "options": asdict(options)}


def _progress(total, initial, enabled):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc="resample", unit="frame", file=sys.stderr,
                disable=not enabled, dynamic_ncols=True)


def _write_npz(path: Path, **arrays) -> None:
    with atomic_write(path, "wb", suffix=".npz", fsync=False) as fh:
        np.savez(fh, **arrays)


def _write_atlas_mesh(path: Path, atlas) -> None:
    import trimesh

    m = trimesh.Trimesh(atlas.vertices, atlas.faces, process=False,
                        visual=trimesh.visual.TextureVisuals(uv=atlas.uv))
    with atomic_write(path, None, suffix=".ply") as tmp:
        m.export(tmp, file_type="ply")


def _flux_entering(power_w: float, scale: float, cos_i: float, eta: float) -> float:
    """Flux entering at the hit [W]: ``P * scale * F_t(cos theta_i, eta)``."""
    import torch

    from torchsss.physics.optics import fresnel_transmittance

    F_t = float(fresnel_transmittance(torch.tensor(float(cos_i), dtype=torch.float64), eta))
    return power_w * scale * F_t


class _Run:
    """The state of one resampling: inputs, the per-angle geometry, the counters."""

    def __init__(self, session, cal, atlas, radiometry, options, out: Path, progress, log):
        from torchsss.capture.scene import MeshScene

        self.session, self.cal, self.atlas = session, cal, atlas
        self.rad, self.opt, self.out = radiometry, options, out
        self.scene = MeshScene(atlas)
        self.views = out / VIEWS_DIR
        self.log = log or (lambda _line: None)
        self.wl = list(session.wavelengths_nm)
        self.timing = Counter()
        self.frames_read = 0
        self.dark_problems = Counter()
        self.progress = progress

    def view_path(self, key: int, ext: str) -> Path:
        return self.views / f"{key:08d}{ext}"

    def done(self, key: int) -> bool:
        return self.view_path(key, ".npz").is_file() or self.view_path(key, ".json").is_file()

    def skip(self, b, reason: str, detail: str = "", problems=()) -> None:
        write_json(self.view_path(b.key, ".json"),
                   {"key": b.key, "skip": reason, "detail": detail, "angle_deg": b.angle_deg,
                    "wavelength_nm": b.wavelength_nm, "point": list(b.point),
                    "frames_missing": sum(p.reason == "missing" for p in problems),
                    "frames_unreadable": sum(p.reason == "unreadable" for p in problems)})

    # -- per angle --
    def darks(self, brackets):
        """``{exposure_ms: frame}`` of the angle's darks (frames that failed are left out)."""
        from torchsss.capture.session_frames import FrameProblem

        out = {}
        for b in brackets:
            for i, e in zip(b.frames, b.exposures_ms, strict=True):
                try:
                    data, _ = self.session.read(i)
                except FrameProblem as exc:  # a dark that cannot be read: the bracket falls back
                    self.dark_problems[exc.reason] += 1
                    continue
                finally:
                    self.bar.update(1)
                out[round(float(e), 9)] = data
        return out

    def operator(self, angle_deg: float):
        from torchsss.capture.scene import view_operator

        t0 = time.perf_counter()
        T = self.cal.camera_from_mesh(angle_deg)
        op = view_operator(self.cal.camera, T, self.scene, supersample=self.opt.supersample,
                           max_view_deg=self.opt.max_view_deg,
                           min_coverage_px=self.opt.min_coverage_px)
        op.invdiag  # noqa: B018 - factorize now (timed as geometry)
        self.timing["geometry_s"] += time.perf_counter() - t0
        return T, op

    # -- per bracket --
    def bracket(self, b, T, op, darks, angle_deg: float) -> None:
        from torchsss.capture.hdr import merge_bracket
        from torchsss.capture.scene import laser_hit, transform_points
        from torchsss.capture.session_frames import FrameProblem

        t0 = time.perf_counter()
        frames, exps, headers, problems = [], [], [], []
        for i in b.frames:
            try:
                data, hdr = self.session.read(i)
                frames.append(data)
                headers.append(hdr)
                exps.append(float(hdr.get("exposure_ms_actual", hdr.get("exposure_ms"))))
            except FrameProblem as exc:
                problems.append(exc)
            finally:
                self.bar.update(1)
        self.timing["read_s"] += time.perf_counter() - t0
        self.frames_read += len(b.frames)
        if not frames:
            reason = ("frames unreadable" if any(p.reason == "unreadable" for p in problems)
                      else "frames missing")
            return self.skip(b, reason, "; ".join(str(p) for p in problems), problems)
        t1 = time.perf_counter()
        sat = float(headers[0].get("saturation", 65535.0))
        planned = dict(zip(b.frames, b.exposures_ms, strict=True))
        keys = [round(planned[int(h["frame_index"])], 9) for h in headers]
        win = op.window
        if darks is not None and all(k in darks for k in keys):
            dk = [win(darks[k]) for k in keys]
            m = merge_bracket([win(f) for f in frames], exps, saturation=sat,
                              noise=self.rad.noise, darks=dk)
        elif self.rad.dark_level_counts is not None:
            m = merge_bracket([win(f) for f in frames], exps, saturation=sat,
                              noise=self.rad.noise, dark_level=self.rad.dark_level_counts)
        else:
            return self.skip(b, "no dark frames", "the angle's dark frames are missing and "
                             "radiometry.json gives no sensor.dark_level_counts", problems)
        y, var = op.gather(m.radiance), op.gather(m.sigma) ** 2
        bad = op.gather(m.saturated)
        self.timing["merge_s"] += time.perf_counter() - t1
        if bad.size and bad.mean() > SATURATED_BRACKET_FRACTION:
            return self.skip(b, "every exposure saturates",
                             f"{bad.mean():.0%} of the object's pixels clip at "
                             f"{min(exps):g} ms", problems)
        # the laser hit
        o, d = self.cal.projector.rays([list(b.point)])
        hit = laser_hit(self.scene, o[0], d[0], T, max_incidence_deg=self.opt.max_incidence_deg)
        if isinstance(hit, str):
            return self.skip(b, hit, "", problems)
        where = np.flatnonzero(op.texels == hit.texel)
        if where.size == 0:
            return self.skip(b, "hit not seen", f"texel {list(hit.texel_rc)}", problems)
        X = transform_points(T, hit.position_mm[None])[0]
        px = self.cal.camera.project(X[None])[0]
        # the laser ray's direction in the image at the hit, and its pixels per mm (parallax)
        ahead = self.cal.camera.project((X + d[0])[None])[0] - px
        px_per_mm = float(np.linalg.norm(ahead))
        c = spot_centroid(m.radiance, m.sigma, min_snr=self.opt.min_spot_snr)
        if c is None:
            return self.skip(b, "no spot", "", problems)
        r0, _, c0, _ = op.roi
        offset = [c[0] + c0 - px[0], c[1] + r0 - px[1]]
        miss_px = float(math.hypot(*offset))
        tol = self.opt.spot_tolerance_px or 1.5 + math.sqrt(op.coverage_px[where[0]])
        if miss_px > tol:
            return self.skip(b, "spot off the hit", f"{miss_px:.1f} px > {tol:.1f} px",
                             problems)
        # texel values (counts per ms) -> exitance [W mm^-2]
        t2 = time.perf_counter()
        x, s, ok = op.estimate(y, var, bad if bad.any() else None)
        ch = self.rad.channel(b.wavelength_nm)
        to_M = math.pi / ch.counts_per_ms_per_radiance
        power_w = float(headers[0].get("power_mw", self.session.config.plan.power_mw)) * 1e-3
        flux = _flux_entering(power_w, ch.laser_power_scale, hit.cos_incidence, self.opt.eta)
        sel = np.flatnonzero(ok & np.isfinite(s) & (s > 0))
        _write_npz(self.view_path(b.key, ".npz"), texels=op.texels[sel].astype(np.int64),
                   response=(x[sel] * to_M).astype(np.float64),
                   sigma=(s[sel] * to_M).astype(np.float64),
                   meta=np.array(json.dumps({
                       "key": b.key, "angle_deg": angle_deg, "wavelength_nm": b.wavelength_nm,
                       "channel": self.wl.index(b.wavelength_nm), "point": list(b.point),
                       "flux": flux, "power_w": power_w, "cos_incidence": hit.cos_incidence,
                       "hit_texel": list(hit.texel_rc), "hit_position_mm":
                       hit.position_mm.tolist(), "hit_normal": hit.normal.tolist(),
                       "spot_miss_px": miss_px, "spot_offset_px": offset,
                       "epipolar": (ahead / max(px_per_mm, 1e-12)).tolist(),
                       "px_per_mm": px_per_mm, "texel_px": math.sqrt(op.coverage_px[where[0]]),
                       "saturated_pixels": int(bad.sum()),
                       "hit_saturated": bool(hit.texel not in set(op.texels[sel].tolist())),
                       "frames_missing": sum(p.reason == "missing" for p in problems),
                       "frames_unreadable": sum(p.reason == "unreadable" for p in problems),
                       "problems": [str(p) for p in problems]})))
        self.timing["texels_s"] += time.perf_counter() - t2

    def run(self):
        brackets = list(self.session.brackets())
        n_total = sum(len(b.frames) for b in brackets)
        n_done = sum(len(b.frames) for b in brackets if b.kind == "light" and self.done(b.key))
        by_angle: dict[int, list] = {}
        for b in brackets:
            by_angle.setdefault(b.angle_index, []).append(b)
        n_light = sum(b.kind == "light" for b in brackets)
        done_light = sum(b.kind == "light" and self.done(b.key) for b in brackets)
        self.log(f"{n_light} brackets ({n_total} frames) at {len(by_angle)} readings"
                 + (f"; {done_light} already done, continuing" if done_light else ""))
        self.bar = _progress(n_total, n_done, self.progress)
        checked = failed = 0
        try:
            for a, group in by_angle.items():
                light = [b for b in group if b.kind == "light"]
                todo = [b for b in light if not self.done(b.key)]
                dark_units = [b for b in group if b.kind == "dark"]
                if not todo:
                    self.bar.update(sum(len(b.frames) for b in dark_units))
                    continue
                self.dark_problems = Counter()
                darks = self.darks(dark_units) if dark_units else None
                write_json(self.views / f"darks_{a:04d}.json", dict(self.dark_problems))
                # the reading the table reached (whole steps), as the frames record it
                recs = [self.session.records.get(i) for b in group for i in b.frames]
                got = [r["angle_deg"] for r in recs if r is not None and "angle_deg" in r]
                angle = float(got[0]) if got else self.session.angles_deg[a]
                T, op = self.operator(angle)
                for b in todo:
                    self.bracket(b, T, op, darks, angle)
                    rec = self._record(b.key)
                    if rec.get("skip") in ("no spot", "spot off the hit") or "skip" not in rec:
                        checked += 1
                        failed += rec.get("skip") in ("no spot", "spot off the hit")
                    if checked >= 8 and failed >= 0.75 * checked:
                        raise CalibrationError(self._mismatch(failed, checked))
        finally:
            self.bar.close()
        return brackets

    def _record(self, key: int) -> dict:
        j = self.view_path(key, ".json")
        if j.is_file():
            return json.loads(j.read_text())
        with np.load(self.view_path(key, ".npz"), allow_pickle=False) as z:
            return json.loads(str(z["meta"]))

    def _mismatch(self, failed: int, checked: int) -> str:
        return (f"the mesh, its pose or the calibration does not match the frames: for {failed} "
                f"of {checked} laser hits the spot in the image is not where the calibrated ray "
                f"meets the mesh (wrong mesh or mesh pose? see --mesh and calibration.json's "
                f"object.T_turntable_from_mesh)")


def resample_session(session_dir, calibration, mesh, atlas, radiometry, out_dir, *,
                     options: ResampleOptions | None = None, progress: bool = True,
                     log=None) -> dict:
    """Resample a capture session into an impulse dataset v1 folder (module docstring).

    Args:
        session_dir: the ``rig capture`` session folder.
        calibration: ``calibration.json`` (its camera must be the session's).
        mesh: the object's mesh file (mm, mesh frame of ``object.T_turntable_from_mesh``).
        atlas: ``atlas.npz`` built on that mesh (``torchsss atlas``).
        radiometry: ``radiometry.json`` (:mod:`~torchsss.capture.radiometry`).
        out_dir: the dataset folder (created; an unfinished one with the same inputs resumes).
        options: :class:`ResampleOptions`.
        progress: a progress bar on stderr.
        log: callable taking one line of progress text (or None).

    Returns:
        a summary: impulses written, brackets used and skipped (by reason), timings, frames/s.
    """
    from torchsss.capture.calibfile import read_calibration
    from torchsss.capture.radiometry import read_radiometry
    from torchsss.capture.session_frames import CaptureSession
    from torchsss.geometry.atlas import Atlas, AtlasError

    opt = options or ResampleOptions()
    t_start = time.perf_counter()
    session = CaptureSession(session_dir)
    cal = read_calibration(calibration)
    _check_session_calibration(session, cal, opt.allow_other_session)
    rad = read_radiometry(radiometry)
    for w in session.wavelengths_nm:
        rad.channel(w, Path(radiometry).name)
    try:
        atl = Atlas.load(atlas)
    except AtlasError as exc:
        raise CalibrationError(str(exc)) from None
    check_mesh_matches_atlas(mesh, atl)
    out = Path(out_dir)
    config = _config(session, calibration, mesh, atlas, radiometry, opt)
    rpath = out / RESAMPLE_FILE
    if rpath.is_file():
        old = json.loads(rpath.read_text())
        oc = old.get("config", {})
        if oc != json.loads(json.dumps(config)):
            diff = sorted(k for k in set(oc) | set(config)
                          if oc.get(k) != json.loads(json.dumps(config.get(k))))
            raise CalibrationError(f"{str(out)!r} holds a resampling of other inputs (they differ "
                                   f"in {diff}); give another --out")
        if (out / "manifest.json").is_file() and old.get("summary"):
            return old["summary"]
    elif out.exists() and any(out.iterdir()):
        raise CalibrationError(f"{str(out)!r} is not empty and holds no resampling")
    else:
        out.mkdir(parents=True, exist_ok=True)
        write_json(rpath, {"config": config, "summary": None})
    (out / VIEWS_DIR).mkdir(exist_ok=True)
    run = _Run(session, cal, atl, rad, opt, out, progress, log)
    t_loop = time.perf_counter()
    brackets = run.run()
    loop_s = time.perf_counter() - t_loop
    summary = _finish(run, brackets, out, atlas)
    summary["timings"] = {k: round(v, 3) for k, v in run.timing.items()}
    summary["timings"].update(loop_s=round(loop_s, 3),
                              total_s=round(time.perf_counter() - t_start, 3))
    summary["frames_read"] = run.frames_read
    summary["frames_per_s"] = run.frames_read / loop_s if loop_s > 0 and run.frames_read else None
    write_json(rpath, {"config": config, "summary": summary})
    write_json(out / "manifest.json", summary.pop("_manifest"))
    shutil.rmtree(out / VIEWS_DIR, ignore_errors=True)
    return summary


def _spot_statistics(run: _Run, groups) -> dict:
    """The spots' offsets from the calibrated hits' projections over every used bracket: the
    mean along the laser rays' image direction (a depth error of the mesh, its pose or scale
    moves every spot along it) and the RMS offset [px]."""
    off, epi, ppm, tex = [], [], [], []
    for keys in groups.values():
        for k in keys:
            meta = run._record(k)
            off.append(meta["spot_offset_px"])
            epi.append(meta["epipolar"])
            ppm.append(meta["px_per_mm"])
            tex.append(meta["texel_px"])
    if not off:
        return {"n": 0}
    off, epi = np.asarray(off, np.float64), np.asarray(epi, np.float64)
    along = np.sum(off * epi, axis=1)
    n = len(along)
    return {"n": n, "along_mean_px": float(along.mean()),
            "along_se_px": float(along.std(ddof=1) / math.sqrt(n)) if n > 1 else float("inf"),
            "rms_px": float(np.sqrt(np.mean(np.sum(off * off, axis=1)))),
            "px_per_mm": float(np.median(ppm)), "texel_px": float(np.median(tex))}


def _check_spot_offsets(run: _Run, groups) -> None:
    """An error when the spots sit, over the whole session, systematically off the hits the
    calibrated rays make on the mesh (>= 4 hits): a mean offset along the rays' image direction
    beyond ``max(1.5 px, 3 standard errors)`` (the object nearer or farther than the mesh pose
    says), or an RMS offset beyond ``1 px + half the hit texel's width`` (the glow's centre is
    within about half a texel of the hit on a simulated object, within a mean free path on a
    real one)."""
    st = _spot_statistics(run, groups)
    if st["n"] < 4:
        return
    along, se = st["along_mean_px"], st["along_se_px"]
    if abs(along) > max(1.5, 3.0 * se):
        mm = along / max(st["px_per_mm"], 1e-12)
        raise CalibrationError(
            f"the mesh, its pose or the calibration does not match the frames: the laser spots "
            f"lie on average {abs(mm):.2f} mm {'beyond' if mm > 0 else 'short of'} where the "
            f"calibrated rays meet the mesh ({along:+.1f} px along the rays over {st['n']} "
            f"hits; wrong mesh, scale or object.T_turntable_from_mesh?)")
    limit = 1.0 + 0.5 * st["texel_px"]
    if st["rms_px"] > limit:
        raise CalibrationError(
            f"the mesh, its pose or the calibration does not match the frames: the laser spots "
            f"are {st['rms_px']:.1f} px (RMS over {st['n']} hits) from where the calibrated rays "
            f"meet the mesh, more than {limit:.1f} px (wrong mesh or "
            f"object.T_turntable_from_mesh?)")


def _finish(run: _Run, brackets, out: Path, atlas_path) -> dict:
    """Fuse the views per (channel, hit texel), write the impulses, mesh, atlas and manifest."""
    from torchsss.io.exr import write_exr

    atlas = run.atlas
    H, W = atlas.H, atlas.W
    valid = atlas.valid_index
    skipped = Counter()
    details: dict[str, list] = {}
    groups: dict[tuple, list] = {}
    frames_bad = Counter()
    for b in brackets:
        if b.kind != "light":
            continue
        rec = run._record(b.key)
        frames_bad["missing"] += rec.get("frames_missing", 0)
        frames_bad["unreadable"] += rec.get("frames_unreadable", 0)
        if "skip" in rec:
            skipped[rec["skip"]] += 1
            details.setdefault(rec["skip"], []).append(
                {"angle_deg": b.angle_deg, "wavelength_nm": b.wavelength_nm,
                 "point": list(b.point), "detail": rec.get("detail", "")})
            continue
        groups.setdefault((rec["channel"], tuple(rec["hit_texel"])), []).append(b.key)
    for p in sorted((out / VIEWS_DIR).glob("darks_*.json")):
        frames_bad.update(json.loads(p.read_text()))
    checked = sum(len(v) for v in groups.values()) + skipped["no spot"] + \
        skipped["spot off the hit"]
    failed = skipped["no spot"] + skipped["spot off the hit"]
    if checked >= 3 and failed > 0.5 * checked:
        raise CalibrationError(run._mismatch(failed, checked))
    _check_spot_offsets(run, groups)
    if not groups:
        why = ", ".join(f"{n} {r}" for r, n in skipped.most_common()) or "no light brackets"
        raise CalibrationError(f"no impulse could be resampled from {run.session.folder}: "
                               f"{why}")
    (out / "impulses").mkdir(exist_ok=True)
    entries = []
    hit_saturated = 0
    for (c, rc), keys in sorted(groups.items(), key=lambda kv: (kv[0][0], min(kv[1]))):
        metas, vals, sigs, masks = [], [], [], []
        for k in keys:
            with np.load(run.view_path(k, ".npz"), allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
                v = np.zeros(valid.size)
                s = np.zeros(valid.size)
                m = np.zeros(valid.size, bool)
                v[z["texels"]] = z["response"] / meta["flux"]
                s[z["texels"]] = z["sigma"] / meta["flux"]
                m[z["texels"]] = True
            metas.append(meta)
            hit_saturated += bool(meta["hit_saturated"])
            vals.append(v)
            sigs.append(s)
            masks.append(m)
        val, sig, seen = fuse_views(vals, sigs, masks)
        flux = float(np.mean([mt["flux"] for mt in metas]))
        iid = f"{len(entries):06d}"
        img = np.zeros((3, H * W), np.float32)
        img[0, valid] = np.where(seen, val * flux, 0.0)
        img[1, valid] = seen
        img[2, valid] = np.where(seen, sig * flux, 0.0)
        write_exr(out / "impulses" / f"{iid}.exr", img.reshape(3, H, W),
                  ["response", "mask", "sigma"],
                  attrs={"id": iid, "channel": int(c), "wavelength_nm": float(run.wl[c]),
                         "flux_w": flux, "units": "W mm^-2", "views": len(keys)})
        pos = np.mean([mt["hit_position_mm"] for mt in metas], axis=0)
        nrm = np.sum([mt["hit_normal"] for mt in metas], axis=0)
        nrm = nrm / np.linalg.norm(nrm)
        entries.append({
            "id": iid, "file": f"impulses/{iid}.exr", "hit_texel": [int(rc[0]), int(rc[1])],
            "hit_position_mm": [float(x) for x in pos], "hit_normal": [float(x) for x in nrm],
            "channel": int(c), "flux": flux,
            "views": [{"angle_deg": mt["angle_deg"], "wavelength_nm": mt["wavelength_nm"],
                       "point": mt["point"], "flux": mt["flux"],
                       "cos_incidence": mt["cos_incidence"],
                       "hit_position_mm": mt["hit_position_mm"],
                       "spot_miss_px": round(mt["spot_miss_px"], 3)} for mt in metas]})
    with open(atlas_path, "rb") as src, atomic_write(out / "atlas.npz", "wb") as dst:
        shutil.copyfileobj(src, dst)
    _write_atlas_mesh(out / "mesh.ply", atlas)
    manifest = {
        "format": "torchsss-impulse-dataset", "version": 1, "mesh": "mesh.ply",
        "atlas": "atlas.npz", "texture_size": [H, W],
        "wavelengths_nm": [float(w) for w in run.wl],
        "units": {"length": "mm", "flux": "W", "response": "W mm^-2"},
        "eta": float(run.opt.eta), "physics": "measured", "resample": RESAMPLE_FILE,
        "session_id": run.session.session_id, "impulses": entries,
    }
    light = [b for b in brackets if b.kind == "light"]
    return {"root": str(out), "impulses": len(entries), "brackets": len(light),
            "brackets_used": sum(len(v) for v in groups.values()),
            "fused_impulses": sum(1 for v in groups.values() if len(v) > 1),
            "skipped": dict(skipped), "skipped_detail": details,
            "spots": _spot_statistics(run, groups),
            "frames_missing": frames_bad["missing"],
            "frames_unreadable": frames_bad["unreadable"],
            "hit_texel_unmeasured": hit_saturated, "_manifest": manifest}
