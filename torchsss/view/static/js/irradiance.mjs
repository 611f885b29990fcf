// The flux entering each texel for one light: torchsss.render.relight.illuminate +
// entering_flux, ported to JavaScript (double precision), so that the page feeds the model what
// `torchsss relight` feeds it.
//
// Per spectral channel c and texel t (units mm, W, sr):
//   Phi_c(t) = sum_s E_c(x_s) F_t(cos theta_i(x_s), eta) a_s                             [W]
// over the footprint samples s of texel t: the S x S midpoint lattice of the texel's square in
// texel space, each lattice point on the face it lies in (deepest barycentric when on an edge),
// at the 3D point x_s with that face's geometric normal n_s and surface area a_s = (face's 3D
// area per texel^2) / S^2; a lattice point of an invalid square next to a chart counts for the
// nearest valid texel of the same chart (the sliver between a chart's outer texel squares and its
// edge). The irradiance on the surface is
//   E_c(x) = E_perp,c(x) cos theta_i V(x)                                             [W mm^-2]
// with cos theta_i = n . l (l towards the light), V the visibility (a shadow ray from x + eps l,
// eps = 1e-4 of the bounding-box diagonal; blocked when it hits before the light less 2 eps), and
//   point light:  E_perp = I_c / d^2 (radiant intensity I [W sr^-1], distance d [mm]);
//   laser spot:   E_perp = 2 P_c / (pi w^2) exp(-2 rho^2 / w^2) (power P [W], 1/e^2 radius w,
//                 distance rho from the beam axis; cut at rho = 4 w; lit where the point is past
//                 the origin's plane).
// Sampling (as relight): a point light samples every square at S = 2 and resamples at S = 16 the
// squares whose samples differ by more than 25% or that lie next to a lit / unlit boundary (and
// their 8 neighbours); a laser samples the texels within 4 w + 2 pitch of its axis at
// S = max(8, ceil(pitch / 0.4 w)) (at most 256), pitch the largest stretch of a face there.
//
// Visibility: on a convex mesh (every vertex behind every face plane, to 1e-7 of the diagonal)
// a front-facing point is always visible: the segment to a light in front of its face's plane
// stays in that plane's open outer half-space, where no point of the mesh lies; there the rays
// are not cast (shadows "auto"); on other meshes they are cast against a BVH (bvh.mjs).

import { Bvh } from "./bvh.mjs";
import { fresnelTransmittance } from "./physics.mjs";

const BASE_RATE = 2, FINE_RATE = 16, LASER_RATE = 8, MAX_RATE = 256;
const EDGE_SPREAD = 0.25, LASER_REACH = 4.0, EPS_REL = 1e-4;

export class IrradianceError extends Error {}

function dilate(m, H, W) {
  const out = new Uint8Array(H * W);
  for (let i = 0; i < H; i++) {
    for (let j = 0; j < W; j++) {
      if (!m[i * W + j]) continue;
      for (let di = -1; di <= 1; di++) {
        const ii = i + di;
        if (ii < 0 || ii >= H) continue;
        for (let dj = -1; dj <= 1; dj++) {
          const jj = j + dj;
          if (jj >= 0 && jj < W) out[ii * W + jj] = 1;
        }
      }
    }
  }
  return out;
}

