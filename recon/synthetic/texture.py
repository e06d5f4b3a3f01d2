"""Procedural textures of the synthetic room: value noise, fBm, patterns and shading, a function of the point.

Every planar face carries its own procedural texture, evaluated at the world hit point in the face's 2D
parameterisation (metres), so a surface point has the same colour in every view: patterns (checker, stripes,
bricks, dots, blobs, marble) with per-cell brightness, modulated by multi-scale value noise from 0.5 m down to
4 mm so that features exist at every scale. Shading is a fixed Lambertian term of the face normal only (no view
dependence). Octaves and pattern edges finer than about two pixels are faded out (the texture's footprint-aware
filtering), which keeps images free of aliasing so that colours stay consistent between views.

The per-face texture parameters are the ``FaceTable`` (built by ``recon.synthetic.scene``); it lives here
because shading reads it and the scene's renderer calls the shading.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

PATTERNS = ("checker", "stripes", "bricks", "dots", "blobs", "marble")

_LIGHT = np.array([0.35, 0.55, 0.76]) / np.linalg.norm([0.35, 0.55, 0.76])
_DETAIL_WAVELENGTHS = 0.5 * 0.5 ** np.arange(8)  # metres: 0.5 m ... 3.9 mm


@dataclass
class FaceTable:
    """Per-face data of the scene's planar rectangles (M faces), world frame, metres.

    origin: (M, 3) a corner; axis_u, axis_v: (M, 3) orthonormal in-plane axes of the texture
    parameterisation (uv = ((p - origin) . axis_u, (p - origin) . axis_v)); normal: (M, 3) unit, facing the
    free space. pattern: (M,) index into ``PATTERNS``; color_a, color_b: (M, 3) RGB in [0, 1] (dark, light);
    period: (M,) pattern period in metres; angle: (M,) pattern rotation in radians; tint: (M, 3) colour
    direction of the low-frequency colour noise; seed: (M,) uint32 noise seed.
    """

    origin: np.ndarray
    axis_u: np.ndarray
    axis_v: np.ndarray
    normal: np.ndarray
    pattern: np.ndarray
    color_a: np.ndarray
    color_b: np.ndarray
    period: np.ndarray
    angle: np.ndarray
    tint: np.ndarray
    seed: np.ndarray


_HASH_X, _HASH_Y = np.uint32(0x27D4EB2D), np.uint32(0x165667B1)
_MIX_1, _MIX_2 = np.uint32(0x2C1B3C6D), np.uint32(0x297A2D39)


def _lattice(a: np.ndarray) -> np.ndarray:
    """Integer lattice index (as uint32 bits) of the cell holding each coordinate of a (N,)."""
    return np.floor(a).astype(np.int32).view(np.uint32)


def _finish_hash(h: np.ndarray) -> np.ndarray:
    """Avalanche uint32 h (N,) in place; returns float32 values in [0, 1)."""
    h ^= h >> np.uint32(15)
    h *= _MIX_1
    h ^= h >> np.uint32(12)
    h *= _MIX_2
    h ^= h >> np.uint32(15)
    return h.astype(np.float32) * np.float32(2.0**-32)


def _hash(x: np.ndarray, y: np.ndarray, seed: np.ndarray | np.uint32) -> np.ndarray:
    """Deterministic uniform float32 values in [0, 1) of the lattice cells holding (x, y) (N,), per seed."""
    with np.errstate(over="ignore"):
        h = _lattice(x) * _HASH_X
        h ^= _lattice(y) * _HASH_Y
        h ^= seed
        return _finish_hash(h)


def _offset_seed(seed: np.ndarray, k: int) -> np.ndarray:
    return seed ^ np.uint32((k * 0x9E3779B9) & 0xFFFFFFFF)


def value_noise(x: np.ndarray, y: np.ndarray, seed: np.ndarray | np.uint32) -> np.ndarray:
    """Smooth value noise in [-1, 1] (float32) with unit lattice spacing; x, y (N,) float, seed uint32."""
    fx, fy = np.floor(x), np.floor(y)
    tx, ty = (x - fx).astype(np.float32), (y - fy).astype(np.float32)
    sx = tx * tx * (3 - 2 * tx)
    sy = ty * ty * (3 - 2 * ty)
    with np.errstate(over="ignore"):
        hx0 = fx.astype(np.int32).view(np.uint32) * _HASH_X
        hx1 = hx0 + _HASH_X
        hy0 = fy.astype(np.int32).view(np.uint32) * _HASH_Y
        hy1 = hy0 + _HASH_Y
        hy0 ^= seed
        hy1 ^= seed
        h00, h10 = _finish_hash(hx0 ^ hy0), _finish_hash(hx1 ^ hy0)
        h01, h11 = _finish_hash(hx0 ^ hy1), _finish_hash(hx1 ^ hy1)
    h10 -= h00
    h10 *= sx
    h00 += h10  # row y0
    h11 -= h01
    h11 *= sx
    h01 += h11  # row y1
    h01 -= h00
    h01 *= sy
    h00 += h01
    h00 *= 2
    h00 -= 1
    return h00


def fbm(
    x: np.ndarray,
    y: np.ndarray,
    seed: np.ndarray,
    wavelengths: np.ndarray,
    persistence: float,
    footprint: np.ndarray,
) -> np.ndarray:
    """Multi-octave value noise, roughly in [-1, 1] (float32), with octaves finer than ~2 pixels faded out.

    x, y, footprint: (N,) in the same length unit as ``wavelengths`` (decreasing); seed (N,) uint32.
    An octave's weight is 1 where its wavelength spans >= 4 pixels, fading to 0 at 2 pixels.
    """
    total = np.zeros(len(x), dtype=np.float32)
    half_inv_fp = (0.5 / np.maximum(footprint, 1e-9)).astype(np.float32)
    norm = 0.0
    for k, lam in enumerate(wavelengths):
        amp = persistence**k
        norm += amp
        weight = np.clip(np.float32(lam) * half_inv_fp - 1, 0, 1)
        weight *= np.float32(amp)
        idx = np.flatnonzero(weight)
        if len(idx) == 0:
            continue
        inv = 1.0 / lam
        if 2 * len(idx) > len(x):
            total += weight * value_noise(x * inv, y * inv, _offset_seed(seed, k))
        else:
            total[idx] += weight[idx] * value_noise(x[idx] * inv, y[idx] * inv, _offset_seed(seed[idx], k))
    return total / np.float32(norm)


def _aa_step(d: np.ndarray, w: np.ndarray) -> np.ndarray:
    """0 -> 1 across d = 0 over a ramp of width w (both in pattern units): an anti-aliased step."""
    return np.clip(0.5 + d / np.maximum(w, 1e-6), 0.0, 1.0)


def _square(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Anti-aliased square wave of period 1 in [-1, 1]: +1 on [0, 0.5), -1 on [0.5, 1)."""
    d = 0.25 - np.abs(np.mod(x + 0.25, 1.0) - 0.5)  # signed distance to the nearest edge, + inside
    return 2.0 * _aa_step(d, w) - 1.0


