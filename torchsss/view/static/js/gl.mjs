// Drawing the object with WebGL 2 (no library): the mesh with its exitance texture, shaded as
// torchsss.render.relight.render shades a camera view, then exposure, per-channel gains and the
// display curve of torchsss.render.relight.to_display.
//
// Per pixel (fragment): the exitance B [W mm^-2] at the interpolated UV, bilinear over the four
// surrounding texels that are valid, weights renormalized so that gutters never leak in (as
// relight's view): sum_k w_k m_k B_k / sum_k w_k m_k, both sums by the texture hardware's
// bilinear filtering of B m (RGBA32F where OES_texture_float_linear is there, else RGBA16F, so
// pre-divided by the display scale that half floats keep 3 significant digits) and of the mask
// m (in B's alpha for up to 3 channels; see setGrid for the gutters); the radiance
//   L = B F_t(cos theta_o, eta) / (pi (1 - F_dr,ext(eta)))                     [W mm^-2 sr^-1]
// with cos theta_o from the interpolated vertex normal (the welded mesh's angle-weighted vertex
// normals) and the direction to the eye; then x = g_c L_c 2^EV / scale per channel (g_c the
// channel's gain, 0 when off; scale the auto exposure), shown as RGB for 3 channels and as the
// mean of the channels in grey otherwise, through 2x / (1 + x) clipped to [0, 1] and the sRGB
// curve.

const VS = `#version 300 es
precision highp float;
in vec3 a_pos;
in vec2 a_uv;
in vec3 a_nrm;
uniform mat4 u_mvp;
out vec2 v_uv;
out vec3 v_nrm;
out vec3 v_pos;
void main() {
  v_uv = a_uv;
  v_nrm = a_nrm;
  v_pos = a_pos;
  gl_Position = u_mvp * vec4(a_pos, 1.0);
}`;

const FS = `#version 300 es
precision highp float;
precision highp sampler2D;
in vec2 v_uv;
in vec3 v_nrm;
in vec3 v_pos;
uniform sampler2D u_exitance;   // RGBA32F (or 16F), linear filtering: channel c of B m / scale (m in
                                // alpha when there are at most 3 channels)
uniform sampler2D u_mask;       // R32F (or 16F), linear filtering: m = 1 on valid texels (1e-3 on the
                                // rings), read only for 4 channels
uniform int u_packed;           // 1: m is the exitance texture's alpha
uniform vec3 u_eye;
uniform float u_eta;
uniform float u_fdr;            // F_dr,ext(eta)
uniform vec4 u_gain;            // per channel: gain * 2^EV (0 when off)
uniform int u_channels;
uniform int u_grey;             // 1: the mean of the channels in grey
out vec4 o_color;

float fresnelT(float ci, float eta) {
  float arg = 1.0 - (1.0 - ci * ci) / (eta * eta);
  if (arg <= 0.0) return 0.0;
  float ct = sqrt(arg);
  float rpar = (eta * ci - ct) / (eta * ci + ct);
  float rperp = (ci - eta * ct) / (ci + eta * ct);
  return 1.0 - 0.5 * (rpar * rpar + rperp * rperp);
}

vec3 srgb(vec3 y) {
  return mix(12.92 * y, 1.055 * pow(max(y, vec3(0.0)), vec3(1.0 / 2.4)) - 0.055,
             step(vec3(0.0031308), y));
}

void main() {
  // texel (i, j) centre at u = (j + 0.5) / W, v = 1 - (i + 0.5) / H; row i = 0 is t = 0
  vec2 st = vec2(v_uv.x, 1.0 - v_uv.y);
  // the bilinear mean over valid texels: sum w m B / sum w m, both by the filtering hardware
  vec4 Bm = texture(u_exitance, st);
  float m = u_packed == 1 ? Bm.a : texture(u_mask, st).r;
  vec4 B = m > 1e-6 ? Bm / m : vec4(0.0);
  if (u_packed == 1) B.a = 0.0;
  vec3 n = normalize(v_nrm);
  float cosO = clamp(dot(n, normalize(u_eye - v_pos)), 0.0, 1.0);
  vec4 L = B * (fresnelT(cosO, u_eta) / (3.14159265358979 * (1.0 - u_fdr)));
  vec4 x = max(L * u_gain, vec4(0.0));
  vec3 rgb = u_grey == 1 ? vec3(dot(x, vec4(1.0)) / float(u_channels)) : x.rgb;
  rgb = clamp(2.0 * rgb / (1.0 + rgb), 0.0, 1.0);
  o_color = vec4(srgb(rgb), 1.0);
}`;