export class Footprints {
  // atlas: {H, W, vertices Float64Array(3V), faces Int32Array(3F), uv Float64Array(2V),
  //         mask Uint8Array(HW), chart Int32Array(HW), area Float32Array|Float64Array(HW),
  //         faceChart Int32Array(F), position Float32Array(3HW), meshVertices Float64Array,
  //         meshFaces Int32Array(3F)}
  constructor(atlas) {
    const { H, W, faces, uv, vertices } = atlas;
    this.atlas = atlas;
    this.H = H; this.W = W;
    const F = faces.length / 3;
    this.F = F;
    this.origin = new Float64Array(2 * F);
    this.inv = new Float64Array(4 * F);
    this.mm = new Float64Array(9 * F);
    this.ratio = new Float64Array(F);
    this.pitch = new Float64Array(F);
    this.normal = new Float64Array(3 * F);
    this.ok = new Uint8Array(F);
    const pairs = [];
    for (let f = 0; f < F; f++) {
      const vs = [faces[3 * f], faces[3 * f + 1], faces[3 * f + 2]];
      const px = vs.map((v) => [uv[2 * v] * W, (1.0 - uv[2 * v + 1]) * H]);
      const mm = vs.map((v) => [vertices[3 * v], vertices[3 * v + 1], vertices[3 * v + 2]]);
      for (let k = 0; k < 3; k++) for (let c = 0; c < 3; c++) this.mm[9 * f + 3 * k + c] = mm[k][c];
      // e2: columns are the two edges in texel space
      const a00 = px[1][0] - px[0][0], a01 = px[2][0] - px[0][0];
      const a10 = px[1][1] - px[0][1], a11 = px[2][1] - px[0][1];
      const det = a00 * a11 - a01 * a10;
      const ok = Math.abs(det) > 1e-14;
      const d = ok ? det : 1.0;
      const i00 = ok ? a11 / d : 0, i11 = ok ? a00 / d : 0, i01 = ok ? -a01 / d : 0, i10 = ok ? -a10 / d : 0;
      this.inv.set([i00, i01, i10, i11], 4 * f);
      this.origin[2 * f] = px[0][0]; this.origin[2 * f + 1] = px[0][1];
      const e1 = [0, 1, 2].map((c) => mm[1][c] - mm[0][c]);
      const e2 = [0, 1, 2].map((c) => mm[2][c] - mm[0][c]);
      // jac = e3 @ inv: d(3D point) / d(texel coordinates) [mm per texel]; pitch its largest
      // singular value
      const j0 = [0, 1, 2].map((c) => e1[c] * i00 + e2[c] * i10);
      const j1 = [0, 1, 2].map((c) => e1[c] * i01 + e2[c] * i11);
      const g00 = j0[0] * j0[0] + j0[1] * j0[1] + j0[2] * j0[2];
      const g11 = j1[0] * j1[0] + j1[1] * j1[1] + j1[2] * j1[2];
      const g01 = j0[0] * j1[0] + j0[1] * j1[1] + j0[2] * j1[2];
      const tr = 0.5 * (g00 + g11), disc = Math.sqrt(Math.max(0.25 * (g00 - g11) ** 2 + g01 * g01, 0));
      const cr = [e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2], e1[0] * e2[1] - e1[1] * e2[0]];
      const a3 = 0.5 * Math.hypot(cr[0], cr[1], cr[2]);
      this.ratio[f] = ok ? a3 / Math.max(0.5 * Math.abs(det), 1e-300) : 0;
      this.pitch[f] = ok ? Math.sqrt(tr + disc) : 0;
      for (let c = 0; c < 3; c++) this.normal[3 * f + c] = cr[c] / Math.max(2 * a3, 1e-300);
      this.ok[f] = ok ? 1 : 0;
      if (!ok) continue;
      const clampX = (v) => Math.min(Math.max(v, 0), W - 1), clampY = (v) => Math.min(Math.max(v, 0), H - 1);
      const lox = clampX(Math.floor(Math.min(px[0][0], px[1][0], px[2][0])));
      const hix = clampX(Math.floor(Math.max(px[0][0], px[1][0], px[2][0])));
      const loy = clampY(Math.floor(Math.min(px[0][1], px[1][1], px[2][1])));
      const hiy = clampY(Math.floor(Math.max(px[0][1], px[1][1], px[2][1])));
      for (let y = loy; y <= hiy; y++) for (let x = lox; x <= hix; x++) pairs.push(y * W + x, f);
    }
    // the candidate faces of each square (CSR, faces in increasing order)
    const cnt = new Int32Array(H * W + 1);
    for (let i = 0; i < pairs.length; i += 2) cnt[pairs[i] + 1]++;
    for (let s = 0; s < H * W; s++) cnt[s + 1] += cnt[s];
    const fill = cnt.slice(0, H * W);
    this.pairStart = cnt;
    this.pairFace = new Int32Array(pairs.length / 2);
    for (let i = 0; i < pairs.length; i += 2) this.pairFace[fill[pairs[i]]++] = pairs[i + 1];
    this.mask = atlas.mask;
    this.chart = atlas.chart;
    this.faceChart = atlas.faceChart;
    this.area = atlas.area;
    const sq = dilate(atlas.mask, H, W);
    const list = [];
    for (let s = 0; s < H * W; s++) if (sq[s]) list.push(s);
    this.squares = Int32Array.from(list);
    this.isSquare = sq;
    let pmax = 0;
    for (let f = 0; f < F; f++) if (this.ok[f]) pmax = Math.max(pmax, this.pitch[f]);
    this.maxPitch = pmax;
    this.cache = new Map(); // `${S}:${square}` -> block
    this.cacheSamples = 0;
  }

  // The S x S lattice samples of one square: {n, texel, face, x, a} (see the header)
  block(sq, S) {
    const key = S * 16777216 + sq;
    let b = this.cache.get(key);
    if (b) return b;
    b = this.blockUncached(sq, S);
    if (this.cacheSamples > 4e6) { this.cache.clear(); this.cacheSamples = 0; }
    this.cache.set(key, b);
    this.cacheSamples += b.n;
    return b;
  }

  blockUncached(sq, S) {
    const W = this.W, H = this.H;
    const j0 = sq % W, i0 = (sq - j0) / W;
    const c0 = this.pairStart[sq], c1 = this.pairStart[sq + 1];
    const texel = [], face = [], xs = [], as = [];
    for (let sub = 0; sub < S * S; sub++) {
      const iy = Math.floor(sub / S), ix = sub - iy * S;
      const px = j0 + (ix + 0.5) / S, py = i0 + (iy + 0.5) / S;
      let best = -Infinity, bf = -1, b0 = 0, b1 = 0, b2 = 0;
      for (let c = c0; c < c1; c++) {
        const f = this.pairFace[c];
        const dx = px - this.origin[2 * f], dy = py - this.origin[2 * f + 1];
        const iv = 4 * f;
        const l1 = this.inv[iv] * dx + this.inv[iv + 1] * dy;
        const l2 = this.inv[iv + 2] * dx + this.inv[iv + 3] * dy;
        const l0 = 1.0 - (l1 + l2);
        const score = Math.min(l0, l1, l2);
        if (score >= -1e-9 && score > best) { best = score; bf = f; b0 = l0; b1 = l1; b2 = l2; }
      }
      if (bf < 0) continue;
      let t = sq;
      if (!this.mask[sq]) {
        // the nearest valid texel of the same chart around this point
        t = -1;
        let bd = Infinity;
        const chart = this.faceChart[bf];
        for (let di = -1; di <= 1; di++) {
          for (let dj = -1; dj <= 1; dj++) {
            const i = i0 + di, j = j0 + dj;
            if (i < 0 || i >= H || j < 0 || j >= W) continue;
            const nb = i * W + j;
            if (!this.mask[nb] || this.chart[nb] !== chart) continue;
            const dist = (px - j - 0.5) ** 2 + (py - i - 0.5) ** 2;
            if (dist < bd) { bd = dist; t = nb; }
          }
        }
        if (t < 0) continue;
      }
      const L0 = Math.min(Math.max(b0, 0), 1), L1 = Math.min(Math.max(b1, 0), 1), L2 = Math.min(Math.max(b2, 0), 1);
      const m = this.mm, o = 9 * bf;
      for (let c = 0; c < 3; c++) xs.push(L0 * m[o + c] + L1 * m[o + 3 + c] + L2 * m[o + 6 + c]);
      texel.push(t); face.push(bf); as.push(this.ratio[bf] / (S * S));
    }
    return { n: texel.length, texel: Int32Array.from(texel), face: Int32Array.from(face),
      x: Float64Array.from(xs), a: Float64Array.from(as) };
  }

  // The S x S samples of every square, flat: {start (nq + 1), texel, x (3n), n (3n), a}, the
  // samples of square squares[q] at start[q] .. start[q + 1]
  lattice(S) {
    const nq = this.squares.length;
    const blocks = [];
    let n = 0;
    for (let q = 0; q < nq; q++) {
      const b = this.blockUncached(this.squares[q], S);
      blocks.push(b);
      n += b.n;
    }
    const start = new Int32Array(nq + 1), texel = new Int32Array(n);
    const x = new Float64Array(3 * n), nrm = new Float64Array(3 * n), a = new Float64Array(n);
    let o = 0;
    for (let q = 0; q < nq; q++) {
      const b = blocks[q];
      start[q] = o;
      texel.set(b.texel, o);
      x.set(b.x, 3 * o);
      a.set(b.a, o);
      for (let k = 0; k < b.n; k++) {
        const f = 3 * b.face[k];
        nrm[3 * (o + k)] = this.normal[f];
        nrm[3 * (o + k) + 1] = this.normal[f + 1];
        nrm[3 * (o + k) + 2] = this.normal[f + 2];
      }
      o += b.n;
    }
    start[nq] = o;
    return { S, start, texel, x, n: nrm, a, count: n };
  }
}

