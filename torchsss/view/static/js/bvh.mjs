// Ray casting against a triangle mesh: a bounding-volume hierarchy (median split on the longest
// axis of the centroids' box, 4 triangles a leaf) and the Moller-Trumbore test, in double
// precision. Used for the shadow rays of the irradiance (torchsss.render.relight casts the same
// rays with embree) and for picking the surface point under the pointer.
//
// new Bvh(positions Float64Array(3V), faces Int32Array(3F))
//   .firstHit(o, d, tMax) -> {t, face, u, v} | null (o, d arrays of 3; d need not be unit; the
//       hit is v0 + u (v1 - v0) + v (v2 - v0) of face `face`)
//   .anyHit(ox, oy, oz, dx, dy, dz, tMax) -> bool (a hit with 0 < t < tMax)
//   .contains(p) -> bool (ray parity along three directions; majority vote)

const LEAF = 4;

export class Bvh {
  constructor(positions, faces) {
    const F = faces.length / 3;
    this.pos = positions;
    this.faces = faces;
    const tri = new Float64Array(9 * F); // v0, e1 = v1 - v0, e2 = v2 - v0 per triangle
    const cen = new Float64Array(3 * F);
    for (let f = 0; f < F; f++) {
      const a = 3 * faces[3 * f], b = 3 * faces[3 * f + 1], c = 3 * faces[3 * f + 2];
      for (let k = 0; k < 3; k++) {
        tri[9 * f + k] = positions[a + k];
        tri[9 * f + 3 + k] = positions[b + k] - positions[a + k];
        tri[9 * f + 6 + k] = positions[c + k] - positions[a + k];
        cen[3 * f + k] = (positions[a + k] + positions[b + k] + positions[c + k]) / 3;
      }
    }
    const order = new Int32Array(F);
    for (let i = 0; i < F; i++) order[i] = i;
    // nodes: box (6 floats) and [left, right] or [-start - 1, count] for a leaf
    const boxes = [], links = [];
    const build = (lo, hi) => {
      const id = links.length / 2;
      links.push(0, 0);
      const bb = [Infinity, Infinity, Infinity, -Infinity, -Infinity, -Infinity];
      const cb = [Infinity, Infinity, Infinity, -Infinity, -Infinity, -Infinity];
      for (let i = lo; i < hi; i++) {
        const f = order[i];
        for (let v = 0; v < 3; v++) {
          const p = 3 * faces[3 * f + v];
          for (let k = 0; k < 3; k++) {
            bb[k] = Math.min(bb[k], positions[p + k]);
            bb[3 + k] = Math.max(bb[3 + k], positions[p + k]);
          }
        }
        for (let k = 0; k < 3; k++) {
          cb[k] = Math.min(cb[k], cen[3 * f + k]);
          cb[3 + k] = Math.max(cb[3 + k], cen[3 * f + k]);
        }
      }
      boxes.push(...bb);
      if (hi - lo <= LEAF) {
        links[2 * id] = -lo - 1;
        links[2 * id + 1] = hi - lo;
        return id;
      }
      let ax = 0;
      for (let k = 1; k < 3; k++) if (cb[3 + k] - cb[k] > cb[3 + ax] - cb[ax]) ax = k;
      const sub = Array.from(order.subarray(lo, hi)).sort((p, q) => cen[3 * p + ax] - cen[3 * q + ax]);
      order.set(sub, lo);
      const mid = (lo + hi) >> 1;
      const l = build(lo, mid), r = build(mid, hi);
      links[2 * id] = l;
      links[2 * id + 1] = r;
      return id;
    };
    if (F) build(0, F);
    this.boxes = new Float64Array(boxes);
    this.links = new Int32Array(links);
    this.order = order;
    this.tri = tri;
    this.stack = new Int32Array(128);
    this.nFaces = F;
  }

