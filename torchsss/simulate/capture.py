"""Simulated impulse capture: :func:`simulate_dataset` writes an impulse dataset v1 folder.

The writer is resumable and atomic: ``simulation.json`` (the configuration and the hit plan) is
written first, every file goes through a temporary name and ``os.replace``, an impulse counts as
done when both its ``impulses/<id>.exr`` and ``truth/impulses/<id>.exr`` exist, and each
impulse's camera noise is seeded by ``(seed, impulse index)``. So a run killed at any point and
started again with the same arguments continues where it stopped and writes the same bytes an
uninterrupted run would. ``manifest.json`` is written last: its presence marks a finished dataset.
"""

from __future__ import annotations

import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np

from torchsss._checks import TorchSSSValueError
from torchsss.io.files import atomic_write, write_json
from torchsss.simulate.camera import HDRCamera, blue_noise_texels, visible_texels
from torchsss.simulate.diffusion import VoxelGrid
from torchsss.simulate.fields import DEFAULT_WAVELENGTHS_NM, make_field
from torchsss.simulate.surface import SurfaceSimulator

SIMULATION_FILE = "simulation.json"
_BATCH = 32


def _fmt_wl(w: float) -> str:
    return f"{w:g}nm"


def material_channels(wavelengths_nm) -> list[str]:
    """EXR channel names of ``truth/material.exr``: ``sigma_a.<wl>nm`` then
    ``sigma_s_prime.<wl>nm`` for each wavelength."""
    return ([f"sigma_a.{_fmt_wl(w)}" for w in wavelengths_nm]
            + [f"sigma_s_prime.{_fmt_wl(w)}" for w in wavelengths_nm])


def load_object(obj: str, *, size_mm: float = 30.0, n_faces: int = 5000, scale: float = 1.0):
    """``(mesh, spec)``: a built-in name (``geometry.mesh.builtin_names``) or a mesh file,
    welded into a watertight ``trimesh.Trimesh`` for voxelization."""
    import trimesh

    from torchsss.geometry.mesh import builtin, builtin_names, load_mesh, weld

    if obj in builtin_names() or obj.startswith("builtin:"):
        name = obj.split(":", 1)[1] if obj.startswith("builtin:") else obj
        mesh = builtin(name, size_mm=float(size_mm), n_faces=int(n_faces))
        spec = {"builtin": name, "size_mm": float(size_mm), "n_faces": int(n_faces)}
    else:
        p = Path(obj)
        if not p.is_file():
            raise TorchSSSValueError(
                f"simulate_dataset(): object must be a built-in ({', '.join(builtin_names())}) or "
                f"an existing mesh file; got {obj!r}"
            )
        mesh, _ = load_mesh(p, scale=scale)
        spec = {"file": str(p.resolve()), "scale": float(scale),
                "sha256": hashlib.sha256(p.read_bytes()).hexdigest()}
    v, f, _ = weld(np.asarray(mesh.vertices), np.asarray(mesh.faces))
    solid = trimesh.Trimesh(v, f, process=False)
    if not solid.is_watertight:
        raise TorchSSSValueError(
            f"simulate_dataset(): object must be a closed (watertight) surface to have an "
            f"interior; got {obj!r} with open edges"
        )
    if solid.volume < 0:
        solid.invert()
    return solid, spec


def _save_grid(path: Path, grid: VoxelGrid) -> None:
    with atomic_write(path, "wb", suffix=".npz") as fh:
        np.savez_compressed(fh, origin=grid.origin, pitch=np.float64(grid.pitch),
                            inside=grid.inside)


def load_grid(path) -> VoxelGrid:
    """The voxel grid saved in a dataset's ``truth/voxels.npz``."""
    with np.load(path, allow_pickle=False) as z:
        return VoxelGrid(z["origin"], float(z["pitch"]), z["inside"].astype(bool))


def _write_mesh(path: Path, atlas) -> None:
    import trimesh

    m = trimesh.Trimesh(atlas.vertices, atlas.faces, process=False,
                        visual=trimesh.visual.TextureVisuals(uv=atlas.uv))
    with atomic_write(path, None, suffix=".ply") as tmp:
        m.export(tmp, file_type="ply")


def _clean_temporaries(root: Path) -> None:
    for d in (root, root / "impulses", root / "truth", root / "truth" / "impulses"):
        if d.is_dir():
            for p in d.iterdir():
                if p.name.startswith(".") and ".tmp" in p.name and p.is_file():
                    p.unlink()