// Every vertex behind every face plane (to 1e-7 of the diagonal)? O(F V): past 5e7 pairs the
// mesh is taken as non-convex, which is only slower (the rays are cast), never wrong.
function isConvex(pos, faces, diag) {
  const V = pos.length / 3, F = faces.length / 3;
  if (F * V > 5e7) return false;
  const tol = 1e-7 * diag;
  for (let f = 0; f < F; f++) {
    const a = 3 * faces[3 * f], b = 3 * faces[3 * f + 1], c = 3 * faces[3 * f + 2];
    const e1 = [pos[b] - pos[a], pos[b + 1] - pos[a + 1], pos[b + 2] - pos[a + 2]];
    const e2 = [pos[c] - pos[a], pos[c + 1] - pos[a + 1], pos[c + 2] - pos[a + 2]];
    let nx = e1[1] * e2[2] - e1[2] * e2[1], ny = e1[2] * e2[0] - e1[0] * e2[2], nz = e1[0] * e2[1] - e1[1] * e2[0];
    const len = Math.hypot(nx, ny, nz);
    if (!(len > 0)) continue;
    nx /= len; ny /= len; nz /= len;
    for (let v = 0; v < V; v++) {
      const h = (pos[3 * v] - pos[a]) * nx + (pos[3 * v + 1] - pos[a + 1]) * ny + (pos[3 * v + 2] - pos[a + 2]) * nz;
      if (h > tol) return false;
    }
  }
  return true;
}