  _tri(f, ox, oy, oz, dx, dy, dz) {
    // Moller-Trumbore: t of the hit, or -1
    const T = this.tri, b = 9 * f;
    const e1x = T[b + 3], e1y = T[b + 4], e1z = T[b + 5];
    const e2x = T[b + 6], e2y = T[b + 7], e2z = T[b + 8];
    const px = dy * e2z - dz * e2y, py = dz * e2x - dx * e2z, pz = dx * e2y - dy * e2x;
    const det = e1x * px + e1y * py + e1z * pz;
    if (Math.abs(det) < 1e-300) return -1;
    const inv = 1 / det;
    const sx = ox - T[b], sy = oy - T[b + 1], sz = oz - T[b + 2];
    const u = (sx * px + sy * py + sz * pz) * inv;
    if (u < 0 || u > 1) return -1;
    const qx = sy * e1z - sz * e1y, qy = sz * e1x - sx * e1z, qz = sx * e1y - sy * e1x;
    const v = (dx * qx + dy * qy + dz * qz) * inv;
    if (v < 0 || u + v > 1) return -1;
    this._u = u;
    this._v = v;
    return (e2x * qx + e2y * qy + e2z * qz) * inv;
  }

  _box(n, ox, oy, oz, ix, iy, iz, tMax) {
    const B = this.boxes, b = 6 * n;
    let t0 = 0, t1 = tMax;
    let a = (B[b] - ox) * ix, c = (B[b + 3] - ox) * ix;
    t0 = Math.max(t0, Math.min(a, c)); t1 = Math.min(t1, Math.max(a, c));
    a = (B[b + 1] - oy) * iy; c = (B[b + 4] - oy) * iy;
    t0 = Math.max(t0, Math.min(a, c)); t1 = Math.min(t1, Math.max(a, c));
    a = (B[b + 2] - oz) * iz; c = (B[b + 5] - oz) * iz;
    t0 = Math.max(t0, Math.min(a, c)); t1 = Math.min(t1, Math.max(a, c));
    return t0 <= t1; // NaN (0 * inf on a slab's plane) compares false: counted as a miss
  }

  _walk(ox, oy, oz, dx, dy, dz, tMax, any) {
    if (!this.nFaces) return null;
    const ix = 1 / dx, iy = 1 / dy, iz = 1 / dz;
    const st = this.stack, L = this.links, ord = this.order;
    let sp = 0, best = tMax, face = -1, bu = 0, bv = 0;
    st[sp++] = 0;
    while (sp) {
      const n = st[--sp];
      if (!this._box(n, ox, oy, oz, ix, iy, iz, best)) continue;
      const a = L[2 * n], b = L[2 * n + 1];
      if (a < 0) {
        const s = -a - 1;
        for (let i = s; i < s + b; i++) {
          const t = this._tri(ord[i], ox, oy, oz, dx, dy, dz);
          if (t > 0 && t < best) {
            if (any) return { t, face: ord[i], u: this._u, v: this._v };
            best = t; face = ord[i]; bu = this._u; bv = this._v;
          }
        }
      } else {
        st[sp++] = a;
        st[sp++] = b;
      }
    }
    return face >= 0 ? { t: best, face, u: bu, v: bv } : null;
  }

  firstHit(o, d, tMax = Infinity) {
    return this._walk(o[0], o[1], o[2], d[0], d[1], d[2], tMax, false);
  }

  anyHit(ox, oy, oz, dx, dy, dz, tMax) {
    return this._walk(ox, oy, oz, dx, dy, dz, tMax, true) !== null;
  }

  contains(p) {
    const dirs = [[0.5773, 0.5774, 0.5775], [-0.6, 0.64, -0.48], [0.28, -0.96, 0.0123]];
    let votes = 0;
    for (const d of dirs) {
      let n = 0, ox = p[0], oy = p[1], oz = p[2];
      for (let guard = 0; guard < 10000; guard++) {
        const h = this._walk(ox, oy, oz, d[0], d[1], d[2], Infinity, false);
        if (!h) break;
        n++;
        ox += d[0] * (h.t + 1e-9); oy += d[1] * (h.t + 1e-9); oz += d[2] * (h.t + 1e-9);
      }
      votes += n % 2;
    }
    return votes >= 2;
  }
}
