// Readers for numpy's .npy / .npz files (what torchsss.geometry.atlas.Atlas.save writes).
//
// An .npz is a zip archive of .npy members, stored (np.savez) or deflated (np.savez_compressed);
// numpy opens each member with force_zip64, so the local headers carry 0xFFFFFFFF sizes and the
// sizes are read from the central directory (its zip64 extra field when present). Deflated
// members are inflated with the browser's DecompressionStream('deflate-raw').
//
// readNpz(ArrayBuffer) -> Promise<Map<name, {dtype, shape, data}>> where data is a typed array:
// '<f8' Float64Array, '<f4' Float32Array, '<i8' / '<u8' Int32Array (values must fit in 32 bits),
// '<i4' Int32Array, '|b1' / '|u1' Uint8Array, '<U..' a string (scalar) or array of strings.

export class NpyError extends Error {}

function parseHeader(text, name) {
  const descr = /'descr':\s*'([^']+)'/.exec(text);
  const fortran = /'fortran_order':\s*(True|False)/.exec(text);
  const shape = /'shape':\s*\(([^)]*)\)/.exec(text);
  if (!descr || !fortran || !shape) throw new NpyError(`${name}: not an .npy header: ${text}`);
  if (fortran[1] === "True") throw new NpyError(`${name}: Fortran-ordered arrays are not supported`);
  const dims = shape[1].split(",").map((s) => s.trim()).filter((s) => s.length).map(Number);
  return { dtype: descr[1], shape: dims };
}

export function readNpy(bytes, name = "array") {
  const u8 = new Uint8Array(bytes.buffer, bytes.byteOffset, bytes.byteLength);
  if (u8[0] !== 0x93 || String.fromCharCode(...u8.subarray(1, 6)) !== "NUMPY") {
    throw new NpyError(`${name}: not an .npy file (bad magic)`);
  }
  const dv = new DataView(u8.buffer, u8.byteOffset, u8.byteLength);
  const major = u8[6];
  const hlen = major === 1 ? dv.getUint16(8, true) : dv.getUint32(8, true);
  const hstart = major === 1 ? 10 : 12;
  const header = new TextDecoder(major >= 3 ? "utf-8" : "latin1").decode(
    u8.subarray(hstart, hstart + hlen));
  const { dtype, shape } = parseHeader(header, name);
  const n = shape.reduce((a, b) => a * b, 1);
  const off = hstart + hlen;
  const body = u8.slice(off); // copy: aligned for the typed-array views
  const kind = dtype.slice(1);
  if (dtype[0] === ">") throw new NpyError(`${name}: big-endian ${dtype} is not supported`);
  let data;
  if (kind === "f8") data = new Float64Array(body.buffer, 0, n);
  else if (kind === "f4") data = new Float32Array(body.buffer, 0, n);
  else if (kind === "i4") data = new Int32Array(body.buffer, 0, n);
  else if (kind === "i8" || kind === "u8") {
    const words = new Int32Array(body.buffer, 0, 2 * n);
    data = new Int32Array(n);
    for (let i = 0; i < n; i++) {
      const lo = words[2 * i], hi = words[2 * i + 1];
      if (hi !== (lo < 0 ? -1 : 0)) throw new NpyError(`${name}: ${dtype} value out of 32-bit range`);
      data[i] = lo;
    }
  } else if (kind === "b1" || kind === "u1") data = new Uint8Array(body.buffer, 0, n);
  else if (kind[0] === "U") {
    const width = Number(kind.slice(1));
    const cps = new Uint32Array(body.buffer, 0, n * width);
    const strs = [];
    for (let i = 0; i < n; i++) {
      let s = "";
      for (let k = 0; k < width; k++) {
        const c = cps[i * width + k];
        if (c === 0) break;
        s += String.fromCodePoint(c);
      }
      strs.push(s);
    }
    data = shape.length === 0 ? strs[0] : strs;
  } else throw new NpyError(`${name}: dtype ${dtype} is not supported`);
  return { dtype, shape, data };
}

async function inflateRaw(bytes) {
  const ds = new DecompressionStream("deflate-raw");
  const out = new Response(new Blob([bytes]).stream().pipeThrough(ds));
  return new Uint8Array(await out.arrayBuffer());
}

export async function readNpz(buffer, name = "npz") {
  const u8 = new Uint8Array(buffer);
  const dv = new DataView(buffer);
  // end of central directory: the last "PK\x05\x06" within the final 64 KiB + 22 bytes
  let eocd = -1;
  for (let i = u8.length - 22; i >= Math.max(0, u8.length - 65557); i--) {
    if (dv.getUint32(i, true) === 0x06054b50) { eocd = i; break; }
  }
  if (eocd < 0) throw new NpyError(`${name}: not a zip archive (no end of central directory)`);
  let count = dv.getUint16(eocd + 10, true);
  let cdOff = dv.getUint32(eocd + 16, true);
  if (cdOff === 0xffffffff || count === 0xffff) {
    const loc = eocd - 20; // zip64 end-of-central-directory locator
    if (loc < 0 || dv.getUint32(loc, true) !== 0x07064b50) {
      throw new NpyError(`${name}: zip64 archive without its locator`);
    }
    const z64 = Number(dv.getBigUint64(loc + 8, true));
    count = Number(dv.getBigUint64(z64 + 32, true));
    cdOff = Number(dv.getBigUint64(z64 + 48, true));
  }
  const out = new Map();
  let p = cdOff;
  for (let k = 0; k < count; k++) {
    if (dv.getUint32(p, true) !== 0x02014b50) throw new NpyError(`${name}: bad central directory`);
    const method = dv.getUint16(p + 10, true);
    let csize = dv.getUint32(p + 20, true);
    let usize = dv.getUint32(p + 24, true);
    const nlen = dv.getUint16(p + 28, true), xlen = dv.getUint16(p + 30, true);
    const clen = dv.getUint16(p + 32, true);
    let lho = dv.getUint32(p + 42, true);
    const fname = new TextDecoder().decode(u8.subarray(p + 46, p + 46 + nlen));
    // zip64 extra field (id 1): the 64-bit values of the fields saturated above, in order
    let x = p + 46 + nlen;
    const xend = x + xlen;
    while (x + 4 <= xend) {
      const id = dv.getUint16(x, true), sz = dv.getUint16(x + 2, true);
      if (id === 1) {
        let q = x + 4;
        if (usize === 0xffffffff) { usize = Number(dv.getBigUint64(q, true)); q += 8; }
        if (csize === 0xffffffff) { csize = Number(dv.getBigUint64(q, true)); q += 8; }
        if (lho === 0xffffffff) { lho = Number(dv.getBigUint64(q, true)); q += 8; }
      }
      x += 4 + sz;
    }
    p = xend + clen;
    if (dv.getUint32(lho, true) !== 0x04034b50) throw new NpyError(`${name}: bad local header`);
    const start = lho + 30 + dv.getUint16(lho + 26, true) + dv.getUint16(lho + 28, true);
    let member = u8.subarray(start, start + csize);
    if (method === 8) member = await inflateRaw(member);
    else if (method !== 0) throw new NpyError(`${name}: ${fname} uses zip method ${method}`);
    if (member.length !== usize) throw new NpyError(`${name}: ${fname} is truncated`);
    const key = fname.endsWith(".npy") ? fname.slice(0, -4) : fname;
    out.set(key, readNpy(member, `${name}:${fname}`));
  }
  return out;
}