const VS_MARK = `#version 300 es
precision highp float;
in vec3 a_pos;
uniform mat4 u_mvp;
uniform float u_size;
void main() {
  gl_Position = u_mvp * vec4(a_pos, 1.0);
  gl_PointSize = u_size;
}`;

const FS_MARK = `#version 300 es
precision highp float;
uniform vec3 u_color;
uniform int u_round;
out vec4 o_color;
void main() {
  if (u_round == 1 && length(gl_PointCoord - vec2(0.5)) > 0.5) discard;
  o_color = vec4(u_color, 1.0);
}`;

export class GLError extends Error {}

function compile(gl, vs, fs) {
  const prog = gl.createProgram();
  for (const [type, src] of [[gl.VERTEX_SHADER, vs], [gl.FRAGMENT_SHADER, fs]]) {
    const sh = gl.createShader(type);
    gl.shaderSource(sh, src);
    gl.compileShader(sh);
    if (!gl.getShaderParameter(sh, gl.COMPILE_STATUS)) {
      throw new GLError(`shader did not compile: ${gl.getShaderInfoLog(sh)}`);
    }
    gl.attachShader(prog, sh);
  }
  gl.linkProgram(prog);
  if (!gl.getProgramParameter(prog, gl.LINK_STATUS)) {
    throw new GLError(`shaders did not link: ${gl.getProgramInfoLog(prog)}`);
  }
  return prog;
}

// column-major 4x4 matrices
export function perspective(fovyDeg, aspect, near, far) {
  const f = 1 / Math.tan((fovyDeg * Math.PI) / 360);
  const nf = 1 / (near - far);
  return new Float32Array([f / aspect, 0, 0, 0, 0, f, 0, 0, 0, 0, (far + near) * nf, -1,
    0, 0, 2 * far * near * nf, 0]);
}

export function lookAt(eye, at, up) {
  const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
  const norm = (a) => { const l = Math.hypot(...a) || 1; return a.map((v) => v / l); };
  const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
  const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
  const z = norm(sub(eye, at));
  let x = cross(up, z);
  if (Math.hypot(...x) < 1e-9) x = cross([0, 1, 0], z);
  x = norm(x);
  const y = cross(z, x);
  return new Float32Array([x[0], y[0], z[0], 0, x[1], y[1], z[1], 0, x[2], y[2], z[2], 0,
    -dot(x, eye), -dot(y, eye), -dot(z, eye), 1]);
}

export function multiply(a, b) {
  const o = new Float32Array(16);
  for (let c = 0; c < 4; c++) {
    for (let r = 0; r < 4; r++) {
      let s = 0;
      for (let k = 0; k < 4; k++) s += a[k * 4 + r] * b[c * 4 + k];
      o[c * 4 + r] = s;
    }
  }
  return o;
}

