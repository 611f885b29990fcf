"""The virtual rig's scene: what the calibrated rig's camera sees of a simulated object.

:func:`render_virtual_scene` renders, for every turntable reading, laser and galvo point of a
capture plan, the camera image of a simulated object (a dataset that
:func:`torchsss.simulate.simulate_dataset` wrote; its :func:`~torchsss.simulate.ground_truth`
is the truth operator) on the true rig (:class:`~torchsss.capture.virtual.VirtualRig`):

1. the true galvo ray meets the mesh posed on the table (``T_turntable_from_mesh``): the hit
   texel, incidence angle and the flux entering ``P F_t(theta_i, eta)``;
2. the simulator's truth response of an impulse at that texel (exitant radiant exitance per
   texel, W mm^-2) is carried from texels into pixels through the true camera model
   (distortion included): every pixel is cast as ``s x s`` jittered rays (first hit: occlusion),
   each sample reading the texel it sees; the pixel's radiance is ``M / pi`` (Lambertian)
   averaged over its samples (the texel field is taken as constant over each texel's footprint:
   the simulator's resolution);
3. radiance becomes counts per mW per ms with the camera's radiometric scale (chosen so the
   plan's brightest pixel reaches ``peak_fraction`` of the sensor's range at the middle
   exposure).

It writes ``scene.json`` + ``frames/*.npy`` (read by ``rig``'s emulated camera, which adds shot
and read noise, the dark level, clipping and quantization: rig never imports torch),
``radiometry.json`` (the truth, for ``torchsss resample``) and ``truth.json`` (each frame's true
hit). :func:`write_direct_dataset` writes the simulator's own dataset of the same hits (its
HDR camera model in texture space, the texels the camera sees at that reading) to compare a
resampled dataset with, and :func:`capture_virtual_session` runs ``rig``'s emulators and a
capture session in this process (tests and benchmarks; ``scripts/capture_chain`` runs the CLIs).
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np

from torchsss.capture.errors import CalibrationError
from torchsss.capture.hdr import SensorNoise
from torchsss.io.files import atomic_write, write_json, write_text

__all__ = ["render_virtual_scene", "write_direct_dataset", "capture_virtual_session",
           "rig_toml", "turntable_angle", "truth_calibration", "compare_with_direct",
           "SCENE_FORMAT"]

SCENE_FORMAT = "rig-virtual-scene"


def turntable_angle(angle_deg: float, steps_per_rev: int) -> float:
    """The reading the turntable reaches for ``angle_deg`` (whole steps), as the rig records it."""
    s = int(round(float(angle_deg) * steps_per_rev / 360.0)) % int(steps_per_rev)
    return s * 360.0 / steps_per_rev


def _camera_from_mesh(rig, angle_deg: float, T_turntable_from_mesh) -> np.ndarray:
    from torchsss.capture.virtual import rigid, rot_z

    return (np.asarray(rig.T_cam_from_turntable) @ rigid(rot_z(math.radians(angle_deg)), [0, 0, 0])
            @ np.asarray(T_turntable_from_mesh, np.float64))


def _fresnel_t(cos_i: float, eta: float) -> float:
    import torch

    from torchsss.physics.optics import fresnel_transmittance

    return float(fresnel_transmittance(torch.tensor(float(cos_i), dtype=torch.float64), eta))


def truth_calibration(rig, T_turntable_from_mesh, *, session_id: str | None = None):
    """The rig's true geometry as a :class:`~torchsss.capture.calibfile.Calibration` (what a
    perfect calibration would give; tests use it to separate resampling from calibration)."""
    from torchsss.capture.calibfile import Calibration, TurntablePose

    T = np.asarray(rig.T_cam_from_turntable, np.float64)
    return Calibration(rig.camera, TurntablePose(T[:3, 2].copy(), T[:3, 3].copy(), T), rig.galvo,
                       np.asarray(T_turntable_from_mesh, np.float64), "user", rig.board, {},
                       {"frames": "virtual rig truth", "session_id": session_id})


def render_virtual_scene(out_dir, object_dir, rig, *, T_turntable_from_mesh, angles_deg,
                         wavelengths_nm, points, power_mw: float, exposures_ms,
                         saturation: float = 65535.0, noise: SensorNoise | None = None,
                         dark_level: float = 100.0, state: str = "../scene.state",
                         steps_per_rev: int = 36000, supersample: int = 8,
                         peak_fraction: float = 0.5, laser_power_scale: float = 1.0,
                         seed: int = 0, progress: bool = False) -> dict:
    """Render a plan's frames of a simulated object (module docstring).

    Args:
        out_dir: the scene folder (``scene.json``, ``frames/``, ``radiometry.json``,
            ``truth.json``).
        object_dir: a simulated impulse dataset (its truth operator, mesh and atlas).
        rig: the true :class:`~torchsss.capture.virtual.VirtualRig` (camera, turntable, galvo).
        T_turntable_from_mesh: ``(4, 4)`` the object's true pose on the table.
        angles_deg, wavelengths_nm, points: the plan's readings, lasers (channels of the
            object) and galvo steps ``(x, y)``.
        power_mw, exposures_ms: the plan's laser power and exposures (for the scale).
        saturation, noise, dark_level: the emulated sensor (``noise``: gain and read noise).
        state: the emulators' scene file, relative to ``out_dir`` (or absolute).
        steps_per_rev: the turntable's resolution (readings are whole steps).
        supersample: jittered rays per pixel side.
        peak_fraction: the brightest pixel at the middle exposure, as a fraction of the range.
        laser_power_scale: the true power delivered per unit set.
        seed: seeds the sample jitter.

    Returns:
        a summary (frames, hits, misses, the radiometric scales).
    """
    from torchsss.capture.radiometry import ChannelRadiometry, Radiometry, write_radiometry
    from torchsss.capture.scene import MeshScene, laser_hit, view_operator
    from torchsss.simulate import ground_truth

    noise = noise or SensorNoise(1.0, 3.0)
    out = Path(out_dir)
    (out / "frames").mkdir(parents=True, exist_ok=True)
    sim = ground_truth(object_dir)
    atlas = sim.atlas
    scene = MeshScene(atlas)
    obj_wl = [float(w) for w in sim.field.wavelengths_nm]
    chan = {}
    for w in wavelengths_nm:
        near = [k for k, v in enumerate(obj_wl) if abs(v - float(w)) < 0.5]
        if not near:
            raise CalibrationError(f"render_virtual_scene(): the object has no channel at "
                                   f"{w} nm (it has {obj_wl})")
        chan[int(w)] = near[0]
    eta = float(sim.field.eta)
    rng = np.random.default_rng(seed)
    frames, hits_by_channel = [], {c: [] for c in chan.values()}
    ops = {}
    for a in angles_deg:
        aq = turntable_angle(a, steps_per_rev)
        T = _camera_from_mesh(rig, aq, T_turntable_from_mesh)
        ops[aq] = (T, view_operator(rig.camera, T, scene, supersample=supersample, full=True,
                                    rng=rng))
        for w in wavelengths_nm:
            for x, y in points:
                o, d = rig.galvo.rays([[x, y]])
                h = laser_hit(scene, o[0], d[0], T, max_incidence_deg=89.9)
                rec = {"angle_deg": aq, "wavelength_nm": int(w), "x": int(x), "y": int(y),
                       "channel": chan[int(w)], "hit": None}
                if not isinstance(h, str):
                    f_per_mw = 1e-3 * laser_power_scale * _fresnel_t(h.cos_incidence, eta)
                    rec["hit"] = {"texel": list(h.texel_rc), "position_mm": h.position_mm.tolist(),
                                  "normal": h.normal.tolist(), "cos_incidence": h.cos_incidence,
                                  "flux_per_mw": f_per_mw}
                    hits_by_channel[chan[int(w)]].append(tuple(h.texel_rc))
                else:
                    rec["miss"] = h
                frames.append(rec)
    # truth responses per unit flux of every hit texel, channel by channel
    unit = {}
    for c, rcs in hits_by_channel.items():
        uniq = sorted(set(rcs))
        if uniq:
            R = sim.impulse_responses(c, uniq, np.ones(len(uniq)))
            for rc, r in zip(uniq, R, strict=True):
                unit[(c, rc)] = r.reshape(-1)[scene.valid]
        sim.release(c)
    keys = sorted(unit)
    with atomic_write(out / "truth_responses.npz", "wb", suffix=".npz", fsync=False) as fh:
        np.savez_compressed(fh, channel=np.asarray([k[0] for k in keys], np.int64).reshape(-1),
                            texel=np.asarray([k[1] for k in keys], np.int64).reshape(-1, 2),
                            response=np.asarray([unit[k] for k in keys], np.float64).reshape(
                                len(keys), -1))
    # images of radiance per mW [W mm^-2 sr^-1 per mW] on each angle's window
    images = []
    for rec in frames:
        if rec["hit"] is None:
            images.append(None)
            continue
        _, op = ops[rec["angle_deg"]]
        M = unit[(rec["channel"], tuple(rec["hit"]["texel"]))]
        r0, r1, c0, c1 = op.roi
        img = np.zeros((r1 - r0) * (c1 - c0))
        img[op.pixels] = op.R @ (M[op.texels] * rec["hit"]["flux_per_mw"] / math.pi)
        images.append(img.reshape(r1 - r0, c1 - c0))
    t_mid = float(np.median(np.asarray(exposures_ms, np.float64)))
    scales = {}
    for w in wavelengths_nm:
        peak = max((float(im.max()) for im, r in zip(images, frames, strict=True)
                    if im is not None and r["wavelength_nm"] == int(w)), default=0.0)
        if peak <= 0:
            scales[int(w)] = 1.0
            continue
        scales[int(w)] = peak_fraction * (saturation - dark_level) / (peak * power_mw * t_mid)
    index = []
    for k, (rec, im) in enumerate(zip(frames, images, strict=True)):
        entry = {"angle_deg": rec["angle_deg"], "wavelength_nm": rec["wavelength_nm"],
                 "x": rec["x"], "y": rec["y"], "file": None, "window": None}
        if im is not None:
            name = f"frames/{k:06d}.npy"
            with atomic_write(out / name, "wb", suffix=".npy", fsync=False) as fh:
                np.save(fh, (im * scales[rec["wavelength_nm"]]).astype(np.float32))
            entry["file"] = name
            entry["window"] = list(ops[rec["angle_deg"]][1].roi)
        index.append(entry)
        if progress and k % 10 == 0:
            print(f"[virtual scene] frame {k + 1}/{len(frames)}", file=sys.stderr, flush=True)
    w_px, h_px = rig.camera.image_size
    write_json(out / "scene.json", {
        "format": SCENE_FORMAT, "version": 1, "state": str(state), "image_size": [w_px, h_px],
        "sensor": {"gain_e_per_count": noise.gain_e_per_count,
                   "read_noise_counts": noise.read_noise_counts,
                   "dark_level_counts": float(dark_level)},
        "units": "counts per mW of laser power per ms of exposure, above the dark level",
        "frames": index})
    rad = Radiometry(noise, tuple(ChannelRadiometry(float(w), scales[int(w)], laser_power_scale)
                                  for w in wavelengths_nm), float(dark_level),
                     {"virtual_scene": str(out.resolve())})
    write_radiometry(out / "radiometry.json", rad)
    visible = {}
    for aq, (_, op) in ops.items():
        ok = op.cos_view >= math.cos(math.radians(80.0))
        visible[f"{aq:.6f}"] = op.texels[ok].tolist()
    write_json(out / "truth.json", {
        "object": str(Path(object_dir).resolve()), "eta": eta, "rig": rig.to_dict(),
        "T_turntable_from_mesh": np.asarray(T_turntable_from_mesh).tolist(),
        "power_mw": float(power_mw), "steps_per_rev": int(steps_per_rev),
        "counts_per_ms_per_radiance": {str(k): v for k, v in scales.items()},
        "frames": frames, "visible_texels": visible})
    n_hit = sum(r["hit"] is not None for r in frames)
    return {"frames": len(frames), "hits": n_hit, "misses": len(frames) - n_hit,
            "counts_per_ms_per_radiance": scales, "eta": eta}


def write_direct_dataset(out_dir, scene_dir, *, views=None, camera=None, seed: int = 0) -> dict:
    """The simulator's impulse dataset of the virtual scene's hits (same hit texels and flux,
    masked to the texels the camera sees at each reading), with ``truth/``.

    Args:
        out_dir: the dataset folder (created, empty).
        scene_dir: a folder :func:`render_virtual_scene` wrote.
        views: ``(angle_deg, wavelength_nm, x, y)`` of the frames to include, in this order
            (default every frame with a hit).
        camera: the simulator's :class:`~torchsss.simulate.HDRCamera` (default one).
        seed: the noise seed (per impulse ``(seed, index)``).
    """
    import shutil

    from torchsss.capture.scene import MeshScene
    from torchsss.geometry.atlas import Atlas
    from torchsss.io.exr import write_exr
    from torchsss.simulate import HDRCamera

    scene_dir = Path(scene_dir)
    truth = json.loads((scene_dir / "truth.json").read_text())
    obj = Path(truth["object"])
    atlas = Atlas.load(obj / "atlas.npz")
    mesh_scene = MeshScene(atlas)
    wl = [float(w) for w in json.loads((obj / "manifest.json").read_text())["wavelengths_nm"]]
    with np.load(scene_dir / "truth_responses.npz", allow_pickle=False) as z:
        unit = {(int(c), (int(t[0]), int(t[1]))): r
                for c, t, r in zip(z["channel"], z["texel"], z["response"], strict=True)}
    cam = camera or HDRCamera()
    H, W = atlas.H, atlas.W
    valid = atlas.valid_index
    face_id = np.asarray(atlas.face_id).reshape(-1)
    by_key = {(round(f["angle_deg"], 3), f["wavelength_nm"], f["x"], f["y"]): f
              for f in truth["frames"] if f["hit"] is not None}
    if views is None:
        chosen = list(by_key.values())
    else:
        chosen = []
        for v in views:
            k = (round(float(v[0]), 3), int(v[1]), int(v[2]), int(v[3]))
            if k not in by_key:
                raise CalibrationError(f"write_direct_dataset(): the virtual scene has no hit at "
                                       f"{k}")
            chosen.append(by_key[k])
    out = Path(out_dir)
    (out / "impulses").mkdir(parents=True, exist_ok=True)
    (out / "truth" / "impulses").mkdir(parents=True, exist_ok=True)
    shutil.copyfile(obj / "atlas.npz", out / "atlas.npz")
    shutil.copyfile(obj / "mesh.ply", out / "mesh.ply")
    entries = []
    for k, f in enumerate(chosen):
        c = f["channel"]
        rc = tuple(f["hit"]["texel"])
        flux = f["hit"]["flux_per_mw"] * truth["power_mw"]
        r = np.zeros(H * W)
        r[valid] = unit[(c, rc)] * flux
        r = r.reshape(H, W)
        vis = np.zeros(H * W, bool)
        vis[valid[np.asarray(truth["visible_texels"][f"{f['angle_deg']:.6f}"], int)]] = True
        vis = vis.reshape(H, W)
        shot = cam.capture(r, vis, np.random.default_rng([seed, k]))
        iid = f"{k:06d}"
        attrs = {"id": iid, "channel": c, "wavelength_nm": wl[c], "flux_w": flux,
                 "units": "W mm^-2"}
        write_exr(out / "truth" / "impulses" / f"{iid}.exr", r[None].astype(np.float32),
                  ["response"], attrs=attrs)
        img = np.stack([shot["response"], shot["mask"].astype(np.float32), shot["sigma"]])
        write_exr(out / "impulses" / f"{iid}.exr", img, ["response", "mask", "sigma"],
                  attrs=attrs)
        # the simulator's hit normal: the texel's triangle normal, outward
        normal = mesh_scene.face_normals[face_id[rc[0] * W + rc[1]]]
        entries.append({"id": iid, "file": f"impulses/{iid}.exr",
                        "truth": f"truth/impulses/{iid}.exr", "hit_texel": [int(rc[0]), int(rc[1])],
                        "hit_position_mm": [float(x) for x in f["hit"]["position_mm"]],
                        "hit_normal": [float(x) for x in normal],
                        "channel": int(c), "flux": float(flux),
                        "views": [{"angle_deg": f["angle_deg"], "wavelength_nm": f["wavelength_nm"],
                                   "point": [f["x"], f["y"]]}]})
    write_json(out / "manifest.json", {
        "format": "torchsss-impulse-dataset", "version": 1, "mesh": "mesh.ply",
        "atlas": "atlas.npz", "texture_size": [H, W], "wavelengths_nm": wl,
        "units": {"length": "mm", "flux": "W", "response": "W mm^-2"}, "eta": truth["eta"],
        "impulses": entries})
    return {"root": str(out), "impulses": len(entries)}


def rig_toml(*, projector: str, turntable: str, scene: str, angles_deg, wavelengths_nm, points,
             exposures_ms, power_mw: float, steps_per_rev: int = 36000, width: int = 640,
             height: int = 480, saturation: float = 65535.0, seed: int = 0,
             calibration=(), fsync: bool = True, compression: str = "zip",
             watchdog_ms: int = 2000) -> str:
    """A ``rig.toml`` for a capture of the emulated rig with a virtual scene's camera."""
    def lst(v):
        return "[" + ", ".join(json.dumps(x) for x in v) + "]"

    pts = "[" + ", ".join(f"[{int(x)}, {int(y)}]" for x, y in points) + "]"
    return (f'[projector]\nport = {json.dumps(str(projector))}\nwatchdog_ms = {watchdog_ms}\n\n'
            f'[turntable]\nport = {json.dumps(str(turntable))}\nsteps_per_rev = {steps_per_rev}\n\n'
            f'[camera]\nkind = "emulated"\nscene = {json.dumps(str(scene))}\nwidth = {width}\n'
            f'height = {height}\nsaturation = {float(saturation)}\nseed = {seed}\n\n'
            f'[plan]\nangles_deg = {lst(float(a) for a in angles_deg)}\n'
            f'wavelengths_nm = {lst(int(w) for w in wavelengths_nm)}\npoints = {pts}\n'
            f'exposures_ms = {lst(float(e) for e in exposures_ms)}\npower_mw = {float(power_mw)}\n'
            f'dark_frames = true\n\n'
            f'[session]\ncompression = "{compression}"\nfsync = {str(bool(fsync)).lower()}\n'
            f'min_free_mb = 16\ncalibration = {lst(str(c) for c in calibration)}\n')