def _log_image(img: np.ndarray, decades: float = 6.0) -> np.ndarray:
    """log10 tone map of a non-negative image to [0, 1] over ``decades`` below its maximum."""
    pos = img[img > 0]
    if pos.size == 0:
        return np.zeros_like(img)
    top = np.log10(pos.max())
    return np.clip((np.log10(np.maximum(img, 1e-300)) - (top - decades)) / decades, 0.0, 1.0)


def write_preview(path, tiles: list[np.ndarray], cols: int = 4) -> None:
    """A PNG grid of ``(H, W)`` tiles already in [0, 1] (1-texel gaps)."""
    from torchsss.io.exr import write_png_preview

    up = max(1, -(-192 // max(tiles[0].shape)))  # small atlases: nearest-neighbour upscale
    tiles = [np.kron(t, np.ones((up, up))) for t in tiles]
    H, W = tiles[0].shape
    rows = -(-len(tiles) // cols)
    canvas = np.zeros((rows * (H + 1) - 1, cols * (W + 1) - 1))
    for k, t in enumerate(tiles):
        r, c = divmod(k, cols)
        canvas[r * (H + 1):r * (H + 1) + H, c * (W + 1):c * (W + 1) + W] = t
    write_png_preview(path, canvas[None], method="clamp", auto=False, srgb=False, cmap="magma")


def _progress(total: int, initial: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc="impulses", unit="imp", file=sys.stderr,
                disable=not enabled, dynamic_ncols=True)


def simulate_dataset(out_dir, *, object: str = "sphere", material: str = "marble-veined",
                     impulses: int = 64, seed: int = 0, size_mm: float = 30.0,
                     n_faces: int = 5000, mesh_scale: float = 1.0, voxel_mm: float = 0.5,
                     texels_per_mm: float = 1.0, wavelengths_nm=DEFAULT_WAVELENGTHS_NM,
                     flux_w: float = 1.0e-3, camera: HDRCamera | None = None,
                     view_dirs=None, fresnel_method: str = "polynomial", preview: bool = True,
                     progress: bool = True, workers: int = 1,
                     near_field: str = "analytic") -> dict:
    """Simulate laser impulses on an object and write an impulse dataset v1 folder.

    Args:
        out_dir: the dataset folder (created; an unfinished one with the same arguments resumes).
        object: a built-in mesh name (``sphere``, ``rounded_box``, ``torus``, ``thin_slab``,
            ``plate``) or a closed mesh file (mm, times ``mesh_scale``).
        material: a field preset (:func:`torchsss.simulate.fields.preset_names`).
        impulses: laser hits per wavelength (blue noise over the visible texels).
        seed: seeds the material field, the hits and the camera noise.
        size_mm, n_faces: size and triangle count of a built-in object.
        voxel_mm: diffusion grid pitch [mm]. texels_per_mm: atlas density.
        wavelengths_nm: the channels (default 635/532/476 nm).
        flux_w: flux entering per impulse [W].
        camera: the :class:`HDRCamera` (default: 1e6 e full well, 1:1e6 range, auto exposure).
        view_dirs: ``(V, 3)`` camera directions for visibility (default a turntable ring).
        fresnel_method: F_dr used for the boundary factor A.
        preview: write ``preview.png`` (material maps and a few log tone-mapped responses).
        progress: tqdm bar on stderr.
        workers: channels solved in parallel (forked processes, one channel each). Results do
            not depend on it.
        near_field: ``"analytic"`` (default) resolves the hit exactly: the Robin half-space
            solution of the hit's medium plus a voxel-solved smooth remainder, texels read as
            footprint means (:class:`~torchsss.simulate.surface.SurfaceSimulator`);
            ``"voxel"`` is the plain voxel solve (the peak texel 10-80 % off at 0.5 mm).

    Returns:
        a summary dict (``root``, ``manifest``, counts, timings in s, voxel count).
    """
    fn = "simulate_dataset"
    t_start = time.perf_counter()
    root = Path(out_dir)
    cam = camera if camera is not None else HDRCamera()
    wl = [float(w) for w in np.atleast_1d(np.asarray(wavelengths_nm, np.float64))]
    if not (isinstance(impulses, (int, np.integer)) and impulses >= 1):
        raise TorchSSSValueError(f"{fn}(): impulses must be an int >= 1; got {impulses!r}")
    for name, v in (("voxel_mm", voxel_mm), ("texels_per_mm", texels_per_mm),
                    ("flux_w", flux_w), ("size_mm", size_mm)):
        if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
            raise TorchSSSValueError(f"{fn}(): {name} must be a finite number > 0; got {v!r}")
    mesh, obj_spec = load_object(object, size_mm=size_mm, n_faces=n_faces, scale=mesh_scale)
    field = make_field(material, seed=seed, wavelengths_nm=wl, bounds=mesh.bounds)
    views = None if view_dirs is None else np.asarray(view_dirs, np.float64).tolist()
    config = {
        "format": "torchsss-simulation", "version": 1, "object": obj_spec,
        "material": material, "seed": int(seed), "impulses_per_wavelength": int(impulses),
        "voxel_mm": float(voxel_mm), "texels_per_mm": float(texels_per_mm),
        "wavelengths_nm": wl, "flux_w": float(flux_w), "camera": cam.to_dict(),
        "view_dirs": views, "fresnel_method": fresnel_method, "near_field": near_field,
        "bounds_mm": np.asarray(mesh.bounds).tolist(), "field": field.describe(),
    }
    root.mkdir(parents=True, exist_ok=True)
    sim_path = root / SIMULATION_FILE
    if sim_path.is_file():
        old = json.loads(sim_path.read_text())
        old_cfg = old.get("config", {})
        if old_cfg != json.loads(json.dumps(config)):
            diff = sorted(k for k in set(old_cfg) | set(config)
                          if old_cfg.get(k) != json.loads(json.dumps(config.get(k))))
            raise TorchSSSValueError(
                f"{fn}(): out_dir must be empty or hold the same simulation to resume; "
                f"{str(root)!r} holds one that differs in {diff}"
            )
    elif any(root.iterdir()):
        raise TorchSSSValueError(
            f"{fn}(): out_dir must be empty or an unfinished simulation to resume; "
            f"{str(root)!r} holds other files"
        )
    else:
        write_json(sim_path, {"config": config, "impulses": None})
    _clean_temporaries(root)

    # geometry: atlas, mesh with UVs, voxel grid (kept so the truth can be rebuilt exactly)
    from torchsss.geometry.atlas import Atlas, build_atlas
    from torchsss.io.exr import write_exr

    timings = {}
    t0 = time.perf_counter()
    atlas_path = root / "atlas.npz"
    if atlas_path.is_file():
        atlas = Atlas.load(atlas_path)
    else:
        atlas = build_atlas(mesh, float(texels_per_mm))
        atlas.save(atlas_path)
    if not (root / "mesh.ply").is_file():
        _write_mesh(root / "mesh.ply", atlas)
    grid_path = root / "truth" / "voxels.npz"
    if grid_path.is_file():
        grid = load_grid(grid_path)
    else:
        grid = VoxelGrid.from_mesh(mesh, float(voxel_mm))
        _save_grid(grid_path, grid)
    timings["geometry_s"] = time.perf_counter() - t0

    sim = SurfaceSimulator(grid, field, atlas, fresnel_method=fresnel_method,
                           near_field=near_field)
    H, W = sim.H, sim.W
    visible = visible_texels(atlas, mesh, views)
    # a texel the voxel surface cannot reach (no boundary face near it) has no truth: unseen
    unread = np.zeros(H * W, bool)
    unread[sim.valid[sim.readout.getnnz(axis=1) == 0]] = True
    visible &= ~unread.reshape(H, W)
    if not visible.any():
        raise TorchSSSValueError(f"{fn}(): the views must see some texel of the object; got none")
    vis_path = root / "truth" / "visibility.exr"
    if not vis_path.is_file():
        write_exr(vis_path, visible[None].astype(np.float32), ["visible"])
    mat_path = root / "truth" / "material.exr"
    if not mat_path.is_file():
        maps = np.zeros((2 * len(wl), H * W), np.float32)
        maps[:, sim.valid] = np.concatenate([sim.texel_sigma_a, sim.texel_sigma_s_prime])
        write_exr(mat_path, maps.reshape(-1, H, W), material_channels(wl),
                  attrs={"units": "mm^-1", "eta": float(field.eta), "preset": material})

    # the hit plan: blue noise over visible texels, per wavelength
    plan = json.loads(sim_path.read_text())["impulses"]
    if plan is None:
        cand = np.flatnonzero(visible.reshape(-1)[sim.valid])  # positions in the valid list
        if impulses > cand.size:
            raise TorchSSSValueError(
                f"{fn}(): impulses must be <= the {cand.size} visible texels; got {impulses}"
            )
        plan = []
        for c in range(len(wl)):
            pick = cand[blue_noise_texels(sim.positions[cand], int(impulses), seed=seed * 7919 + c)]
            for t in pick:
                flat = int(sim.valid[t])
                k = len(plan)
                plan.append({
                    "id": f"{k:06d}", "file": f"impulses/{k:06d}.exr",
                    "truth": f"truth/impulses/{k:06d}.exr",
                    "hit_texel": [flat // W, flat % W],
                    "hit_position_mm": [float(x) for x in sim.positions[t]],
                    "hit_normal": [float(x) for x in sim.normals[t]],
                    "channel": c, "flux": float(flux_w),
                    # saturated texels keep their clip level, a lower bound (HDRCamera.capture)
                    "censored": True,
                })
        write_json(sim_path, {"config": config, "impulses": plan})

    def done(e):
        return (root / e["file"]).is_file() and (root / e["truth"]).is_file()

    todo = [e for e in plan if not done(e)]
    bar = _progress(len(plan), len(plan) - len(todo), progress)
    job = _ChannelJob(root, sim, cam, visible, wl, int(seed))
    channels = [c for c in range(len(wl)) if any(e["channel"] == c for e in todo)]
    per_channel = {c: [e for e in todo if e["channel"] == c] for c in channels}
    t_solve = time.perf_counter()
    results = []
    if workers > 1 and len(channels) > 1:
        results = _run_parallel(job, per_channel, min(int(workers), len(channels)), bar)
    else:
        for c in channels:
            results.append(job(c, per_channel[c], bar.update))
    bar.close()
    stats = {"saturated_texels": sum(r["saturated"] for r in results),
             "below_floor_texels": sum(r["below_floor"] for r in results)}
    timings["solve_s"] = time.perf_counter() - t_solve
    timings["factor_s"] = [r["factor_s"] for r in results]

    manifest = {
        "format": "torchsss-impulse-dataset", "version": 1, "mesh": "mesh.ply",
        "atlas": "atlas.npz", "texture_size": [H, W], "wavelengths_nm": wl,
        "units": {"length": "mm", "flux": "W", "response": "W mm^-2"},
        "eta": float(field.eta), "physics": "diffusion",
        "truth": {"material": "truth/material.exr", "visibility": "truth/visibility.exr",
                  "voxels": "truth/voxels.npz", "material_preset": material},
        "simulation": SIMULATION_FILE,
        "impulses": plan,
    }
    if preview:
        _preview(root, sim, plan, wl)
    write_json(root / "manifest.json", manifest)
    timings["total_s"] = time.perf_counter() - t_start
    return {"root": str(root), "manifest": str(root / "manifest.json"), "impulses": len(plan),
            "written": len(todo), "voxels": grid.num_voxels, "texture_size": [H, W],
            "valid_texels": int(sim.valid.size), "visible_texels": int(visible.sum()),
            "timings": timings, **stats}


class _ChannelJob:
    """Solve and write every pending impulse of one channel (one multigrid set-up, batches of
    right-hand sides)."""

    def __init__(self, root, sim, cam, visible, wl, seed):
        self.root, self.sim, self.cam, self.visible, self.wl, self.seed = (
            root, sim, cam, visible, wl, seed)

    def __call__(self, c: int, ents: list[dict], tick) -> dict:
        from torchsss.io.exr import write_exr

        out = {"channel": c, "saturated": 0, "below_floor": 0}
        for s in range(0, len(ents), _BATCH):
            batch = ents[s:s + _BATCH]
            R = self.sim.impulse_responses(c, [e["hit_texel"] for e in batch],
                                           [e["flux"] for e in batch])
            for e, r in zip(batch, R, strict=True):
                k = int(e["id"])
                attrs = {"id": e["id"], "channel": c, "wavelength_nm": self.wl[c],
                         "flux_w": float(e["flux"]), "units": "W mm^-2"}
                write_exr(self.root / e["truth"], r[None].astype(np.float32), ["response"],
                          attrs=attrs)
                # noise seeded per impulse: a resumed run draws what an uninterrupted one would
                shot = self.cam.capture(r, self.visible, np.random.default_rng([self.seed, k]))
                out["saturated"] += shot["saturated"]
                out["below_floor"] += shot["below_floor"]
                img = np.stack([shot["response"], shot["mask"].astype(np.float32), shot["sigma"]])
                write_exr(self.root / e["file"], img, ["response", "mask", "sigma"],
                          attrs={**attrs, "saturation": float(shot["saturation"]),
                                 "noise_floor": float(shot["noise_floor"])})
                tick(1)
        out["factor_s"] = self.sim.solver(c).factor_seconds
        self.sim.release(c)
        return out


_JOB = None  # the job and progress counter of a worker process (set by _init_worker)
_COUNTER = None


def _tick(n: int) -> None:
    with _COUNTER.get_lock():
        _COUNTER.value += n


def _init_worker(job, counter) -> None:
    global _JOB, _COUNTER
    import torch

    torch.set_num_threads(1)  # the workers share the cores
    _JOB, _COUNTER = job, counter


def _worker(args):
    c, ents = args
    return _JOB(c, ents, _tick)


def _run_parallel(job, per_channel: dict, workers: int, bar) -> list[dict]:
    """Channels in ``workers`` processes, started fresh ("spawn"; the job is pickled to them):
    a forked child inherits thread pools without their threads (OpenEXR's, once anything in the
    process wrote an EXR with it, e.g. rig.frames; OpenMP's) and deadlocks in them."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    counter = ctx.Value("i", 0)
    with ctx.Pool(workers, initializer=_init_worker, initargs=(job, counter)) as pool:
        res = pool.map_async(_worker, list(per_channel.items()), chunksize=1)
        start = bar.n
        while not res.ready():
            res.wait(0.5)
            bar.n = start + counter.value
            bar.refresh()
        out = res.get()
    bar.n = start + counter.value
    bar.refresh()
    return out


def _preview(root: Path, sim: SurfaceSimulator, plan: list[dict], wl: list[float]) -> None:
    from torchsss.io.exr import read_exr

    H, W = sim.H, sim.W
    tiles = []
    for arr in (sim.texel_sigma_a[0], sim.texel_sigma_s_prime[0]):
        m = np.zeros(H * W)
        m[sim.valid] = np.log(arr)
        lo, hi = np.log(arr).min(), np.log(arr).max()
        m[sim.valid] = (m[sim.valid] - lo) / (hi - lo) if hi > lo else 0.5
        tiles.append(m.reshape(H, W))
    picks = np.linspace(0, len(plan) - 1, num=min(6, len(plan))).round().astype(int)
    for i in picks:
        img = read_exr(root / plan[i]["file"], channels=["response"]).data.numpy()[0]
        tiles.append(_log_image(img.astype(np.float64)))
    write_preview(root / "preview.png", tiles)


def ground_truth(dataset_dir) -> SurfaceSimulator:
    """Rebuild the ground-truth simulator of a simulated dataset (same voxels, field, atlas).

    ``ground_truth(dir).response(E)`` is the exitance ``(B, C, H, W)`` [W mm^-2] for any texture
    of flux entering per texel ``E (B, C, H, W)`` [W]: the same illumination through the same
    simulator that made the dataset's ``truth/impulses``.
    """
    from torchsss.geometry.atlas import Atlas

    root = Path(dataset_dir)
    sim_path = root / SIMULATION_FILE
    if not sim_path.is_file():
        raise TorchSSSValueError(
            f"ground_truth(): dataset_dir must hold {SIMULATION_FILE} (a simulated dataset); got "
            f"{str(root)!r} without it"
        )
    cfg = json.loads(sim_path.read_text())["config"]
    field = make_field(cfg["material"], seed=cfg["seed"], wavelengths_nm=cfg["wavelengths_nm"],
                       bounds=cfg["bounds_mm"])
    grid = load_grid(root / "truth" / "voxels.npz")
    atlas = Atlas.load(root / "atlas.npz")
    # datasets written before the analytic near field carry no key: they were plain voxel solves
    return SurfaceSimulator(grid, field, atlas, fresnel_method=cfg["fresnel_method"],
                            near_field=cfg.get("near_field", "voxel"))


__all__ = ["simulate_dataset", "ground_truth", "load_object", "load_grid", "material_channels",
           "write_preview", "SIMULATION_FILE"]
