// torchsss view: relight an exported transfer model in the browser.
//
// Loads config.json (written by `torchsss view`: the model's URL and the initial light), the
// sidecar NAME.json, the mesh and atlas it names and NAME.onnx (each checked against the
// sidecar's SHA-256), then on every change of the light: the flux entering per texel
// (irradiance.mjs, as torchsss.render.relight computes it) -> the model in onnxruntime-web (WASM;
// WebGPU where the browser has it) -> the exitance texture drawn with WebGL 2 (gl.mjs).
//
// URL parameters: ep=auto|wasm|webgpu (execution provider; default auto), threads=N (WASM
// threads; default min(4, cores)), shadows=auto|rays|none (auto: rays only on a non-convex
// mesh).
//
// window.torchsssTest is the hook the tests and the benchmark drive: ready (a promise of the
// model's facts), relight(light, options) (one whole frame; returns the flux and exitance
// textures as base64 float32, channel-major), benchmark({frames, kind}), error.

import { readAtlas } from "./atlas.mjs";
import { lookAt, Renderer, vertexNormals } from "./gl.mjs";
import { Illuminator } from "./irradiance.mjs";
import { fresnelMoment1Outside, fresnelTransmittance } from "./physics.mjs";
import { readPly } from "./ply.mjs";

const $ = (id) => document.getElementById(id);
const params = new URLSearchParams(location.search);

class ViewError extends Error {}

let readyResolve, readyReject;
const ready = new Promise((res, rej) => { readyResolve = res; readyReject = rej; });
ready.catch(() => {}); // reported on the page; the hook's caller sees the rejection
window.torchsssTest = { ready, error: null };

function showError(err) {
  const msg = err && err.message ? err.message : String(err);
  $("error").textContent = msg;
  $("error").hidden = false;
  window.torchsssTest.error = msg;
  console.error("torchsss view:", msg);
}

function status(msg) {
  $("status").textContent = msg;
}

async function fetchBytes(url, what) {
  let r;
  try {
    r = await fetch(url, { cache: "no-store" });
  } catch (e) {
    throw new ViewError(`could not fetch the ${what} ${url}: ${e.message}`);
  }
  if (!r.ok) throw new ViewError(`could not fetch the ${what} ${url}: HTTP ${r.status}`);
  return r.arrayBuffer();
}

async function sha256Hex(buf) {
  if (!(crypto && crypto.subtle)) return null; // not a secure context: cannot check
  const d = new Uint8Array(await crypto.subtle.digest("SHA-256", buf));
  return Array.from(d, (b) => b.toString(16).padStart(2, "0")).join("");
}

async function checkHash(buf, want, what, file) {
  if (!want) return;
  const got = await sha256Hex(buf);
  if (got !== null && got !== want) {
    throw new ViewError(`the ${what} ${file} is not the one this model was exported with `
      + `(sha256 ${got.slice(0, 12)}... != ${want.slice(0, 12)}... in the sidecar)`);
  }
}

function b64(f32) {
  const u8 = new Uint8Array(f32.buffer, f32.byteOffset, f32.byteLength);
  let s = "";
  for (let i = 0; i < u8.length; i += 0x8000) s += String.fromCharCode.apply(null, u8.subarray(i, i + 0x8000));
  return btoa(s);
}

function percentile(values, p) {
  if (!values.length) return 1;
  const a = Float64Array.from(values).sort();
  const pos = (a.length - 1) * (p / 100);
  const lo = Math.floor(pos), hi = Math.ceil(pos);
  return a[lo] + (a[hi] - a[lo]) * (pos - lo);
}

async function loadOrt(ep, threads) {
  let gpu = false;
  if (ep === "webgpu" || ep === "auto") {
    try {
      gpu = !!(navigator.gpu && (await navigator.gpu.requestAdapter()));
    } catch {
      gpu = false;
    }
    if (ep === "webgpu" && !gpu) throw new ViewError("ep=webgpu: this browser has no WebGPU adapter");
  }
  const base = new URL("ort/", location.href).href;
  const load = async (file) => {
    try {
      return await import(base + file);
    } catch (e) {
      throw new ViewError(`could not load onnxruntime-web (${base}${file}): ${e.message}; install `
        + "the viewer's packages with `npm ci --prefix torchsss/view`");
    }
  };
  let ort = await load(gpu ? "ort.webgpu.min.mjs" : "ort.wasm.min.mjs");
  const setup = (m) => {
    m.env.wasm.wasmPaths = base;
    m.env.wasm.numThreads = threads;
    m.env.logLevel = "error";
  };
  setup(ort);
  return { ort, gpu, load, setup };
}