// Is a triangle mesh closed (every edge shared by exactly two faces)?
export function isClosed(faces) {
  const count = new Map();
  for (let f = 0; f < faces.length; f += 3) {
    for (let k = 0; k < 3; k++) {
      const a = faces[f + k], b = faces[f + ((k + 1) % 3)];
      const key = a < b ? a * 4294967296 + b : b * 4294967296 + a;
      count.set(key, (count.get(key) || 0) + 1);
    }
  }
  for (const n of count.values()) if (n !== 2) return false;
  return count.size > 0;
}

function perChannel(v, C, name) {
  const a = Array.isArray(v) || ArrayBuffer.isView(v) ? Array.from(v, Number) : [Number(v)];
  if (a.length === 1) return new Array(C).fill(a[0]);
  if (a.length !== C) throw new IrradianceError(`${name} must have 1 or ${C} values; got ${a.length}`);
  if (!a.every(Number.isFinite)) throw new IrradianceError(`${name} must be finite; got ${a}`);
  return a;
}

function vec3(v, name) {
  const a = Array.from(v ?? [], Number);
  if (a.length !== 3 || !a.every(Number.isFinite)) {
    throw new IrradianceError(`${name} must be 3 finite numbers; got ${JSON.stringify(v)}`);
  }
  return a;
}

