"""Procedural material fields: sigma_a(x), sigma_s'(x) per wavelength over an object's volume.

A field maps points ``(N, 3)`` [mm] to coefficients ``(C, N)`` [mm^-1] at the field's
``wavelengths_nm`` (any number of them; the default is the three DISCO lasers, 635/532/476 nm).
Every constituent medium is a pair of :class:`Spectrum` objects tabulated over wavelength and
interpolated log-linearly, so a field is defined at any wavelength, not at three fixed channels.

Presets (:func:`preset_names`, :func:`make_field`):

- ``marble-veined``: white marble (Jensen et al. 2001) with dark veins from 3-D gradient noise.
- ``marble-broad``: the same with veins 3-4x wider (~1.2 mm), resolvable by 0.5 mm texels.
- ``skin-layered``: a three-layer skin-like slab (epidermis / dermis / subcutis), undulating
  interfaces; spectral shapes after Jacques 2013, thicknesses scaled up so that a 0.25-0.5 mm
  voxel grid resolves them. Illustrative, not a measured skin.
- ``inclusions``: a milky block with absorbing and strongly scattering spherical inclusions.
- ``homogeneous:<name>``: any material of :mod:`torchsss.physics.materials`.

References:
    Jensen, Marschner, Levoy, Hanrahan 2001, "A practical model for subsurface light transport",
    Fig. 5 (marble, whole milk, skin). Jacques 2013, "Optical properties of biological tissues: a
    review", Phys. Med. Biol. 58 R37, eqs. 1-2 (mu_s' power law, melanin and blood absorption).
    Perlin 2002, "Improving noise" (gradient noise).
"""

from __future__ import annotations

import abc
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from torchsss._checks import TorchSSSValueError

DEFAULT_WAVELENGTHS_NM: tuple[float, ...] = (635.0, 532.0, 476.0)

# Nominal wavelengths assigned to the R, G, B channels of RGB-measured tables (Jensen 2001 and
# torchsss.physics.materials): the DISCO laser lines. Other wavelengths interpolate between them.
RGB_NOMINAL_NM: tuple[float, ...] = (635.0, 532.0, 476.0)


def _wavelengths(fn: str, wavelengths_nm) -> tuple[float, ...]:
    wl = tuple(float(w) for w in np.atleast_1d(np.asarray(wavelengths_nm, dtype=np.float64)))
    if len(wl) == 0 or not all(np.isfinite(w) and 200.0 <= w <= 3000.0 for w in wl):
        raise TorchSSSValueError(
            f"{fn}(): wavelengths_nm must be a non-empty list of wavelengths in [200, 3000] nm; "
            f"got {list(wavelengths_nm)!r}"
        )
    return wl


@dataclass(frozen=True)
class Spectrum:
    """A positive coefficient [mm^-1] tabulated at wavelengths [nm].

    Interpolated linearly in log(value) over wavelength and held constant beyond the table's ends.
    """

    wavelengths_nm: tuple[float, ...]
    values: tuple[float, ...]

    def __post_init__(self):
        wl = np.asarray(self.wavelengths_nm, dtype=np.float64)
        v = np.asarray(self.values, dtype=np.float64)
        if wl.shape != v.shape or wl.ndim != 1 or wl.size == 0:
            raise TorchSSSValueError(
                "Spectrum(): wavelengths_nm and values must be 1-D of equal length; "
                f"got {wl.shape} and {v.shape}"
            )
        if not np.all(np.isfinite(v)) or np.any(v <= 0):
            raise TorchSSSValueError(f"Spectrum(): values must be finite and > 0; got {list(v)}")
        order = np.argsort(wl)
        object.__setattr__(self, "wavelengths_nm", tuple(wl[order].tolist()))
        object.__setattr__(self, "values", tuple(v[order].tolist()))

    def at(self, wavelengths_nm) -> np.ndarray:
        """Values at ``wavelengths_nm``, shape ``(C,)`` float64 [mm^-1]."""
        wl = np.asarray(wavelengths_nm, dtype=np.float64)
        return np.exp(np.interp(wl, self.wavelengths_nm, np.log(self.values)))

    def scaled(self, factor: float) -> Spectrum:
        return Spectrum(self.wavelengths_nm, tuple(float(v) * factor for v in self.values))


