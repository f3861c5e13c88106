"""Procedural texture bank for the synthetic world, built from scikit-image's bundled images.

Textures are grey-level, seamless (mirror-tiled), mip-mapped (box-filtered pyramid down to 1x1)
and sampled trilinearly, so that a surface point has (almost) the same intensity from every view:
the brightness-constancy assumption of the photometric loss holds by construction, and far
surfaces do not alias.

Convention:
    texture coordinates ``(s, t)`` are in level-0 texels, texel centres at ``i + 0.5``; textures
    wrap (period = size); ``lod`` is the mip level (0 = full resolution), clipped to the pyramid.
    Everything is NumPy float32; no download (scikit-image ships these images).
"""

from __future__ import annotations

import functools

import numpy as np

__all__ = ["TEXTURE_NAMES", "TextureBank", "texture_bank"]

#: scikit-image images used as textures (all bundled with the package, no download).
TEXTURE_NAMES: tuple[str, ...] = ("gravel", "brick", "grass", "moon", "camera")

_SIZE = 256  # level-0 size after mirror tiling and downsampling (power of two)


def _seamless(img: np.ndarray) -> np.ndarray:
    top = np.concatenate([img, img[:, ::-1]], axis=1)
    return np.concatenate([top, top[::-1]], axis=0)


def _box_down(img: np.ndarray) -> np.ndarray:
    return 0.25 * (img[0::2, 0::2] + img[1::2, 0::2] + img[0::2, 1::2] + img[1::2, 1::2])


def _load(name: str) -> np.ndarray:
    import skimage.data

    img = np.asarray(getattr(skimage.data, name)(), dtype=np.float32) / 255.0
    if img.ndim == 3:
        img = img[..., :3].mean(axis=-1)
    # square crop, mirror-tile to a seamless period, bring to _SIZE by box filtering
    n = min(img.shape[:2])
    n = 1 << int(np.floor(np.log2(n)))
    img = _seamless(img[:n, :n])
    while img.shape[0] > _SIZE:
        img = _box_down(img)
    # normalise contrast: mean 0.5, std 0.16, so every texture carries photometric signal
    img = (img - img.mean()) / max(float(img.std()), 1e-3) * 0.16 + 0.5
    return np.clip(img, 0.05, 0.95).astype(np.float32)


class TextureBank:
    """All textures' mip pyramids packed in one flat array, for vectorised trilinear sampling.

    Args:
        names: scikit-image image names.

    Example:
        >>> bank = texture_bank()
        >>> v = bank.sample(np.zeros(4, np.int64), np.full(4, 3.3, np.float32),
        ...                 np.full(4, 7.1, np.float32), np.zeros(4, np.float32))
        >>> v.shape, bool((v > 0).all() and (v < 1).all())
        ((4,), True)
    """

    def __init__(self, names: tuple[str, ...] = TEXTURE_NAMES) -> None:
        self.names = tuple(names)
        self.size = _SIZE
        self.levels = int(np.log2(_SIZE)) + 1
        chunks: list[np.ndarray] = []
        offsets = np.zeros((len(names), self.levels), dtype=np.int64)
        pos = 0
        for i, name in enumerate(names):
            level = _load(name)
            for lv in range(self.levels):
                offsets[i, lv] = pos
                chunks.append(level.ravel())
                pos += level.size
                if lv + 1 < self.levels:
                    level = _box_down(level)
        self.flat = np.concatenate(chunks).astype(np.float32)
        self.offsets = offsets
        self.level_size = (_SIZE >> np.arange(self.levels)).astype(np.int64)
        self._n32 = self.level_size.astype(np.int32)
        self._inv_period = (self.level_size / _SIZE).astype(
            np.float32
        )  # level-l texels per level-0 texel
        self._offsets32 = offsets.astype(np.int32).ravel()

    def index(self, name: str) -> int:
        """The integer id of texture ``name``."""
        return self.names.index(name)

    def _bilinear(
        self, base: np.ndarray, lv: np.ndarray, s: np.ndarray, t: np.ndarray
    ) -> np.ndarray:
        n = self._n32[lv]
        inv = self._inv_period[lv]
        x = s * inv - np.float32(0.5)
        y = t * inv - np.float32(0.5)
        x0f = np.floor(x)
        y0f = np.floor(y)
        fx = x - x0f
        fy = y - y0f
        m = n - 1
        x0 = x0f.astype(np.int32) & m
        y0 = y0f.astype(np.int32) & m
        x1 = (x0 + 1) & m
        y1 = (y0 + 1) & m
        r0 = base + y0 * n
        r1 = base + y1 * n
        f = self.flat
        a = f.take(r0 + x0)
        b = f.take(r0 + x1)
        c = f.take(r1 + x0)
        d = f.take(r1 + x1)
        top = a + (b - a) * fx
        bot = c + (d - c) * fx
        return top + (bot - top) * fy

    def sample(self, tex: np.ndarray, s: np.ndarray, t: np.ndarray, lod: np.ndarray) -> np.ndarray:
        """Trilinear sample of textures ``tex`` at ``(s, t)`` (level-0 texels), mip level ``lod``.

        Args:
            tex: ``(N,)`` int texture ids.
            s, t: ``(N,)`` float32 texture coordinates in level-0 texels (wrapping).
            lod: ``(N,)`` float32 mip level, clipped to ``[0, levels - 1]``.

        Returns:
            ``(N,)`` float32 intensities in ``(0, 1)``.
        """
        s = np.asarray(s, np.float32)
        t = np.asarray(t, np.float32)
        lod = np.clip(np.asarray(lod, np.float32), 0.0, self.levels - 1.0)
        l0 = np.minimum(lod.astype(np.int32), self.levels - 2)
        w = lod - l0
        flat_lv = np.asarray(tex, np.int32) * self.levels + l0
        base0 = self._offsets32.take(flat_lv)
        base1 = self._offsets32.take(flat_lv + 1)
        a = self._bilinear(base0, l0, s, t)
        b = self._bilinear(base1, l0 + 1, s, t)
        return a + (b - a) * w


@functools.lru_cache(maxsize=1)
def texture_bank() -> TextureBank:
    """The process-wide texture bank (built once, about 2 MB)."""
    return TextureBank()