def capture_virtual_session(session_dir, emu_dir, scene_json, *, angles_deg, wavelengths_nm,
                            points, exposures_ms, power_mw: float, steps_per_rev: int = 36000,
                            calibration=(), seed: int = 0, progress: bool = False,
                            fsync: bool = False) -> dict:
    """Run ``rig``'s emulators in ``emu_dir`` and a capture session of the plan into
    ``session_dir`` with the virtual scene's camera (``scene_json``, whose ``state`` must be
    ``emu_dir/scene.state``). Returns the session's summary."""
    from rig.config import parse_config
    from rig.emulators import EmulatorSet
    from rig.session import Session

    emu = EmulatorSet(emu_dir, steps_per_rev=steps_per_rev)
    with emu:
        text = rig_toml(projector=emu.projector.port, turntable=emu.turntable.port,
                        scene=str(Path(scene_json).resolve()), angles_deg=angles_deg,
                        wavelengths_nm=wavelengths_nm, points=points, exposures_ms=exposures_ms,
                        power_mw=power_mw, steps_per_rev=steps_per_rev, seed=seed,
                        calibration=calibration, fsync=fsync)
        cfg_path = Path(emu_dir) / "rig.toml"
        write_text(cfg_path, text)
        cfg = parse_config(text, base=Path(emu_dir), path=str(cfg_path))
        return Session(session_dir, cfg, progress=progress).run()


