// A reader for the PLY meshes torchsss writes (trimesh's export): binary little-endian or ASCII,
// a "vertex" element with x, y, z and optional texture coordinates (s, t / u, v / texture_u,
// texture_v), and a "face" element with a vertex_indices list (triangles).
//
// readPly(ArrayBuffer) -> {positions: Float64Array (3V), uv: Float64Array (2V) | null,
//                          faces: Int32Array (3F)}

export class PlyError extends Error {}

const SIZES = {
  char: 1, uchar: 1, int8: 1, uint8: 1, short: 2, ushort: 2, int16: 2, uint16: 2,
  int: 4, uint: 4, int32: 4, uint32: 4, float: 4, float32: 4, double: 8, float64: 8,
};

function reader(dv, type) {
  switch (type) {
    case "char": case "int8": return (o) => dv.getInt8(o);
    case "uchar": case "uint8": return (o) => dv.getUint8(o);
    case "short": case "int16": return (o) => dv.getInt16(o, true);
    case "ushort": case "uint16": return (o) => dv.getUint16(o, true);
    case "int": case "int32": return (o) => dv.getInt32(o, true);
    case "uint": case "uint32": return (o) => dv.getUint32(o, true);
    case "float": case "float32": return (o) => dv.getFloat32(o, true);
    case "double": case "float64": return (o) => dv.getFloat64(o, true);
    default: throw new PlyError(`PLY property type ${type} is not supported`);
  }
}

export function readPly(buffer, name = "mesh.ply") {
  const u8 = new Uint8Array(buffer);
  const probe = new TextDecoder("latin1").decode(u8.subarray(0, Math.min(u8.length, 65536)));
  const endTag = probe.indexOf("end_header");
  if (!probe.startsWith("ply") || endTag < 0) throw new PlyError(`${name}: not a PLY file`);
  let bodyStart = probe.indexOf("\n", endTag) + 1;
  const lines = probe.slice(0, endTag).split(/\r?\n/).map((l) => l.trim()).filter((l) => l);
  let format = null;
  const elements = [];
  for (const l of lines) {
    const w = l.split(/\s+/);
    if (w[0] === "format") format = w[1];
    else if (w[0] === "element") elements.push({ name: w[1], count: Number(w[2]), props: [] });
    else if (w[0] === "property") {
      const el = elements[elements.length - 1];
      if (w[1] === "list") el.props.push({ list: true, countType: w[2], type: w[3], name: w[4] });
      else el.props.push({ list: false, type: w[1], name: w[2] });
    }
  }
  if (format !== "binary_little_endian" && format !== "ascii") {
    throw new PlyError(`${name}: PLY format ${format} is not supported (binary_little_endian, ascii)`);
  }
  const vEl = elements.find((e) => e.name === "vertex");
  const fEl = elements.find((e) => e.name === "face");
  if (!vEl || !fEl) throw new PlyError(`${name}: needs vertex and face elements`);
  const V = vEl.count, F = fEl.count;
  const positions = new Float64Array(3 * V);
  const names = vEl.props.map((p) => p.name);
  const uName = ["s", "u", "texture_u"].find((n) => names.includes(n));
  const vName = ["t", "v", "texture_v"].find((n) => names.includes(n));
  const uv = uName && vName ? new Float64Array(2 * V) : null;
  const faces = new Int32Array(3 * F);
  const slot = (n) => ({ x: 0, y: 1, z: 2 })[n];
  if (format === "ascii") {
    const text = new TextDecoder("latin1").decode(u8.subarray(bodyStart));
    const tok = text.split(/\s+/).filter((t) => t.length);
    let k = 0;
    for (const el of elements) {
      for (let i = 0; i < el.count; i++) {
        for (const p of el.props) {
          if (p.list) {
            const n = Number(tok[k++]);
            if (el === fEl && n !== 3) throw new PlyError(`${name}: face ${i} is not a triangle`);
            for (let j = 0; j < n; j++) {
              const v = Number(tok[k++]);
              if (el === fEl) faces[3 * i + j] = v;
            }
          } else {
            const v = Number(tok[k++]);
            if (el === vEl) {
              if (slot(p.name) !== undefined) positions[3 * i + slot(p.name)] = v;
              else if (uv && p.name === uName) uv[2 * i] = v;
              else if (uv && p.name === vName) uv[2 * i + 1] = v;
            }
          }
        }
      }
    }
  } else {
    const dv = new DataView(buffer);
    let o = bodyStart;
    for (const el of elements) {
      const rd = el.props.map((p) => ({ p, r: reader(dv, p.type), c: p.list ? reader(dv, p.countType) : null }));
      for (let i = 0; i < el.count; i++) {
        for (const { p, r, c } of rd) {
          if (p.list) {
            const n = c(o); o += SIZES[p.countType];
            if (el === fEl && n !== 3) throw new PlyError(`${name}: face ${i} is not a triangle`);
            for (let j = 0; j < n; j++) {
              const v = r(o); o += SIZES[p.type];
              if (el === fEl) faces[3 * i + j] = v;
            }
          } else {
            const v = r(o); o += SIZES[p.type];
            if (el === vEl) {
              if (slot(p.name) !== undefined) positions[3 * i + slot(p.name)] = v;
              else if (uv && p.name === uName) uv[2 * i] = v;
              else if (uv && p.name === vName) uv[2 * i + 1] = v;
            }
          }
        }
      }
    }
    if (o > u8.length) throw new PlyError(`${name}: truncated (needs ${o} bytes, has ${u8.length})`);
  }
  for (let i = 0; i < faces.length; i++) {
    if (faces[i] < 0 || faces[i] >= V) throw new PlyError(`${name}: face index ${faces[i]} out of range`);
  }
  return { positions, uv, faces };
}