// Angle-weighted vertex normals of the welded mesh (positions 3V', faces 3F), one per atlas vertex
// through vmapping (atlas vertex -> welded vertex).
export function vertexNormals(meshVertices, meshFaces, vmapping) {
  const Vw = meshVertices.length / 3;
  const acc = new Float64Array(3 * Vw);
  const P = (i) => [meshVertices[3 * i], meshVertices[3 * i + 1], meshVertices[3 * i + 2]];
  for (let f = 0; f < meshFaces.length / 3; f++) {
    const ids = [meshFaces[3 * f], meshFaces[3 * f + 1], meshFaces[3 * f + 2]];
    const p = ids.map(P);
    const e1 = [0, 1, 2].map((k) => p[1][k] - p[0][k]), e2 = [0, 1, 2].map((k) => p[2][k] - p[0][k]);
    const n = [e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2], e1[0] * e2[1] - e1[1] * e2[0]];
    const ln = Math.hypot(...n);
    if (!(ln > 0)) continue;
    for (let v = 0; v < 3; v++) {
      const a = p[v], b = p[(v + 1) % 3], c = p[(v + 2) % 3];
      const u = [0, 1, 2].map((k) => b[k] - a[k]), w = [0, 1, 2].map((k) => c[k] - a[k]);
      const cosA = (u[0] * w[0] + u[1] * w[1] + u[2] * w[2]) / (Math.hypot(...u) * Math.hypot(...w) || 1);
      const ang = Math.acos(Math.min(Math.max(cosA, -1), 1));
      for (let k = 0; k < 3; k++) acc[3 * ids[v] + k] += (ang * n[k]) / ln;
    }
  }
  const out = new Float32Array(3 * vmapping.length);
  for (let i = 0; i < vmapping.length; i++) {
    const w = vmapping[i];
    const l = Math.hypot(acc[3 * w], acc[3 * w + 1], acc[3 * w + 2]) || 1;
    for (let k = 0; k < 3; k++) out[3 * i + k] = acc[3 * w + k] / l;
  }
  return out;
}

export class Renderer {
  // opts.antialias: multisampled drawing buffer (default true)
  constructor(canvas, opts = {}) {
    const gl = canvas.getContext("webgl2", { antialias: opts.antialias ?? true });
    if (!gl) throw new GLError("this browser has no WebGL 2");
    this.gl = gl;
    this.canvas = canvas;
    this.prog = compile(gl, VS, FS);
    this.mark = compile(gl, VS_MARK, FS_MARK);
    this.u = {};
    for (const n of ["u_mvp", "u_exitance", "u_mask", "u_eye", "u_eta", "u_fdr", "u_gain",
      "u_channels", "u_grey", "u_packed"]) this.u[n] = gl.getUniformLocation(this.prog, n);
    this.um = {};
    for (const n of ["u_mvp", "u_size", "u_color", "u_round"]) this.um[n] = gl.getUniformLocation(this.mark, n);
    this.markBuf = gl.createBuffer();
    this.markVao = gl.createVertexArray();
    gl.bindVertexArray(this.markVao);
    gl.bindBuffer(gl.ARRAY_BUFFER, this.markBuf);
    const loc = gl.getAttribLocation(this.mark, "a_pos");
    gl.enableVertexAttribArray(loc);
    gl.vertexAttribPointer(loc, 3, gl.FLOAT, false, 0, 0);
    gl.bindVertexArray(null);
  }