def _view_key(v) -> tuple:
    p = v.get("point", [v.get("x"), v.get("y")])
    return (round(float(v["angle_deg"]), 3), int(v["wavelength_nm"]), int(p[0]), int(p[1]))


def compare_with_direct(resampled_dir, direct_dir, scene_dir) -> dict:
    """How a resampled dataset of a virtual capture agrees with the direct one of the same hits.

    Per resampled impulse (matched to the direct impulse of its first view), over the texels
    observed in both, per unit flux: ``rel`` = ``||r - d|| / ||d||``, ``noise`` = the relative
    L2 the two sigmas explain (``sqrt(sum sigma_r^2 + sigma_d^2) / ||d||``), ``excess`` =
    ``sqrt(max(rel^2 - noise^2, 0))`` (what noise does not explain), ``vs_truth`` = resampled
    against the noiseless truth, and ``z_std``: the std of ``(r - truth) / sigma_r`` (1 when the
    resampled sigma is right and the error is noise), ``z_std_far`` the same over the texels
    below 1 % of the impulse's peak (where noise, not the texel discretization, dominates).
    Hit errors: each view's resampled hit position against the true
    ray's hit [mm]. Returns the lists and their medians, 90th percentiles and maxima.
    """
    from torchsss.data.dataset import ImpulseDataset

    res = ImpulseDataset(resampled_dir)
    dr = ImpulseDataset(direct_dir)
    truth = json.loads((Path(scene_dir) / "truth.json").read_text())
    true_hit = {_view_key(f): f["hit"] for f in truth["frames"] if f["hit"] is not None}
    direct_of = {}
    for i, e in enumerate(dr.entries):
        direct_of.setdefault(_view_key(e["views"][0]), i)
    rows, hit_err = [], []
    for i, e in enumerate(res.entries):
        for v in e.get("views", []):
            h = true_hit.get(_view_key(v))
            if h is not None:
                hit_err.append(float(np.linalg.norm(np.asarray(v["hit_position_mm"])
                                                     - np.asarray(h["position_mm"]))))
        j = direct_of.get(_view_key(e["views"][0]))
        if j is None:
            continue
        a, b = res[i], dr[j]
        m = (a["mask"] & b["mask"]).numpy()
        ra, sa = a["response"].numpy()[m] / a["flux"], a["sigma"].numpy()[m] / a["flux"]
        rb, sb = b["response"].numpy()[m] / b["flux"], b["sigma"].numpy()[m] / b["flux"]
        tr = b["truth"].numpy()[m] / b["flux"]
        nd = float(np.linalg.norm(rb))
        rel = float(np.linalg.norm(ra - rb)) / nd
        noise = float(np.sqrt(np.sum(sa * sa + sb * sb))) / nd
        z = (ra - tr) / np.maximum(sa, 1e-300)
        far = tr < 0.01 * tr.max()
        rows.append({"id": e["id"], "direct_id": dr.entries[j]["id"], "texels": int(m.sum()),
                     "rel": rel, "noise": noise, "excess": math.sqrt(max(rel * rel - noise * noise,
                                                                         0.0)),
                     "vs_truth": float(np.linalg.norm(ra - tr) / np.linalg.norm(tr)),
                     "direct_vs_truth": float(np.linalg.norm(rb - tr) / np.linalg.norm(tr)),
                     "z_std": float(np.std(z)),
                     "z_std_far": float(np.std(z[far])) if far.any() else None,
                     "flux_ratio": a["flux"] / b["flux"]})

    def stats(xs):
        xs = np.asarray(xs, np.float64)
        if xs.size == 0:
            return {"median": None, "p90": None, "max": None}
        return {"median": float(np.median(xs)), "p90": float(np.percentile(xs, 90)),
                "max": float(xs.max())}

    return {"impulses": rows, "matched": len(rows),
            "rel": stats([r["rel"] for r in rows]), "noise": stats([r["noise"] for r in rows]),
            "excess": stats([r["excess"] for r in rows]),
            "vs_truth": stats([r["vs_truth"] for r in rows]),
            "z_std": stats([r["z_std"] for r in rows]),
            "z_std_far": stats([r["z_std_far"] for r in rows if r["z_std_far"] is not None]),
            "hit_error_mm": stats(hit_err), "hit_views": len(hit_err)}