def _pattern(kind: str, x: np.ndarray, y: np.ndarray, w: np.ndarray, seed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pattern mix t in [0, 1] (0: colour a, 1: colour b) and per-cell variation in [-1, 1].

    x, y: (N,) pattern coordinates (one unit = one period); w: (N,) pixel footprint in pattern units.
    """
    zero = np.zeros_like(x)
    if kind == "checker":
        t = 0.5 + 0.5 * _square(x, w) * _square(y, w)
        return t, 2 * _hash(np.floor(2 * x), np.floor(2 * y), seed) - 1
    if kind == "stripes":
        xw = x + 0.35 * fbm(0.3 * x, 0.3 * y, seed, np.array([1.0, 0.5]), 0.5, 0.3 * w)
        return 0.5 + 0.5 * _square(xw, w), 2 * _hash(np.floor(xw), zero, seed) - 1
    if kind == "bricks":
        row = np.floor(2 * y)
        xs = x + 0.5 * np.mod(row, 2)
        col = np.floor(xs)
        fx, fy = xs - col, 2 * y - row
        d = np.minimum(np.minimum(fx, 1 - fx), 0.5 * np.minimum(fy, 1 - fy)) - 0.035
        return _aa_step(d, w), 2 * _hash(col, row, seed) - 1
    if kind == "dots":
        cx, cy = np.floor(x), np.floor(y)
        h1, h2 = _hash(cx, cy, seed), _hash(cx, cy, _offset_seed(seed, 101))
        r = 0.12 + 0.2 * _hash(cx, cy, _offset_seed(seed, 202))
        px, py = cx + 0.5 + 0.5 * (h1 - 0.5), cy + 0.5 + 0.5 * (h2 - 0.5)
        d = r - np.hypot(x - px, y - py)
        return _aa_step(d, w), 2 * h1 - 1
    if kind == "blobs":
        n = fbm(x, y, seed, np.array([1.0, 0.5, 0.25]), 0.55, w)
        return _aa_step(n, 0.08 + w), zero
    if kind == "marble":
        n = fbm(x, y, seed, np.array([1.0, 0.5, 0.25]), 0.5, w)
        return 0.5 + 0.5 * np.sin(2 * np.pi * (x + 1.8 * n)), zero
    raise ValueError(f"unknown pattern {kind!r}")


def _face_projections(faces: FaceTable) -> tuple[np.ndarray, np.ndarray]:
    """Per-face affine maps from world points to (u, v, x, y): A (M, 4, 3) and b (M, 4).

    u, v: metres along the face axes from its origin; x, y: the same rotated by the pattern angle and
    divided by the pattern period (pattern units).
    """
    c, s = np.cos(faces.angle)[:, None], np.sin(faces.angle)[:, None]
    px = (c * faces.axis_u - s * faces.axis_v) / faces.period[:, None]
    py = (s * faces.axis_u + c * faces.axis_v) / faces.period[:, None]
    A = np.stack([faces.axis_u, faces.axis_v, px, py], axis=1)
    return A, np.einsum("mij,mj->mi", A, faces.origin)


def shade_points(
    faces: FaceTable, face: np.ndarray, points: np.ndarray, footprint: np.ndarray, shading: float = 0.25
) -> np.ndarray:
    """Colours (N, 3) uint8 RGB of world points (N, 3), metres, on faces ``face`` (N,) of the table.

    footprint: (N,) metres per pixel on the surface at each point (controls the anti-aliasing only).
    Texture is a function of the point and its face alone (plus the fixed Lambertian term of the normal).
    """
    A, b = _face_projections(faces)
    coords = (np.einsum("nij,nj->ni", A[face], points) - b[face]).astype(np.float32)
    u, v, x, y = coords.T
    seed = faces.seed[face]
    fp = footprint.astype(np.float32)
    w = fp / faces.period[face].astype(np.float32)

    t = np.zeros(len(face), dtype=np.float32)
    cellvar = np.zeros(len(face), dtype=np.float32)
    kinds = faces.pattern[face]
    for k, kind in enumerate(PATTERNS):
        sel = np.flatnonzero(kinds == k)
        if len(sel):
            t[sel], cellvar[sel] = _pattern(kind, x[sel], y[sel], w[sel], seed[sel])

    color_a = faces.color_a.astype(np.float32)
    color_b = faces.color_b.astype(np.float32)
    rgb = color_a[face] + (color_b - color_a)[face] * t[:, None]
    detail = fbm(u, v, _offset_seed(seed, 7), _DETAIL_WAVELENGTHS, 0.8, fp)  # std about 0.18
    gain = 1 + 0.22 * cellvar
    gain *= 1 + 0.9 * detail
    rgb *= gain[:, None]
    rgb += (0.2 * detail)[:, None]
    tint = fbm(u, v, _offset_seed(seed, 11), np.array([0.8, 0.4]), 0.5, fp)
    rgb += (0.12 * tint)[:, None] * faces.tint.astype(np.float32)[face]
    lambert = (1.0 - shading) + shading * np.abs(faces.normal @ _LIGHT)
    rgb *= (255.0 * lambert).astype(np.float32)[face][:, None]
    return np.clip(np.rint(rgb), 0, 255).astype(np.uint8)