  // positions (3V), uv (2V), normals (3V), faces (3F): the mesh as drawn; closed: whether the
  // (welded) mesh is closed, so that its back faces can be culled
  setMesh(positions, uv, normals, faces, closed = false) {
    this.closed = closed;
    const gl = this.gl;
    this.vao = gl.createVertexArray();
    gl.bindVertexArray(this.vao);
    for (const [name, data, size] of [["a_pos", positions, 3], ["a_uv", uv, 2], ["a_nrm", normals, 3]]) {
      const buf = gl.createBuffer();
      gl.bindBuffer(gl.ARRAY_BUFFER, buf);
      gl.bufferData(gl.ARRAY_BUFFER, Float32Array.from(data), gl.STATIC_DRAW);
      const loc = gl.getAttribLocation(this.prog, name);
      gl.enableVertexAttribArray(loc);
      gl.vertexAttribPointer(loc, size, gl.FLOAT, false, 0, 0);
    }
    const ib = gl.createBuffer();
    gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, ib);
    gl.bufferData(gl.ELEMENT_ARRAY_BUFFER, Uint32Array.from(faces), gl.STATIC_DRAW);
    this.nIndex = faces.length;
    gl.bindVertexArray(null);
    // the winding: outward (counter-clockwise seen from outside) unless the signed volume says
    // the faces point in
    let vol = 0;
    for (let f = 0; f < faces.length; f += 3) {
      const a = 3 * faces[f], b = 3 * faces[f + 1], c = 3 * faces[f + 2];
      const P = positions;
      vol += P[a] * (P[b + 1] * P[c + 2] - P[b + 2] * P[c + 1]) - P[a + 1] * (P[b] * P[c + 2] - P[b + 2] * P[c])
        + P[a + 2] * (P[b] * P[c + 1] - P[b + 1] * P[c]);
    }
    this.inward = vol < 0;
  }

  // the texel grid: H x W, mask (HW), channels C (at most 4). For display only, two rings of
  // gutter texels around the valid ones get the mean of their inner neighbours with a weight of
  // 1e-3: where a pixel has a valid texel among its four the ring's share is negligible, and
  // where it has none (at a chart's sharp corner) it shows the nearest values instead of black.
  setGrid(H, W, mask, C) {
    const gl = this.gl;
    this.H = H; this.W = W; this.C = C;
    this.mask = mask;
    const RING_WEIGHT = 1e-3;
    const weight = new Float32Array(H * W);
    for (let t = 0; t < H * W; t++) weight[t] = mask[t] ? 1 : 0;
    this.rings = [];
    for (let r = 0; r < 2; r++) {
      const inner = weight.map((w) => (w > 0 ? 1 : 0));
      const texel = [], start = [0], nbs = [];
      for (let i = 0; i < H; i++) {
        for (let j = 0; j < W; j++) {
          if (inner[i * W + j]) continue;
          let n = 0;
          for (let di = -1; di <= 1; di++) {
            for (let dj = -1; dj <= 1; dj++) {
              const a = i + di, b = j + dj;
              if (a < 0 || b < 0 || a >= H || b >= W || !inner[a * W + b]) continue;
              nbs.push(a * W + b);
              n++;
            }
          }
          if (!n) continue;
          texel.push(i * W + j);
          start.push(nbs.length);
          weight[i * W + j] = RING_WEIGHT;
        }
      }
      this.rings.push({ texel: Int32Array.from(texel), start: Int32Array.from(start), nbs: Int32Array.from(nbs) });
    }
    this.weight = weight;
    const linear = () => {
      for (const p of [gl.TEXTURE_MIN_FILTER, gl.TEXTURE_MAG_FILTER]) gl.texParameteri(gl.TEXTURE_2D, p, gl.LINEAR);
      for (const p of [gl.TEXTURE_WRAP_S, gl.TEXTURE_WRAP_T]) gl.texParameteri(gl.TEXTURE_2D, p, gl.CLAMP_TO_EDGE);
    };
    // 32-bit float textures where they can be filtered (on SwiftShader also the faster), else
    // half floats (always filterable in WebGL 2)
    const f32 = !!gl.getExtension("OES_texture_float_linear");
    this.maskTex = gl.createTexture();
    gl.bindTexture(gl.TEXTURE_2D, this.maskTex);
    gl.texImage2D(gl.TEXTURE_2D, 0, f32 ? gl.R32F : gl.R16F, W, H, 0, gl.RED, gl.FLOAT, weight);
    linear();
    this.exTex = gl.createTexture();
    gl.bindTexture(gl.TEXTURE_2D, this.exTex);
    gl.texImage2D(gl.TEXTURE_2D, 0, f32 ? gl.RGBA32F : gl.RGBA16F, W, H, 0, gl.RGBA, gl.FLOAT,
      new Float32Array(4 * H * W));
    linear();
    this.rgba = new Float32Array(4 * H * W);
  }

  // exitance: Float32Array (C * H * W), channel-major (the model's output), shown divided by
  // scale (the display's unit); uploaded as weight * B / scale
  setExitance(ex, scale = 1) {
    const gl = this.gl, HW = this.H * this.W, C = this.C, rgba = this.rgba, mask = this.mask;
    const k = 1 / scale;
    rgba.fill(0);
    for (let c = 0; c < C; c++) for (let t = 0; t < HW; t++) if (mask[t]) rgba[4 * t + c] = ex[c * HW + t] * k;
    if (C < 4) for (let t = 0; t < HW; t++) rgba[4 * t + 3] = this.weight[t];
    for (const ring of this.rings) { // values: the mean of the inner neighbours (unweighted)
      for (let q = 0; q < ring.texel.length; q++) {
        const t = ring.texel[q], n = ring.start[q + 1] - ring.start[q];
        for (let c = 0; c < C; c++) {
          let sum = 0;
          for (let m = ring.start[q]; m < ring.start[q + 1]; m++) {
            const u = ring.nbs[m];
            sum += rgba[4 * u + c] / (this.weight[u] === 1 ? 1 : this.weight[u]);
          }
          rgba[4 * t + c] = (sum / n) * this.weight[t];
        }
      }
    }
    gl.bindTexture(gl.TEXTURE_2D, this.exTex);
    gl.texSubImage2D(gl.TEXTURE_2D, 0, 0, 0, this.W, this.H, gl.RGBA, gl.FLOAT, rgba);
  }

  resize() {
    const c = this.canvas, dpr = window.devicePixelRatio || 1;
    const w = Math.max(1, Math.round(c.clientWidth * dpr)), h = Math.max(1, Math.round(c.clientHeight * dpr));
    if (c.width !== w || c.height !== h) { c.width = w; c.height = h; }
  }

  // view: {eye, at, up, fovDeg, near, far}; shade: {eta, fdr, gain [4], grey}; marks: [{points
  // (3N), color, size, lines}]
  draw(view, shade, marks = []) {
    const gl = this.gl;
    this.resize();
    gl.viewport(0, 0, this.canvas.width, this.canvas.height);
    gl.clearColor(0.11, 0.12, 0.13, 1);
    gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
    gl.enable(gl.DEPTH_TEST);
    const proj = perspective(view.fovDeg, this.canvas.width / this.canvas.height, view.near, view.far);
    const mvp = multiply(proj, lookAt(view.eye, view.at, view.up));
    this.lastMvp = mvp;
    gl.useProgram(this.prog);
    gl.uniformMatrix4fv(this.u.u_mvp, false, mvp);
    gl.activeTexture(gl.TEXTURE0);
    gl.bindTexture(gl.TEXTURE_2D, this.exTex);
    gl.uniform1i(this.u.u_exitance, 0);
    gl.activeTexture(gl.TEXTURE1);
    gl.bindTexture(gl.TEXTURE_2D, this.maskTex);
    gl.uniform1i(this.u.u_mask, 1);
    gl.uniform3fv(this.u.u_eye, view.eye);
    gl.uniform1f(this.u.u_eta, shade.eta);
    gl.uniform1f(this.u.u_fdr, shade.fdr);
    gl.uniform4fv(this.u.u_gain, shade.gain);
    gl.uniform1i(this.u.u_channels, this.C);
    gl.uniform1i(this.u.u_grey, shade.grey ? 1 : 0);
    gl.uniform1i(this.u.u_packed, this.C < 4 ? 1 : 0);
    // only the outside is drawn (the model's exitance leaves the outer surface): culling the
    // back faces halves what a software rasterizer shades
    if (this.closed) {
      gl.enable(gl.CULL_FACE);
      gl.cullFace(gl.BACK);
      gl.frontFace(this.inward ? gl.CW : gl.CCW);
    }
    gl.bindVertexArray(this.vao);
    gl.drawElements(gl.TRIANGLES, this.nIndex, gl.UNSIGNED_INT, 0);
    gl.disable(gl.CULL_FACE);
    gl.bindVertexArray(null);
    if (marks.length) {
      gl.useProgram(this.mark);
      gl.uniformMatrix4fv(this.um.u_mvp, false, mvp);
      gl.bindVertexArray(this.markVao);
      gl.bindBuffer(gl.ARRAY_BUFFER, this.markBuf);
      for (const m of marks) {
        gl.bufferData(gl.ARRAY_BUFFER, Float32Array.from(m.points), gl.DYNAMIC_DRAW);
        gl.uniform3fv(this.um.u_color, m.color);
        gl.uniform1f(this.um.u_size, m.size || 10);
        gl.uniform1i(this.um.u_round, m.lines ? 0 : 1);
        if (m.depth === false) gl.disable(gl.DEPTH_TEST); else gl.enable(gl.DEPTH_TEST);
        gl.drawArrays(m.lines ? gl.LINES : gl.POINTS, 0, m.points.length / 3);
      }
      gl.bindVertexArray(null);
    }
  }

  // wait until the GPU has drawn (a one-pixel read back)
  sync() {
    const gl = this.gl, px = new Uint8Array(4);
    gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, px);
    return px;
  }
}
