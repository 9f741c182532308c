"""Procedural, tileable textures (seeded) and their pre-filtered levels, packed in one atlas for fast lookup.

Each texture is S×S texels (S a power of two, so texel indices wrap with ``& (S - 1)``); texture rows run along the
surface's second axis v (row 0 at v = 0, i.e. the *bottom* of a façade), columns along u. Level k of the atlas is the
texture box-filtered over 2^k texels (wrapping), chosen per pixel from the pixel footprint to limit aliasing.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

TEXTURE_SIZE = 256
"""Texels per texture side (power of two)."""
TEXTURE_LEVELS = 4
"""Pre-filtered levels per texture (box filters 1, 2, 4, 8 texels)."""

TEXTURE_NAMES = ("asphalt", "crosswalk", "paving", "brick_facade", "plaster_facade", "foliage", "bark", "plain",
                 "bike_paint", "cloth_check", "cloth_denim", "skin", "rubber")
"""Texture index -> name (the atlas order)."""


@dataclass(frozen=True, eq=False)
class TextureAtlas:
    """All textures at all levels, flattened for ``np.take``."""

    texels: np.ndarray
    """(n_textures, TEXTURE_LEVELS, S, S, C) uint8, C = 3 (RGB) or 1 (mono)."""
    names: tuple[str, ...]
    """Texture names, index-aligned with ``texels``."""

    @property
    def flat(self) -> np.ndarray:
        """(n_textures · L · S · S, C) view for gathering with a flat texel index."""
        return self.texels.reshape(-1, self.texels.shape[-1])

    def index(self, name: str) -> int:
        return self.names.index(name)


def _noise(rng: np.random.Generator, cells: int, size: int = TEXTURE_SIZE) -> np.ndarray:
    """Smooth periodic value noise in [-1, 1] with ``cells`` features per side (exactly tileable)."""
    grid = rng.random((cells, cells), dtype=np.float64).astype(np.float32)
    big = cv2.resize(np.tile(grid, (3, 3)), (3 * size, 3 * size), interpolation=cv2.INTER_CUBIC)
    out = big[size:2 * size, size:2 * size]
    lo, hi = float(out.min()), float(out.max())
    return (2.0 * (out - lo) / max(hi - lo, 1e-6) - 1.0).astype(np.float32)


def _fbm(rng: np.random.Generator, octaves: tuple[int, ...], gains: tuple[float, ...]) -> np.ndarray:
    return sum(g * _noise(rng, c) for c, g in zip(octaves, gains, strict=True))  # type: ignore[return-value]


def _rgb(base: tuple[float, float, float], shade: np.ndarray) -> np.ndarray:
    """(S, S) brightness offsets -> (S, S, 3) float colour around ``base``."""
    return np.asarray(base, dtype=np.float32)[None, None, :] + shade[..., None]


def _wrap_ellipse(img: np.ndarray, center: tuple[int, int], axes: tuple[int, int], angle: float,
                  color: tuple[float, ...]) -> None:
    s = img.shape[0]
    for dy in (-s, 0, s):
        for dx in (-s, 0, s):
            cv2.ellipse(img, (center[0] + dx, center[1] + dy), axes, angle, 0, 360, color, -1, cv2.LINE_AA)


def _asphalt(rng: np.random.Generator) -> np.ndarray:
    shade = _fbm(rng, (8, 32, 128), (10.0, 8.0, 9.0))
    speck = rng.random((TEXTURE_SIZE, TEXTURE_SIZE)).astype(np.float32)
    shade += np.where(speck > 0.985, 45.0, 0.0) - np.where(speck < 0.01, 30.0, 0.0)
    return _rgb((92.0, 92.0, 96.0), shade)


def _crosswalk(rng: np.random.Generator) -> np.ndarray:
    img = _asphalt(rng)
    cols = np.arange(TEXTURE_SIZE)
    # 0.5 m stripes with a 1 m period (128 texels), centred in the period so that a crosswalk spanning whole
    # periods starts and ends with asphalt.
    paint = (((cols % 128) >= 32) & ((cols % 128) < 96))[None, :] & np.ones((TEXTURE_SIZE, 1), bool)
    wear = _fbm(rng, (16, 64), (14.0, 8.0))
    white = _rgb((226.0, 224.0, 215.0), wear)
    return np.where(paint[..., None], white, img)


def _paving(rng: np.random.Generator) -> np.ndarray:
    slab = 64
    shade = _fbm(rng, (16, 128), (6.0, 6.0))
    idx = np.arange(TEXTURE_SIZE) // slab
    per_slab = rng.uniform(-18.0, 18.0, size=(TEXTURE_SIZE // slab, TEXTURE_SIZE // slab)).astype(np.float32)
    shade += per_slab[idx[:, None], idx[None, :]]
    img = _rgb((158.0, 152.0, 140.0), shade)
    grout = ((np.arange(TEXTURE_SIZE) % slab) < 3)
    mask = grout[:, None] | grout[None, :]
    return np.where(mask[..., None], np.float32(88.0), img)


def _window(img: np.ndarray, rng: np.random.Generator, c0: int, c1: int, r0: int, r1: int,
            frame_rgb: tuple[float, float, float]) -> None:
    """Window with frame, glass (vertical reflection gradient, v rows upward) and a cross bar; in place."""
    img[r0:r1, c0:c1] = frame_rgb
    b = 5
    glass_rows = np.linspace(1.0, 0.0, r1 - r0 - 2 * b, dtype=np.float32)[:, None, None]
    tone = rng.uniform(0.0, 1.0)
    glass = (np.array([40.0, 52.0, 66.0], np.float32) + 70.0 * tone * glass_rows
             + 10.0 * _noise(rng, 32)[r0 + b:r1 - b, c0 + b:c1 - b, None])
    img[r0 + b:r1 - b, c0 + b:c1 - b] = glass
    mid_c, mid_r = (c0 + c1) // 2, r0 + int(0.62 * (r1 - r0))
    img[r0 + b:r1 - b, mid_c - 2:mid_c + 2] = frame_rgb
    img[mid_r - 2:mid_r + 2, c0 + b:c1 - b] = frame_rgb
    img[max(r0 - 6, 0):r0, c0 - 6:c1 + 6] = (185.0, 182.0, 175.0)  # sill


def _brick_facade(rng: np.random.Generator) -> np.ndarray:
    s = TEXTURE_SIZE
    rows, cols = np.arange(s), np.arange(s)
    course = rows // 5
    offset = (course % 2) * 8
    brick_id_c = (cols[None, :] + offset[:, None]) // 16
    mortar = ((rows % 5) == 0)[:, None] | (((cols[None, :] + offset[:, None]) % 16) == 0)
    per_brick = rng.uniform(-22.0, 22.0, size=(s // 5 + 1, s // 16 + 2)).astype(np.float32)
    shade = per_brick[course[:, None], brick_id_c] + _fbm(rng, (32, 128), (5.0, 6.0))
    img = _rgb((150.0, 72.0, 52.0), shade)
    img = np.where(mortar[..., None], _rgb((180.0, 172.0, 160.0), 0.5 * shade), img)
    _window(img, rng, 80, 176, 66, 196, (225.0, 222.0, 214.0))
    return img


def _plaster_facade(rng: np.random.Generator) -> np.ndarray:
    shade = _fbm(rng, (8, 32, 128), (8.0, 6.0, 5.0))
    img = _rgb((214.0, 196.0, 150.0), shade)
    img[0:14] = _rgb((150.0, 140.0, 120.0), shade[0:14])  # floor band
    for c0 in (28, 156):
        _window(img, rng, c0, c0 + 72, 70, 200, (90.0, 70.0, 55.0))
        img[70:200, c0 - 18:c0 - 4] = _rgb((60.0, 95.0, 70.0), shade[70:200, c0 - 18:c0 - 4])  # shutters
        img[70:200, c0 + 76:c0 + 90] = _rgb((60.0, 95.0, 70.0), shade[70:200, c0 + 76:c0 + 90])
    return img


def _foliage(rng: np.random.Generator) -> np.ndarray:
    img = _rgb((40.0, 78.0, 34.0), _fbm(rng, (8, 32), (12.0, 10.0)))
    for _ in range(900):
        g = rng.uniform(60.0, 160.0)
        color = (g * rng.uniform(0.35, 0.6), g, g * rng.uniform(0.2, 0.45))
        center = (int(rng.integers(0, TEXTURE_SIZE)), int(rng.integers(0, TEXTURE_SIZE)))
        axes = (int(rng.integers(3, 9)), int(rng.integers(2, 5)))
        _wrap_ellipse(img, center, axes, float(rng.uniform(0, 180)), color)
    return img


def _bark(rng: np.random.Generator) -> np.ndarray:
    streak = cv2.resize(rng.random((8, 64)).astype(np.float32), (TEXTURE_SIZE, TEXTURE_SIZE))
    shade = 30.0 * (streak - 0.5) + _fbm(rng, (32, 128), (6.0, 6.0))
    return _rgb((96.0, 70.0, 48.0), shade)


def _bike_paint(rng: np.random.Generator) -> np.ndarray:
    img = _rgb((200.0, 40.0, 35.0), _fbm(rng, (16,), (10.0,)))
    for k in range(6):
        r = 20 + 40 * k
        img[r:r + 12] = (235.0, 235.0, 230.0) if k % 2 == 0 else (30.0, 30.0, 40.0)
    for _ in range(40):
        c, r = int(rng.integers(0, TEXTURE_SIZE - 20)), int(rng.integers(0, TEXTURE_SIZE - 20))
        img[r:r + int(rng.integers(4, 20)), c:c + int(rng.integers(4, 20))] = rng.uniform(20.0, 240.0, size=3)
    return img


def _cloth_check(rng: np.random.Generator) -> np.ndarray:
    s = TEXTURE_SIZE
    a = ((np.arange(s) // 24) % 2).astype(np.float32)
    check = 0.5 * (a[:, None] + a[None, :])
    base = np.array(rng.uniform(40.0, 200.0, size=3), np.float32)
    other = np.array(rng.uniform(40.0, 200.0, size=3), np.float32)
    img = base[None, None] * (1.0 - check[..., None]) + other[None, None] * check[..., None]
    return img + 8.0 * _noise(rng, 64)[..., None]


def _cloth_denim(rng: np.random.Generator) -> np.ndarray:
    r, c = np.mgrid[0:TEXTURE_SIZE, 0:TEXTURE_SIZE]
    twill = 10.0 * np.sin((r + c) * (2 * np.pi / 8.0)).astype(np.float32)
    return _rgb((48.0, 66.0, 110.0), twill + _fbm(rng, (16, 64), (10.0, 6.0)))


def _skin(rng: np.random.Generator) -> np.ndarray:
    img = _rgb((205.0, 160.0, 130.0), _fbm(rng, (8, 32), (8.0, 4.0)))
    img[150:200, 60:100] = (40.0, 30.0, 25.0)  # eyes / hair bands give the head some texture
    img[150:200, 156:196] = (40.0, 30.0, 25.0)
    img[220:256] = (50.0, 35.0, 25.0)
    return img


def _rubber(rng: np.random.Generator) -> np.ndarray:
    return _rgb((38.0, 38.0, 40.0), _fbm(rng, (16, 64), (6.0, 8.0)))


def _plain(rng: np.random.Generator) -> np.ndarray:
    return np.full((TEXTURE_SIZE, TEXTURE_SIZE, 3), 205.0, np.float32)  # textureless on purpose


_MAKERS = {"asphalt": _asphalt, "crosswalk": _crosswalk, "paving": _paving, "brick_facade": _brick_facade,
           "plaster_facade": _plaster_facade, "foliage": _foliage, "bark": _bark, "plain": _plain,
           "bike_paint": _bike_paint, "cloth_check": _cloth_check, "cloth_denim": _cloth_denim, "skin": _skin,
           "rubber": _rubber}


def _levels(img_u8: np.ndarray) -> np.ndarray:
    """(S, S, C) -> (L, S, S, C): wrap-padded box filters of 1, 2, 4, 8 texels."""
    s = img_u8.shape[0]
    out = [img_u8]
    pad = 8
    padded = np.pad(img_u8, ((pad, pad), (pad, pad), (0, 0)), mode="wrap").astype(np.float32)
    for k in range(1, TEXTURE_LEVELS):
        ksize = 2**k
        blurred = cv2.blur(padded, (ksize, ksize))
        if blurred.ndim == 2:
            blurred = blurred[..., None]
        out.append(np.clip(blurred[pad:pad + s, pad:pad + s] + 0.5, 0, 255).astype(np.uint8))
    return np.stack(out)


def build_texture_atlas(seed: int, mono: bool) -> TextureAtlas:
    """All textures for ``seed`` (RGB, or luma when ``mono``), at all levels."""
    textures = []
    for i, name in enumerate(TEXTURE_NAMES):
        rng = np.random.default_rng([int(seed), 0x7E7, i])
        rgb = np.clip(_MAKERS[name](rng) + 0.5, 0, 255).astype(np.uint8)
        if mono:
            rgb = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)[..., None]
        textures.append(_levels(np.ascontiguousarray(rgb)))
    return TextureAtlas(np.ascontiguousarray(np.stack(textures)), TEXTURE_NAMES)