@dataclass(frozen=True)
class Medium:
    """A homogeneous constituent: absorption and reduced scattering spectra [mm^-1]."""

    name: str
    sigma_a: Spectrum
    sigma_s_prime: Spectrum

    @staticmethod
    def rgb(name: str, sigma_a_rgb, sigma_s_prime_rgb) -> Medium:
        """A medium from R, G, B values, assigned to :data:`RGB_NOMINAL_NM`."""
        return Medium(
            name,
            Spectrum(RGB_NOMINAL_NM, tuple(float(v) for v in sigma_a_rgb)),
            Spectrum(RGB_NOMINAL_NM, tuple(float(v) for v in sigma_s_prime_rgb)),
        )


# ---------------------------------------------------------------------------------------------
# 3-D gradient noise (Perlin 2002), vectorized over points
# ---------------------------------------------------------------------------------------------

_GRADS = np.array(
    [[1, 1, 0], [-1, 1, 0], [1, -1, 0], [-1, -1, 0], [1, 0, 1], [-1, 0, 1],
     [1, 0, -1], [-1, 0, -1], [0, 1, 1], [0, -1, 1], [0, 1, -1], [0, -1, -1]],
    dtype=np.float64,
)


def _fade(t: np.ndarray) -> np.ndarray:
    # quintic interpolant 6t^5 - 15t^4 + 10t^3 (Perlin 2002)
    return t * t * t * (t * (t * 6.0 - 15.0) + 10.0)


def gradient_noise(points: np.ndarray, seed: int = 0) -> np.ndarray:
    """Perlin gradient noise at ``points (N, 3)`` (lattice spacing 1), values in about [-1, 1]."""
    p = np.asarray(points, dtype=np.float64)
    perm = np.random.default_rng(seed).permutation(256).astype(np.int64)
    pi = np.floor(p).astype(np.int64)
    pf = p - pi
    u = _fade(pf)
    out = np.zeros(p.shape[0])
    for cx in (0, 1):
        for cy in (0, 1):
            for cz in (0, 1):
                c = np.array([cx, cy, cz])
                ix = pi + c
                h = perm[(perm[(perm[ix[:, 0] & 255] + ix[:, 1]) & 255] + ix[:, 2]) & 255]
                g = _GRADS[h % 12]
                dot = np.einsum("ij,ij->i", g, pf - c)
                w = np.prod(np.where(c == 1, u, 1.0 - u), axis=1)
                out += w * dot
    return out


def fbm(points: np.ndarray, seed: int = 0, octaves: int = 5, lacunarity: float = 2.0,
        gain: float = 0.5) -> np.ndarray:
    """Fractional Brownian motion: a sum of ``octaves`` gradient-noise octaves, normalized so the
    amplitudes sum to 1."""
    p = np.asarray(points, dtype=np.float64)
    total = np.zeros(p.shape[0])
    amp, freq, norm = 1.0, 1.0, 0.0
    for o in range(octaves):
        total += amp * gradient_noise(p * freq, seed=seed * 1009 + o)
        norm += amp
        amp *= gain
        freq *= lacunarity
    return total / norm


# ---------------------------------------------------------------------------------------------
# Fields
# ---------------------------------------------------------------------------------------------


def _points(fn: str, points) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise TorchSSSValueError(f"{fn}(): points must have shape (N, 3); got {tuple(p.shape)}")
    return p


def _blend(media: Sequence[Medium], weights: np.ndarray, wavelengths_nm) -> tuple:
    """Log-space blend: log sigma = sum_k w_k log sigma_k, weights (K, N) summing to 1."""
    la = np.stack([np.log(m.sigma_a.at(wavelengths_nm)) for m in media])  # (K, C)
    ls = np.stack([np.log(m.sigma_s_prime.at(wavelengths_nm)) for m in media])
    return np.exp(la.T @ weights), np.exp(ls.T @ weights)