export class Illuminator {
  // atlas: readAtlas's object; eta the object's index of refraction; channels C
  constructor(atlas, eta, channels) {
    this.fp = new Footprints(atlas);
    this.atlas = atlas;
    this.eta = eta;
    this.C = channels;
    const mv = atlas.meshVertices;
    const lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
    for (let i = 0; i < mv.length; i += 3) {
      for (let k = 0; k < 3; k++) { lo[k] = Math.min(lo[k], mv[i + k]); hi[k] = Math.max(hi[k], mv[i + k]); }
    }
    this.center = [0, 1, 2].map((k) => 0.5 * (lo[k] + hi[k]));
    this.diag = Math.hypot(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]);
    this.eps = EPS_REL * this.diag;
    this.bvh = new Bvh(mv, atlas.meshFaces);
    this.convex = isConvex(mv, atlas.meshFaces, this.diag);
    this.closed = isClosed(atlas.meshFaces);
    const HW = this.fp.H * this.fp.W;
    this.acc = new Float64Array(HW);
    this.base = this.fp.lattice(BASE_RATE);
    this.baseG = new Float64Array(this.base.count);
    this.baseCos = new Float64Array(this.base.count);
    this.fine = null; // the S = 16 lattice, built on the first point light
    this.stats = {};
  }

  // Is p (3) inside the mesh? A light there would light the inside of the surface (as relight,
  // asked of closed meshes only: an open one has no inside).
  inside(p) {
    return this.closed && this.bvh.contains(p);
  }

  // light: {kind: "point", position: [x, y, z] mm, intensity: number | [C] W/sr}
  //     or {kind: "laser", origin: [..] mm, direction: [..], power: number | [C] W, radius: mm}
  // options.shadows: "auto" (rays on non-convex meshes only), "rays" (always), "none"
  // Returns the flux entering per texel [W], Float32Array (C * H * W), channel-major.
  flux(light, options = {}) {
    const shadows = options.shadows || "auto";
    if (!["auto", "rays", "none"].includes(shadows)) {
      throw new IrradianceError(`shadows must be auto, rays or none; got ${JSON.stringify(shadows)}`);
    }
    const cast = shadows === "rays" || (shadows === "auto" && !this.convex);
    const { fp, C } = this;
    const HW = fp.H * fp.W;
    const acc = this.acc;
    acc.fill(0);
    let gain;
    if (light && light.kind === "point") {
      const p = vec3(light.position, "position");
      gain = perChannel(light.intensity ?? 1.0, C, "intensity");
      this._point(p, gain, cast);
    } else if (light && light.kind === "laser") {
      const o = vec3(light.origin, "origin");
      const d = vec3(light.direction, "direction");
      const dn = Math.hypot(d[0], d[1], d[2]);
      if (!(dn > 0)) throw new IrradianceError("direction must be nonzero");
      const w = Number(light.radius ?? 0.5);
      if (!(Number.isFinite(w) && w > 0)) throw new IrradianceError(`radius must be > 0; got ${light.radius}`);
      gain = perChannel(light.power ?? 1e-3, C, "power");
      this._laser(o, d.map((v) => v / dn), w, cast);
    } else {
      throw new IrradianceError(`light kind must be "point" or "laser"; got ${JSON.stringify(light && light.kind)}`);
    }
    // Phi_c(t) = gain_c sum_s g_s a_s F_t(cos_s): every channel has the same spatial shape
    const out = new Float32Array(C * HW);
    const area = this.atlas.area;
    for (let t = 0; t < HW; t++) {
      if (!(area[t] > 0) || acc[t] === 0) continue;
      for (let c = 0; c < C; c++) out[c * HW + t] = gain[c] * acc[t];
    }
    return out;
  }

  // point light: g = cos theta_i V / d^2 per unit intensity
  _point(p, I0, cast) {
    const fp = this.fp, H = fp.H, W = fp.W, HW = H * W;
    const [lx, ly, lz] = p;
    const eta = this.eta, eps = this.eps, bvh = this.bvh, acc = this.acc;
    let sumI = 0;
    for (const v of I0) sumI += v;
    let rays = 0;
    // one sample: returns g and leaves cos theta_i (0 where unlit) in cosOut[0]
    const cosOut = new Float64Array(1);
    const sample = (x, y, z, nx, ny, nz) => {
      const tx = lx - x, ty = ly - y, tz = lz - z;
      const d = Math.sqrt(tx * tx + ty * ty + tz * tz);
      const inv = 1 / Math.max(d, 1e-300);
      const ux = tx * inv, uy = ty * inv, uz = tz * inv;
      const cos = nx * ux + ny * uy + nz * uz;
      if (!(cos > 0)) { cosOut[0] = 0; return 0; }
      if (cast) {
        rays++;
        if (bvh.anyHit(x + eps * ux, y + eps * uy, z + eps * uz, ux, uy, uz, d - 2 * eps)) {
          cosOut[0] = 0;
          return 0;
        }
      }
      const cl = cos < 1 ? cos : 1;
      const dd = Math.max(d, 1e-12);
      cosOut[0] = cl;
      return cl / (dd * dd);
    };
    const B = this.base, nq = fp.squares.length, squares = fp.squares;
    const bg = this.baseG, bc = this.baseCos;
    const spread = new Uint8Array(HW), litSq = new Uint8Array(HW);
    for (let q = 0; q < nq; q++) {
      let hi = 0, lo = Infinity;
      for (let k = B.start[q]; k < B.start[q + 1]; k++) {
        const g = sample(B.x[3 * k], B.x[3 * k + 1], B.x[3 * k + 2], B.n[3 * k], B.n[3 * k + 1], B.n[3 * k + 2]);
        bg[k] = g;
        bc[k] = cosOut[0];
        const tot = g * sumI;
        if (tot > hi) hi = tot;
        if (tot < lo) lo = tot;
      }
      spread[squares[q]] = hi - lo > EDGE_SPREAD * hi ? 1 : 0;
      litSq[squares[q]] = hi > 0 ? 1 : 0;
    }
    // resample the squares whose samples differ and those by a lit / unlit boundary, grown by one
    const unlit = new Uint8Array(HW);
    for (let s = 0; s < HW; s++) unlit[s] = litSq[s] ? 0 : 1;
    const dl = dilate(litSq, H, W), du = dilate(unlit, H, W);
    for (let s = 0; s < HW; s++) spread[s] = spread[s] || (dl[s] && du[s]) ? 1 : 0;
    const redo = dilate(spread, H, W);
    let refined = 0, samples = 0;
    for (let q = 0; q < nq; q++) {
      if (!redo[squares[q]]) {
        for (let k = B.start[q]; k < B.start[q + 1]; k++) {
          if (!(bg[k] > 0)) continue;
          acc[B.texel[k]] += bg[k] * B.a[k] * fresnelTransmittance(bc[k], eta);
        }
        samples += B.start[q + 1] - B.start[q];
        continue;
      }
      if (!this.fine) this.fine = fp.lattice(FINE_RATE);
      const L = this.fine;
      refined++;
      const k1 = L.start[q + 1];
      if (cast) {
        for (let k = L.start[q]; k < k1; k++) {
          const g = sample(L.x[3 * k], L.x[3 * k + 1], L.x[3 * k + 2], L.n[3 * k], L.n[3 * k + 1], L.n[3 * k + 2]);
          if (!(g > 0)) continue;
          acc[L.texel[k]] += g * L.a[k] * fresnelTransmittance(cosOut[0], eta);
        }
      } else {
        // the same as sample() without the shadow ray, inlined: this loop is most of the work
        const X = L.x, N = L.n, A = L.a, T = L.texel, e2 = eta * eta;
        for (let k = L.start[q]; k < k1; k++) {
          const i3 = 3 * k;
          const x = X[i3], y = X[i3 + 1], z = X[i3 + 2];
          const tx = lx - x, ty = ly - y, tz = lz - z;
          const d = Math.sqrt(tx * tx + ty * ty + tz * tz);
          const inv = 1 / Math.max(d, 1e-300);
          const cos = N[i3] * (tx * inv) + N[i3 + 1] * (ty * inv) + N[i3 + 2] * (tz * inv);
          if (!(cos > 0)) continue;
          const cl = cos < 1 ? cos : 1;
          const dd = Math.max(d, 1e-12);
          // F_t(cl, eta), as fresnelTransmittance
          const arg = 1.0 - (1.0 - cl * cl) / e2;
          let ft = 0;
          if (arg > 0) {
            const ct = Math.sqrt(arg);
            const rp = (eta * cl - ct) / (eta * cl + ct), rs = (cl - eta * ct) / (cl + eta * ct);
            ft = 1.0 - 0.5 * (rp * rp + rs * rs);
          }
          acc[T[k]] += (cl / (dd * dd)) * A[k] * ft;
        }
      }
      samples += k1 - L.start[q];
    }
    this.stats = { light: "point", samples, rays, refined, squares: nq, shadowRays: cast };
  }

  // laser: g = 2 / (pi w^2) exp(-2 rho^2 / w^2) cos theta_i V per unit power
  _laser(o, d, w, cast) {
    const fp = this.fp, H = fp.H, W = fp.W, HW = H * W;
    const eta = this.eta, eps = this.eps, bvh = this.bvh, acc = this.acc, nrm = fp.normal;
    const r2cut = (LASER_REACH * w) ** 2, k0 = 2.0 / (Math.PI * w * w);
    // the texels within reach of the beam, and the squares around them
    const pos = this.atlas.position, mask = fp.mask;
    const reach = LASER_REACH * w + 2.0 * fp.maxPitch;
    const sel = new Uint8Array(HW);
    for (let t = 0; t < HW; t++) {
      if (!mask[t]) continue;
      const rx = pos[3 * t] - o[0], ry = pos[3 * t + 1] - o[1], rz = pos[3 * t + 2] - o[2];
      const along = rx * d[0] + ry * d[1] + rz * d[2];
      const rho2 = rx * rx + ry * ry + rz * rz - along * along;
      if (rho2 < reach * reach && along > -reach) sel[t] = 1;
    }
    const near = dilate(sel, H, W);
    const squares = [];
    let pitch = 0;
    for (let s = 0; s < HW; s++) {
      if (!(near[s] && fp.isSquare[s])) continue;
      squares.push(s);
      for (let c = fp.pairStart[s]; c < fp.pairStart[s + 1]; c++) pitch = Math.max(pitch, fp.pitch[fp.pairFace[c]]);
    }
    if (!squares.length) pitch = 1.0;
    // midpoint rule on a Gaussian of std w / 2: a sub-pitch of at most 0.4 w, at least 8 a side
    const S = Math.min(MAX_RATE, Math.max(LASER_RATE, Math.ceil(pitch / (0.4 * w))));
    let rays = 0, samples = 0;
    for (const s of squares) {
      const b = fp.block(s, S);
      samples += b.n;
      for (let k = 0; k < b.n; k++) {
        const t = b.texel[k];
        if (!sel[t]) continue;
        const x = b.x[3 * k], y = b.x[3 * k + 1], z = b.x[3 * k + 2];
        const rx = x - o[0], ry = y - o[1], rz = z - o[2];
        const along = rx * d[0] + ry * d[1] + rz * d[2];
        const rho2 = Math.max(rx * rx + ry * ry + rz * rz - along * along, 0);
        const f = 3 * b.face[k];
        const cos = -(nrm[f] * d[0] + nrm[f + 1] * d[1] + nrm[f + 2] * d[2]);
        if (!(along > 0 && rho2 < r2cut && cos > 0)) continue;
        if (cast) {
          rays++;
          if (bvh.anyHit(x - eps * d[0], y - eps * d[1], z - eps * d[2], -d[0], -d[1], -d[2], along - 2 * eps)) continue;
        }
        const cl = cos < 1 ? cos : 1;
        acc[t] += k0 * Math.exp(-2.0 * rho2 / (w * w)) * cl * b.a[k] * fresnelTransmittance(cl, eta);
      }
    }
    this.stats = { light: "laser", samples, rays, rate: S, squares: squares.length, shadowRays: cast };
  }
}
