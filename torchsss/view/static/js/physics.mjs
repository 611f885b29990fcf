// The optics of the boundary, as torchsss.physics.optics computes it (double precision).
//
// fresnelReflectance(cos_i, eta): exact unpolarized dielectric Fresnel reflectance F_r (Born and
//   Wolf sec. 1.5): sin^2(theta_t) = (1 - cos_i^2) / eta^2; r_par = (eta c_i - c_t) / (eta c_i +
//   c_t), r_perp = (c_i - eta c_t) / (c_i + eta c_t), F_r = (r_par^2 + r_perp^2) / 2; 1 under total
//   internal reflection. eta = n_t / n_i seen by the light.
// fresnelMoment1Outside(eta): C_1 = int_0^1 F_r(mu; eta) mu dmu for light from outside (64-node
//   Gauss-Legendre, split at the critical cosine when eta < 1), as fresnel_moment(eta, 1,
//   internal=False); F_dr,ext = 2 C_1.
// exitRadianceFactor(cos_o, eta, fdrExt): F_t(cos_o, eta) / (pi (1 - F_dr,ext)) [sr^-1], the
//   radiance per unit radiant exitance (torchsss.render.relight.exit_radiance_factor).

export function fresnelReflectance(ci, eta) {
  const arg = 1.0 - (1.0 - ci * ci) / (eta * eta);
  if (!(arg > 0)) return 1.0;
  const ct = Math.sqrt(arg);
  const rPar = (eta * ci - ct) / (eta * ci + ct);
  const rPerp = (ci - eta * ct) / (ci + eta * ct);
  return 0.5 * (rPar * rPar + rPerp * rPerp);
}

export function fresnelTransmittance(ci, eta) {
  return 1.0 - fresnelReflectance(ci, eta);
}

// Gauss-Legendre nodes and weights on [0, 1] (Newton on P_n from the Chebyshev guesses)
export function gaussLegendre01(n) {
  const x = new Float64Array(n), w = new Float64Array(n);
  for (let i = 0; i < n; i++) {
    let z = Math.cos(Math.PI * (i + 0.75) / (n + 0.5));
    let dp = 0;
    for (let it = 0; it < 100; it++) {
      let p0 = 1, p1 = z;
      for (let k = 2; k <= n; k++) { const p2 = ((2 * k - 1) * z * p1 - (k - 1) * p0) / k; p0 = p1; p1 = p2; }
      dp = n * (z * p1 - p0) / (z * z - 1);
      const dz = p1 / dp;
      z -= dz;
      if (Math.abs(dz) < 1e-16) break;
    }
    let p0 = 1, p1 = z;
    for (let k = 2; k <= n; k++) { const p2 = ((2 * k - 1) * z * p1 - (k - 1) * p0) / k; p0 = p1; p1 = p2; }
    dp = n * (z * p1 - p0) / (z * z - 1);
    x[i] = 0.5 * (1 - z);
    w[i] = 1.0 / ((1 - z * z) * dp * dp); // 2 / ((1 - z^2) P'^2), halved for [0, 1]
  }
  return { x, w };
}

export function fresnelMoment1Outside(eta, n = 64) {
  const { x, w } = gaussLegendre01(n);
  if (eta >= 1) { // light on the thin side: no total internal reflection
    let s = 0;
    for (let k = 0; k < n; k++) s += fresnelReflectance(x[k], eta) * x[k] * w[k];
    return s;
  }
  // light on the dense side (eta_hi = 1 / eta > 1): F_r = 1 below mu_c, and above it the
  // substitution of the refracted cosine (torchsss.physics.optics._moment_dense_side, i = 1)
  const e = 1.0 / eta;
  const muC2 = 1.0 - 1.0 / (e * e);
  let s = muC2 / 2;
  let q = 0;
  for (let k = 0; k < n; k++) q += fresnelReflectance(x[k], e) * x[k] * w[k];
  return s + q / (e * e);
}

export function exitRadianceFactor(cosO, eta, fdrExt) {
  const c = Math.min(Math.max(cosO, 0), 1);
  return fresnelTransmittance(c, eta) / (Math.PI * (1.0 - fdrExt));
}