// Is WebGL drawn by a software rasterizer (SwiftShader, llvmpipe)? Asked of a throwaway context.
function softwareGL() {
  try {
    const gl = document.createElement("canvas").getContext("webgl2");
    if (!gl) return false;
    const ext = gl.getExtension("WEBGL_debug_renderer_info");
    const name = String(gl.getParameter(ext ? ext.UNMASKED_RENDERER_WEBGL : gl.RENDERER));
    gl.getExtension("WEBGL_lose_context")?.loseContext();
    return /swiftshader|llvmpipe|software/i.test(name);
  } catch {
    return false;
  }
}

async function main() {
  const cfg = await (await fetch("config.json", { cache: "no-store" })).json();
  const name = cfg.name;
  $("model-name").textContent = name;
  document.title = `torchsss view: ${name}`;
  status("reading the sidecar");
  const meta = JSON.parse(new TextDecoder().decode(await fetchBytes(cfg.sidecar, "sidecar")));
  for (const k of ["texture_size", "channels", "input", "output", "atlas_file", "mesh_file", "onnx_file"]) {
    if (meta[k] === undefined || meta[k] === null) throw new ViewError(`the sidecar ${cfg.sidecar} has no ${k}`);
  }
  const [H, W] = meta.texture_size;
  const C = meta.channels;
  if (C > 4) throw new ViewError(`the viewer shows at most 4 channels; this model has ${C}`);
  const eta = Number(cfg.eta ?? meta.eta);
  if (!(eta > 0)) throw new ViewError("the sidecar has no eta (index of refraction)");
  const dir = cfg.sidecar.slice(0, cfg.sidecar.lastIndexOf("/") + 1);
  status(`loading the mesh, atlas and model (${(meta.onnx_bytes / 1e6 || 0).toFixed(1)} MB)`);
  const [plyBuf, npzBuf, onnxBuf] = await Promise.all([
    fetchBytes(dir + meta.mesh_file, "mesh"), fetchBytes(dir + meta.atlas_file, "atlas"),
    fetchBytes(dir + meta.onnx_file, "model")]);
  await checkHash(plyBuf, meta.mesh_sha256, "mesh", meta.mesh_file);
  await checkHash(npzBuf, meta.atlas_sha256, "atlas", meta.atlas_file);
  await checkHash(onnxBuf, meta.onnx_sha256, "model", meta.onnx_file);
  const atlas = await readAtlas(npzBuf, meta.atlas_file);
  if (atlas.H !== H || atlas.W !== W) {
    throw new ViewError(`the model expects ${H}x${W} texels but the atlas ${meta.atlas_file} has ${atlas.H}x${atlas.W}`);
  }
  const mesh = readPly(plyBuf, meta.mesh_file);
  const V = atlas.vertices.length / 3;
  if (mesh.positions.length !== 3 * V || mesh.faces.length !== atlas.faces.length) {
    throw new ViewError(`the mesh ${meta.mesh_file} (${mesh.positions.length / 3} vertices, ${mesh.faces.length / 3} `
      + `faces) does not match the atlas ${meta.atlas_file} (${V} vertices, ${atlas.faces.length / 3} faces)`);
  }
  let dmax = 0;
  for (let i = 0; i < mesh.positions.length; i++) dmax = Math.max(dmax, Math.abs(mesh.positions[i] - atlas.vertices[i]));
  for (let i = 0; i < mesh.faces.length; i++) {
    if (mesh.faces[i] !== atlas.faces[i]) throw new ViewError(`the faces of ${meta.mesh_file} differ from the atlas's`);
  }

  status("preparing the texel footprints");
  const illum = new Illuminator(atlas, eta, C);
  if (dmax > 1e-6 * illum.diag) throw new ViewError(`the vertices of ${meta.mesh_file} differ from the atlas's by ${dmax} mm`);
  illum.fine = illum.fp.lattice(16); // the refinement lattice, once (a few hundred ms)
  const fdr = 2 * fresnelMoment1Outside(eta);

  status("starting onnxruntime-web");
  const ep = params.get("ep") || "auto";
  const threads = Number(params.get("threads") || Math.min(4, navigator.hardwareConcurrency || 1));
  const shadows = params.get("shadows") || "auto";
  let rt = await loadOrt(ep, threads);
  let session, backend;
  const opts = (eps) => ({ executionProviders: eps, graphOptimizationLevel: "all" });
  if (rt.gpu) {
    try {
      session = await rt.ort.InferenceSession.create(new Uint8Array(onnxBuf), opts(["webgpu", "wasm"]));
      backend = "webgpu";
    } catch (e) {
      console.warn("WebGPU session failed, using WASM:", e.message);
      rt = { ...rt, ort: await rt.load("ort.wasm.min.mjs") };
      rt.setup(rt.ort);
    }
  }
  if (!session) {
    session = await rt.ort.InferenceSession.create(new Uint8Array(onnxBuf), opts(["wasm"]));
    backend = "wasm";
  }
  const ort = rt.ort;
  const inName = meta.input.name, outName = meta.output.name;

  // ---- drawing
  const canvas = $("view");
  // multisampling (aa=1|0; default: on, but off on a software rasterizer such as SwiftShader,
  // where it quadruples the cost of every pixel)
  const software = softwareGL();
  const aa = params.has("aa") ? params.get("aa") !== "0" : !software;
  const renderer = new Renderer(canvas, { antialias: aa });
  const welded = vertexNormals(atlas.meshVertices, atlas.meshFaces,
    Int32Array.from({ length: atlas.meshVertices.length / 3 }, (_, i) => i));
  const normals = vertexNormals(atlas.meshVertices, atlas.meshFaces, atlas.vmapping);
  renderer.setMesh(mesh.positions, mesh.uv || atlas.uv, normals, mesh.faces, illum.closed);
  renderer.setGrid(H, W, atlas.mask, C);

  const center = illum.center, diag = illum.diag;
  let radius = 0;
  for (let i = 0; i < atlas.meshVertices.length; i += 3) {
    radius = Math.max(radius, Math.hypot(atlas.meshVertices[i] - center[0], atlas.meshVertices[i + 1] - center[1],
      atlas.meshVertices[i + 2] - center[2]));
  }
  // the default camera of torchsss relight: azimuth -70 deg, elevation 30 deg, framing the
  // bounding sphere in a 30 deg field of view
  const cam = { az: -70 * Math.PI / 180, el: 30 * Math.PI / 180, dist: radius / Math.sin(15 * Math.PI / 180) * 1.08, fov: 30 };
  const eye = () => [center[0] + cam.dist * Math.cos(cam.el) * Math.cos(cam.az),
    center[1] + cam.dist * Math.cos(cam.el) * Math.sin(cam.az), center[2] + cam.dist * Math.sin(cam.el)];
  // the field of view spans the canvas's shorter side (relight's images are square)
  const tanHalfY = () => {
    const asp = canvas.clientWidth / Math.max(canvas.clientHeight, 1);
    return Math.tan((cam.fov * Math.PI) / 360) / Math.min(asp, 1);
  };
  const viewOf = () => ({ eye: eye(), at: center, up: [0, 0, 1], fovDeg: (360 / Math.PI) * Math.atan(tanHalfY()),
    near: Math.max(cam.dist - 2 * radius, cam.dist * 0.01), far: cam.dist + 4 * radius + 4 * diag });

  // ---- the light
  const defaultLight = () => {
    const a = -60 * Math.PI / 180, e = 40 * Math.PI / 180;
    return [0, 1, 2].map((k) => center[k] + 2 * diag * [Math.cos(e) * Math.cos(a), Math.cos(e) * Math.sin(a), Math.sin(e)][k]);
  };
  const state = {
    kind: cfg.light_kind || "point",
    point: { position: cfg.light || defaultLight(), intensity: 1.0 },
    laser: { origin: eye(), direction: [center[0] - eye()[0], center[1] - eye()[1], center[2] - eye()[2]], power: 1e-3, radius: 0.5 },
    height: diag,
    ev: 0, scale: null,
    gains: new Array(C).fill(1), on: new Array(C).fill(true), grey: C !== 3,
  };
  const lightOf = () => (state.kind === "point"
    ? { kind: "point", position: state.point.position, intensity: state.point.intensity }
    : { kind: "laser", origin: state.laser.origin, direction: state.laser.direction, power: state.laser.power, radius: state.laser.radius });

  // ---- one frame
  let flux = null, exitance = null, laserHit = null;
  const timings = { irradiance: 0, model: 0, upload: 0, draw: 0, frame: 0 };
  const recent = [];
  async function computeFrame(light, options = {}) {
    if (light.kind === "point" && illum.inside(light.position)) {
      throw new ViewError(`the light must lie outside the object; (${light.position.map((v) => v.toFixed(2))}) mm is inside the mesh`);
    }
    const t0 = performance.now();
    flux = illum.flux(light, { shadows: options.shadows || shadows });
    const t1 = performance.now();
    const out = await session.run({ [inName]: new ort.Tensor("float32", flux, [1, C, H, W]) });
    exitance = out[outName].data;
    const t2 = performance.now();
    if (state.scale === null) autoExposure();
    renderer.setExitance(exitance, state.scale);
    const t3 = performance.now();
    return { irradiance: t1 - t0, model: t2 - t1, upload: t3 - t2, t0 };
  }
  function autoExposure() {
    const f = fresnelTransmittance(1, eta) / (Math.PI * (1 - fdr));
    const v = [];
    for (let i = 0; i < exitance.length; i++) if (exitance[i] > 0) v.push(exitance[i] * f);
    state.scale = v.length ? percentile(v, 99.5) : 1;
  }
  function shade() {
    const k = Math.pow(2, state.ev); // the texture holds B / scale
    const gain = [0, 0, 0, 0];
    for (let c = 0; c < C; c++) gain[c] = state.on[c] ? state.gains[c] * k : 0;
    return { eta, fdr, gain, grey: state.grey };
  }
  function marks() {
    if (state.kind === "point") return [{ points: state.point.position, color: [1.0, 0.85, 0.3], size: 12, depth: true }];
    const o = state.laser.origin, d = state.laser.direction;
    const end = laserHit || [o[0] + d[0] * 2 * cam.dist, o[1] + d[1] * 2 * cam.dist, o[2] + d[2] * 2 * cam.dist];
    return [{ points: [...end], color: [0.3, 1.0, 0.4], size: 6, depth: false }];
  }
  function draw() {
    const t = performance.now();
    renderer.draw(viewOf(), shade(), marks());
    return performance.now() - t;
  }

  // ---- the interactive loop: relight when the light moved, redraw when the view changed
  let dirtyLight = true, dirtyView = true, busy = false, lastStats = -Infinity, frameCount = 0;
  async function relightNow() {
    busy = true;
    dirtyLight = false;
    try {
      const t = await computeFrame(lightOf());
      const td = draw();
      dirtyView = false;
      const now = performance.now();
      Object.assign(timings, { irradiance: t.irradiance, model: t.model, upload: t.upload, draw: td, frame: now - t.t0 });
      recent.push(now);
      while (recent.length && recent[0] < now - 1000) recent.shift();
      frameCount++;
      if (orbit && orbit.record) orbit.record.push({ ...timings, at: now });
      if (now - lastStats > 250) { showStats(); lastStats = now; } // text re-layout costs a frame
      $("error").hidden = true;
    } catch (e) {
      showError(e);
    } finally {
      busy = false;
    }
  }
  // the light orbiting the object (the benchmark's light path), one step each displayed frame
  let orbit = null;
  function orbitLight(kind, a) {
    if (kind === "point") {
      const e = 40 * Math.PI / 180;
      return { kind, position: [center[0] + 2 * diag * Math.cos(e) * Math.cos(a), center[1] + 2 * diag * Math.cos(e) * Math.sin(a),
        center[2] + 2 * diag * Math.sin(e)], intensity: 1 };
    }
    // a laser from the eye, its spot circling the middle of the visible face
    const e = eye(), s = 0.6 * radius;
    const tgt = [center[0] + s * Math.cos(a) * Math.sin(cam.az), center[1] - s * Math.cos(a) * Math.cos(cam.az), center[2] + s * Math.sin(a)];
    return { kind, origin: e, direction: [tgt[0] - e[0], tgt[1] - e[1], tgt[2] - e[2]], power: 1e-3, radius: 0.5 };
  }
  function setLight(light) {
    if (state.kind !== light.kind) {
      for (const r of document.querySelectorAll("input[name=kind]")) r.checked = r.value === light.kind;
      $("point-opts").hidden = light.kind !== "point";
      $("laser-opts").hidden = light.kind !== "laser";
    }
    state.kind = light.kind;
    if (light.kind === "point") Object.assign(state.point, { position: light.position, intensity: light.intensity ?? 1 });
    else {
      Object.assign(state.laser, { origin: light.origin, direction: light.direction, power: light.power ?? 1e-3, radius: light.radius ?? 0.5 });
      const hh = illum.bvh.firstHit(light.origin, light.direction);
      laserHit = hh ? [0, 1, 2].map((k) => light.origin[k] + hh.t * light.direction[k]) : null;
    }
  }
  function loop() {
    requestAnimationFrame(loop);
    if (hookBusy) return;
    if (orbit && !busy) {
      setLight(orbitLight(orbit.kind, (2 * Math.PI * orbit.step++) / orbit.period));
      dirtyLight = true;
    }
    if (dirtyLight && !busy) relightNow();
    else if (dirtyView && !busy && exitance) { draw(); dirtyView = false; }
  }

  function showStats() {
    const f = (v) => v.toFixed(1);
    const p = state.kind === "point" ? state.point.position : laserHit;
    $("stats").textContent = [
      `WebGL ${software ? "software (SwiftShader)" : "hardware"}${aa ? ", multisampled" : ""}`,
      `backend ${backend}${backend === "wasm" ? `, ${ort.env.wasm.numThreads} thread(s)${crossOriginIsolated ? "" : " (not cross-origin isolated)"}` : ""}`,
      `shadows ${illum.stats.shadowRays ? "ray cast" : illum.convex ? "convex mesh: none cast (exact)" : "off"}`,
      `${state.kind === "point" ? "light" : "laser spot"} at ${p ? p.map((v) => v.toFixed(1)).join(", ") : "-"} mm`,
      `irradiance ${f(timings.irradiance)} ms (${illum.stats.samples} samples)`,
      `model ${f(timings.model)} ms · upload ${f(timings.upload)} ms · draw ${f(timings.draw)} ms`,
      `frame ${f(timings.frame)} ms · ${recent.length} fps`,
    ].join("\n");
  }

  // ---- controls
  const chDiv = $("channels");
  const wl = meta.wavelengths_nm;
  for (let c = 0; c < C; c++) {
    const row = document.createElement("div");
    row.className = "row";
    const label = wl && wl.length === C ? `${Math.round(wl[c])} nm` : `c${c}`;
    row.innerHTML = `<label><input type="checkbox" checked data-c="${c}"> ${label}</label>`
      + `<input type="range" min="0" max="4" step="0.01" value="1" data-g="${c}"><span class="val">1.00</span>`;
    chDiv.appendChild(row);
  }
  chDiv.addEventListener("input", (ev) => {
    const t = ev.target;
    if (t.dataset.c !== undefined) state.on[Number(t.dataset.c)] = t.checked;
    if (t.dataset.g !== undefined) {
      state.gains[Number(t.dataset.g)] = Number(t.value);
      t.nextElementSibling.textContent = Number(t.value).toFixed(2);
    }
    dirtyView = true;
  });
  $("grey").checked = state.grey;
  $("grey").addEventListener("change", (ev) => { state.grey = ev.target.checked; dirtyView = true; });
  $("ev").addEventListener("input", (ev) => {
    state.ev = Number(ev.target.value);
    $("ev-val").textContent = `${state.ev >= 0 ? "+" : ""}${state.ev.toFixed(1)} EV`;
    dirtyView = true;
  });
  $("auto").addEventListener("click", () => {
    state.ev = 0;
    $("ev").value = 0;
    $("ev-val").textContent = "+0.0 EV";
    if (exitance) { autoExposure(); renderer.setExitance(exitance, state.scale); }
    dirtyView = true;
  });
  for (const r of document.querySelectorAll("input[name=kind]")) {
    r.checked = r.value === state.kind;
    r.addEventListener("change", (ev) => {
      state.kind = ev.target.value;
      $("point-opts").hidden = state.kind !== "point";
      $("laser-opts").hidden = state.kind !== "laser";
      state.scale = null;
      if (state.kind === "laser") aimLaser(null);
      dirtyLight = true;
    });
  }
  $("point-opts").hidden = state.kind !== "point";
  $("laser-opts").hidden = state.kind !== "laser";
  const num = (id, set) => $(id).addEventListener("change", (ev) => {
    const v = Number(ev.target.value);
    if (Number.isFinite(v) && v > 0) { set(v); dirtyLight = true; }
  });
  $("height").value = (state.height).toFixed(1);
  num("height", (v) => { state.height = v; });
  num("intensity", (v) => { state.point.intensity = v; });
  num("power", (v) => { state.laser.power = v * 1e-3; });
  num("radius", (v) => { state.laser.radius = v; });

  // ---- the pointer: drag on the object moves the light; elsewhere, right or shift turns the view
  function pick(clientX, clientY) {
    const r = canvas.getBoundingClientRect();
    const x = ((clientX - r.left) / r.width) * 2 - 1, y = 1 - ((clientY - r.top) / r.height) * 2;
    const e = eye();
    const f = [center[0] - e[0], center[1] - e[1], center[2] - e[2]];
    const fl = Math.hypot(...f);
    const fw = f.map((v) => v / fl);
    let rt2 = [fw[1] * 1 - fw[2] * 0, fw[2] * 0 - fw[0] * 1, 0]; // forward x up (0, 0, 1)
    const rl = Math.hypot(...rt2) || 1;
    rt2 = rt2.map((v) => v / rl);
    const up = [rt2[1] * fw[2] - rt2[2] * fw[1], rt2[2] * fw[0] - rt2[0] * fw[2], rt2[0] * fw[1] - rt2[1] * fw[0]];
    const th = tanHalfY(), asp = r.width / r.height;
    const d = [0, 1, 2].map((k) => fw[k] + x * th * asp * rt2[k] + y * th * up[k]);
    const hit = illum.bvh.firstHit(e, d);
    if (!hit) return null;
    const p = [0, 1, 2].map((k) => e[k] + hit.t * d[k]);
    const fa = atlas.meshFaces, b = [1 - hit.u - hit.v, hit.u, hit.v];
    const n = [0, 0, 0];
    for (let v = 0; v < 3; v++) for (let k = 0; k < 3; k++) n[k] += b[v] * welded[3 * fa[3 * hit.face + v] + k];
    const nl = Math.hypot(...n) || 1;
    return { p, n: n.map((v) => v / nl), eye: e, dir: d };
  }
  function aimLaser(h) {
    const e = eye();
    const target = h ? h.p : center;
    state.laser.origin = e;
    state.laser.direction = [target[0] - e[0], target[1] - e[1], target[2] - e[2]];
    const hh = illum.bvh.firstHit(e, state.laser.direction);
    laserHit = hh ? [0, 1, 2].map((k) => e[k] + hh.t * state.laser.direction[k]) : null;
  }
  function placeLight(h) {
    if (state.kind === "point") {
      const p = [0, 1, 2].map((k) => h.p[k] + state.height * h.n[k]);
      if (illum.inside(p)) return;
      state.point.position = p;
    } else {
      aimLaser(h);
    }
    dirtyLight = true;
  }
  let drag = null;
  canvas.addEventListener("contextmenu", (ev) => ev.preventDefault());
  canvas.addEventListener("pointerdown", (ev) => {
    canvas.setPointerCapture(ev.pointerId);
    const h = ev.button === 0 && !ev.shiftKey ? pick(ev.clientX, ev.clientY) : null;
    if (h) { drag = { mode: "light" }; placeLight(h); }
    else drag = { mode: "orbit", x: ev.clientX, y: ev.clientY };
  });
  canvas.addEventListener("pointermove", (ev) => {
    if (!drag) return;
    if (drag.mode === "light") {
      const h = pick(ev.clientX, ev.clientY);
      if (h) placeLight(h);
    } else {
      cam.az -= (ev.clientX - drag.x) * 0.01;
      cam.el = Math.min(Math.max(cam.el + (ev.clientY - drag.y) * 0.01, -1.55), 1.55);
      drag.x = ev.clientX; drag.y = ev.clientY;
      if (state.kind === "laser") { aimLaser(laserHit ? { p: laserHit } : null); dirtyLight = true; }
      dirtyView = true;
    }
  });
  canvas.addEventListener("pointerup", () => { drag = null; });
  canvas.addEventListener("wheel", (ev) => {
    ev.preventDefault();
    cam.dist = Math.min(Math.max(cam.dist * Math.exp(ev.deltaY * 0.001), radius * 1.05), radius * 50);
    dirtyView = true;
  }, { passive: false });
  window.addEventListener("resize", () => { dirtyView = true; });

  // ---- the test hook
  let hookBusy = false;
  const hook = window.torchsssTest;
  // what the page shows now: the light, the frames the interactive loop relit, the exposure
  hook.state = () => ({ light: lightOf(), frames: frameCount, ev: state.ev, scale: state.scale,
    timings: { ...timings }, stats: illum.stats, busy, dirtyLight });
  hook.relight = async (light, options = {}) => {
    while (busy) await new Promise((r) => setTimeout(r, 5));
    hookBusy = true;
    try {
      setLight(light);
      state.scale = null;
      const t = await computeFrame(lightOf(), options);
      const td = draw();
      renderer.sync();
      dirtyView = false;
      dirtyLight = false;
      showStats();
      return { flux: b64(flux), exitance: b64(exitance), shape: [C, H, W],
        timings: { ...t, draw: td, t0: undefined }, stats: illum.stats };
    } finally {
      hookBusy = false;
    }
  };
  // frames back to back, the light orbiting the object (point: 2 diagonals away, 40 deg up;
  // laser: from the eye, its spot circling the visible face): per frame the irradiance, the
  // model, the upload and the draw up to a GPU sync (a one-pixel read back), nothing overlapped
  hook.benchmark = async ({ frames = 60, kind = "point", warmup = 10 } = {}) => {
    while (busy) await new Promise((r) => setTimeout(r, 5));
    hookBusy = true;
    try {
      const per = [];
      for (let i = -warmup; i < frames; i++) {
        const light = orbitLight(kind, (2 * Math.PI * i) / Math.max(frames, 1));
        setLight(light);
        const t = await computeFrame(light);
        const t3 = performance.now();
        draw();
        renderer.sync();
        const t4 = performance.now();
        if (i >= 0) per.push({ irradiance: t.irradiance, model: t.model, upload: t.upload, draw: t4 - t3, frame: t4 - t.t0 });
      }
      dirtyView = true;
      return { frames: per, backend, threads: ort.env.wasm.numThreads, isolated: crossOriginIsolated,
        canvas: [canvas.width, canvas.height], samples: illum.stats.samples };
    } finally {
      hookBusy = false;
    }
  };
  // the interactive loop as a user meets it: the light moves one step every displayed frame
  // (requestAnimationFrame) for `seconds`; returns the frames completed per second and each
  // frame's stages (the draw here is the submission: the GPU works on while the next frame's
  // irradiance is computed)
  hook.fps = async ({ seconds = 5, kind = "point", period = 120, warmupSeconds = 1 } = {}) => {
    while (busy || hookBusy) await new Promise((r) => setTimeout(r, 5));
    orbit = { kind, step: 0, period, record: null };
    await new Promise((r) => setTimeout(r, warmupSeconds * 1000));
    orbit.record = [];
    const t0 = performance.now();
    await new Promise((r) => setTimeout(r, seconds * 1000));
    const rec = orbit.record, t1 = performance.now();
    orbit = null;
    return { fps: rec.length / ((t1 - t0) / 1000), frames: rec, seconds: (t1 - t0) / 1000, backend,
      threads: ort.env.wasm.numThreads, canvas: [canvas.width, canvas.height] };
  };

  status("");
  requestAnimationFrame(loop);
  readyResolve({ H, W, C, eta, backend, threads: ort.env.wasm.numThreads, isolated: crossOriginIsolated,
    convex: illum.convex, shadows, fdr, name, software, antialias: aa });
}

main().catch((e) => {
  showError(e);
  status("failed");
  readyReject(e);
});