@dataclass(frozen=True)
class MaterialField(abc.ABC):
    """Abstract base class: call with ``points (N, 3)`` [mm] -> ``(sigma_a, sigma_s_prime)``, each
    ``(C, N)`` float64 [mm^-1] at ``wavelengths_nm``."""

    name: str
    eta: float
    wavelengths_nm: tuple[float, ...] = DEFAULT_WAVELENGTHS_NM
    seed: int = 0

    def __post_init__(self):
        object.__setattr__(
            self, "wavelengths_nm", _wavelengths(type(self).__name__, self.wavelengths_nm)
        )
        if not (np.isfinite(self.eta) and 1.0 <= float(self.eta) <= 3.0):
            raise TorchSSSValueError(
                f"{type(self).__name__}(): eta must lie in [1, 3]; got {self.eta}"
            )

    @property
    def num_channels(self) -> int:
        return len(self.wavelengths_nm)

    def __call__(self, points) -> tuple[np.ndarray, np.ndarray]:
        return self._evaluate(_points(f"{type(self).__name__}.__call__", points))

    @abc.abstractmethod
    def _evaluate(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(sigma_a, sigma_s_prime)``, each ``(C, N)`` float64 [mm^-1], at checked points
        ``p (N, 3)`` float64 [mm]."""

    def describe(self) -> dict:
        """JSON-ready description (written into dataset manifests)."""
        return {"preset": self.name, "type": type(self).__name__, "eta": float(self.eta),
                "seed": int(self.seed), "wavelengths_nm": list(self.wavelengths_nm)}


@dataclass(frozen=True)
class HomogeneousField(MaterialField):
    """One medium everywhere."""

    medium: Medium | None = None

    def _evaluate(self, p):
        n = p.shape[0]
        sa = self.medium.sigma_a.at(self.wavelengths_nm)[:, None] * np.ones(n)
        ss = self.medium.sigma_s_prime.at(self.wavelengths_nm)[:, None] * np.ones(n)
        return sa, ss


@dataclass(frozen=True)
class MarbleField(MaterialField):
    """Marble veins: ``w = (1 - |sin(2 pi s / period + turbulence * fbm(x / noise_scale))|)^p``
    with ``s = x . direction``; coefficients blend log-linearly from ``base`` (w=0) to ``vein``
    (w=1)."""

    base: Medium | None = None
    vein: Medium | None = None
    vein_period_mm: float = 12.0
    direction: tuple[float, float, float] = (0.8, 0.45, 0.4)
    turbulence: float = 4.0
    noise_scale_mm: float = 9.0
    sharpness: float = 6.0

    def vein_weight(self, points) -> np.ndarray:
        """Vein weight in [0, 1] at ``points (N, 3)``."""
        p = _points("MarbleField.vein_weight", points)
        d = np.asarray(self.direction, dtype=np.float64)
        d = d / np.linalg.norm(d)
        phase = 2 * np.pi * (p @ d) / self.vein_period_mm
        phase = phase + self.turbulence * fbm(p / self.noise_scale_mm, seed=self.seed)
        return (1.0 - np.abs(np.sin(phase))) ** self.sharpness

    def _evaluate(self, p):
        w = self.vein_weight(p)
        return _blend([self.base, self.vein], np.stack([1.0 - w, w]), self.wavelengths_nm)


@dataclass(frozen=True)
class LayeredField(MaterialField):
    """Layers stacked below a top plane ``x[axis] = top_mm``: depth ``top_mm - x[axis]``; layer k
    spans cumulative thicknesses; the last layer extends to any depth. Interfaces undulate by
    ``undulation_mm * fbm(x / undulation_scale_mm)``."""

    layers: tuple[Medium, ...] = ()
    thicknesses_mm: tuple[float, ...] = ()  # one fewer than layers
    top_mm: float = 0.0
    axis: int = 2
    undulation_mm: float = 0.0
    undulation_scale_mm: float = 4.0

    def layer_index(self, points) -> np.ndarray:
        """Index of the layer at each point, ``(N,)`` int64."""
        p = _points("LayeredField.layer_index", points)
        depth = self.top_mm - p[:, self.axis]
        if self.undulation_mm:
            depth = depth + self.undulation_mm * fbm(p / self.undulation_scale_mm, seed=self.seed)
        bounds = np.cumsum(self.thicknesses_mm)
        return np.searchsorted(bounds, depth, side="right").astype(np.int64)

    def _evaluate(self, p):
        idx = self.layer_index(p)
        w = (idx[None, :] == np.arange(len(self.layers))[:, None]).astype(np.float64)
        return _blend(self.layers, w, self.wavelengths_nm)


@dataclass(frozen=True)
class InclusionsField(MaterialField):
    """A ``base`` block with spherical inclusions: ``centers_mm (K, 3)``, ``radii_mm (K,)``, each of
    medium ``inclusion_media[kinds[k]]``. Later inclusions win where they overlap."""

    base: Medium | None = None
    inclusion_media: tuple[Medium, ...] = ()
    centers_mm: tuple[tuple[float, float, float], ...] = ()
    radii_mm: tuple[float, ...] = ()
    kinds: tuple[int, ...] = ()

    def inclusion_index(self, points) -> np.ndarray:
        """``(N,)`` int64: -1 in the base, else the index into ``inclusion_media``."""
        p = _points("InclusionsField.inclusion_index", points)
        out = np.full(p.shape[0], -1, dtype=np.int64)
        for c, r, k in zip(self.centers_mm, self.radii_mm, self.kinds, strict=True):
            inside = np.sum((p - np.asarray(c)) ** 2, axis=1) <= r * r
            out[inside] = k
        return out

    def _evaluate(self, p):
        idx = self.inclusion_index(p)
        media = (self.base, *self.inclusion_media)
        w = (idx[None, :] + 1 == np.arange(len(media))[:, None]).astype(np.float64)
        return _blend(media, w, self.wavelengths_nm)


# ---------------------------------------------------------------------------------------------
# Constituents and presets
# ---------------------------------------------------------------------------------------------


def _as_list(x) -> list[float]:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return [float(v) for v in np.asarray(x, dtype=np.float64).ravel()]


def _table_medium(name: str) -> Medium:
    """A :mod:`torchsss.physics.materials` preset as a :class:`Medium`."""
    from torchsss.physics import materials

    m = materials.get(name)
    return Medium.rgb(m.name, _as_list(m.sigma_a), _as_list(m.sigma_s_prime))


# Jensen et al. 2001, Fig. 5, marble (R, G, B) [mm^-1], from torchsss.physics.materials.
_MARBLE = _table_medium("Marble")
# Dark grey-green vein: illustrative, 25-60x the marble's absorption, 1.3x its scattering.
_VEIN = Medium.rgb("marble vein", (0.05, 0.12, 0.30), (2.9, 3.4, 3.9))
_MILK = _table_medium("Wholemilk")  # Jensen et al. 2001, whole milk
_INK = Medium.rgb("absorbing inclusion", (0.15, 0.35, 0.5), (1.2, 1.4, 1.6))
_CHALK = Medium.rgb("scattering inclusion", (0.002, 0.003, 0.005), (9.0, 11.0, 13.0))

_SKIN_NM = (450.0, 476.0, 500.0, 532.0, 560.0, 600.0, 635.0, 700.0)


def _power_law(a_500: float, b: float) -> Spectrum:
    # mu_s'(lambda) = a (lambda / 500 nm)^-b  (Jacques 2013, eq. 2)
    return Spectrum(_SKIN_NM, tuple(a_500 * (w / 500.0) ** -b for w in _SKIN_NM))


# Skin-like layers: epidermis with melanin (mu_a ~ lambda^-3.5, Jacques 2013 eq. 1) ; dermis with
# 1% blood (oxy-haemoglobin bands at 540-580 nm, small in the red) ; subcutis (fat, low absorption).
_EPIDERMIS = Medium(
    "epidermis",
    Spectrum(_SKIN_NM, tuple(0.8 * (w / 500.0) ** -3.5 + 0.02 for w in _SKIN_NM)),
    _power_law(4.6, 1.42),
)
_DERMIS = Medium(
    "dermis",
    Spectrum(_SKIN_NM, (0.22, 0.12, 0.06, 0.19, 0.24, 0.04, 0.012, 0.008)),
    _power_law(3.0, 1.42),
)
_SUBCUTIS = Medium(
    "subcutis",
    Spectrum(_SKIN_NM, (0.012, 0.010, 0.008, 0.012, 0.014, 0.005, 0.003, 0.003)),
    _power_law(1.6, 0.8),
)

_PRESETS = ("marble-veined", "marble-broad", "skin-layered", "inclusions")


def preset_names() -> list[str]:
    """Names accepted by :func:`make_field`: the procedural presets and ``homogeneous:<name>`` for
    every :func:`torchsss.physics.materials.names` entry."""
    from torchsss.physics import materials

    return [*_PRESETS, *(f"homogeneous:{n}" for n in materials.names())]


def _bounds(fn: str, bounds) -> np.ndarray:
    if bounds is None:
        return np.array([[-20.0, -20.0, -20.0], [20.0, 20.0, 20.0]])
    b = np.asarray(bounds, dtype=np.float64)
    if b.shape != (2, 3) or not np.all(b[1] > b[0]):
        raise TorchSSSValueError(
            f"{fn}(): bounds must be [[xmin, ymin, zmin], [xmax, ymax, zmax]] with max > min; "
            f"got {bounds!r}"
        )
    return b


def make_field(name: str, *, seed: int = 0, wavelengths_nm=DEFAULT_WAVELENGTHS_NM,
               bounds=None) -> MaterialField:
    """A named preset field for an object occupying ``bounds`` ``(2, 3)`` [mm].

    Args:
        name: one of :func:`preset_names`.
        seed: seeds the noise and the inclusion placement (same seed, same field).
        wavelengths_nm: the field's channels, any number.
        bounds: the object's axis-aligned bounds in mm (sets layer top and inclusion placement);
            default a 40 mm cube about the origin.
    """
    fn = "make_field"
    wl = _wavelengths(fn, wavelengths_nm)
    b = _bounds(fn, bounds)
    size = float(np.min(b[1] - b[0]))
    if name in ("marble-veined", "marble-broad"):
        # marble-broad: the same veins, 3-4x wider (sharpness 1.5: ~1.2 mm at a 10 mm period
        # instead of ~0.35 mm), so that a fit's 0.5 mm texels and ~2 mm hit spacing can see them
        return MarbleField(name, eta=1.5, wavelengths_nm=wl, seed=seed, base=_MARBLE, vein=_VEIN,
                           vein_period_mm=max(4.0, 0.4 * size), noise_scale_mm=max(3.0, 0.3 * size),
                           sharpness=6.0 if name == "marble-veined" else 1.5)
    if name == "skin-layered":
        return LayeredField(name, eta=1.4, wavelengths_nm=wl, seed=seed,
                            layers=(_EPIDERMIS, _DERMIS, _SUBCUTIS), thicknesses_mm=(0.5, 2.0),
                            top_mm=float(b[1, 2]), axis=2, undulation_mm=0.25,
                            undulation_scale_mm=3.0)
    if name == "inclusions":
        rng = np.random.default_rng(seed)
        k = 10
        radii = rng.uniform(0.08, 0.16, size=k) * size
        centers = rng.uniform(b[0] + 0.15 * size, b[1] - 0.15 * size, size=(k, 3))
        kinds = rng.integers(0, 2, size=k)
        return InclusionsField(
            name, eta=1.35, wavelengths_nm=wl, seed=seed, base=_MILK,
            inclusion_media=(_INK, _CHALK),
            centers_mm=tuple(tuple(c) for c in centers.tolist()),
            radii_mm=tuple(radii.tolist()), kinds=tuple(int(x) for x in kinds),
        )
    if name.startswith("homogeneous:"):
        from torchsss.physics import materials

        mat_name = name.split(":", 1)[1]
        if mat_name not in materials.names():
            raise TorchSSSValueError(
                f"{fn}(): name must be one of {list(_PRESETS)} or homogeneous:<name> with a "
                f"torchsss.physics.materials name (torchsss simulate --material list); got {name!r}"
            )
        m = materials.get(mat_name)
        return HomogeneousField(name, eta=float(m.eta), wavelengths_nm=wl, seed=seed,
                                medium=_table_medium(mat_name))
    raise TorchSSSValueError(
        f"{fn}(): name must be one of {list(_PRESETS)} or homogeneous:<name> with a "
        f"torchsss.physics.materials name (torchsss simulate --material list); got {name!r}"
    )


__all__ = [
    "DEFAULT_WAVELENGTHS_NM", "RGB_NOMINAL_NM", "Spectrum", "Medium", "MaterialField",
    "HomogeneousField", "MarbleField", "LayeredField", "InclusionsField", "gradient_noise", "fbm",
    "make_field", "preset_names",
]
