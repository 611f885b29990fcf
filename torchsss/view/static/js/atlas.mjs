// The texel grid of an exported model: atlas.npz (torchsss.geometry.atlas.Atlas.save) read into
// the typed arrays the page uses.

import { readNpz } from "./npz.mjs";

export class AtlasError extends Error {}

const KEYS = ["vertices", "faces", "uv", "vmapping", "mask", "chart_id", "area_mm2", "position",
  "mesh_vertices", "face_chart"];

export async function readAtlas(buffer, name = "atlas.npz") {
  const z = await readNpz(buffer, name);
  const missing = KEYS.filter((k) => !z.has(k));
  if (missing.length) throw new AtlasError(`${name} must hold keys ${missing.join(", ")}; they are missing`);
  const mask = z.get("mask");
  if (mask.shape.length !== 2) throw new AtlasError(`${name}: mask must be (H, W); got (${mask.shape})`);
  const [H, W] = mask.shape;
  for (const k of ["chart_id", "area_mm2", "position"]) {
    const s = z.get(k).shape;
    if (s[0] !== H || s[1] !== W) throw new AtlasError(`${name}: ${k} must have shape (${H}, ${W}, ...); got (${s})`);
  }
  const faces = z.get("faces").data, vmap = z.get("vmapping").data;
  const meshFaces = new Int32Array(faces.length);
  for (let i = 0; i < faces.length; i++) meshFaces[i] = vmap[faces[i]];
  let meta = {};
  if (z.has("meta")) {
    try { meta = JSON.parse(z.get("meta").data); } catch { meta = {}; }
  }
  return {
    H, W, meta,
    vertices: Float64Array.from(z.get("vertices").data),
    faces,
    uv: Float64Array.from(z.get("uv").data),
    vmapping: vmap,
    mask: mask.data,
    chart: z.get("chart_id").data,
    area: z.get("area_mm2").data,
    position: z.get("position").data,
    meshVertices: Float64Array.from(z.get("mesh_vertices").data),
    faceChart: z.get("face_chart").data,
    meshFaces,
  };
}
