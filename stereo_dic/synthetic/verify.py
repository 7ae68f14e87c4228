"""Independent checks of rendered images: image shifts by phase correlation.

Kept apart from the DIC code on purpose: the renderer is proven right with a method that
shares nothing with the tracker (Fourier phase, no interpolation, no subsets).
"""
from __future__ import annotations

import numpy as np

from stereo_dic.errors import InputError


def phase_correlation_shift(reference: np.ndarray, current: np.ndarray, *,
                            max_frequency: float = 0.2, iterations: int = 3) -> tuple[float, float]:
    """Translation (dx, dy) with current(x) ~ reference(x - d), to ~1e-3 px on speckle images.

    Integer peak of the phase correlation, then a weighted least-squares fit of the plane
    phase(f) = -2 pi f . d of the cross-power spectrum at frequencies below ``max_frequency``
    (cycles/px), where speckle images carry most energy; both images are Hann-windowed.
    """
    a = np.asarray(reference, dtype=np.float64)
    b = np.asarray(current, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 2:
        raise InputError("phase correlation needs two 2D images of the same shape")
    rows, cols = a.shape
    win = np.outer(np.hanning(rows), np.hanning(cols))
    A = np.fft.fft2((a - a.mean()) * win)
    B = np.fft.fft2((b - b.mean()) * win)
    C = B * np.conj(A)
    r = np.fft.ifft2(C / np.maximum(np.abs(C), 1e-300)).real
    iy, ix = np.unravel_index(int(np.argmax(r)), r.shape)
    d = np.array([ix - cols if ix > cols // 2 else ix, iy - rows if iy > rows // 2 else iy], float)
    fy, fx = np.meshgrid(np.fft.fftfreq(rows), np.fft.fftfreq(cols), indexing="ij")
    sel = (np.hypot(fx, fy) < max_frequency) & (np.abs(C) > 0)
    fx, fy, Cs = fx[sel], fy[sel], C[sel]
    w = np.abs(Cs)
    M = np.column_stack([fx, fy]) * (-2 * np.pi)
    for _ in range(iterations):
        phi = np.angle(Cs * np.exp(2j * np.pi * (fx * d[0] + fy * d[1])))
        step, *_ = np.linalg.lstsq(M * w[:, None], phi * w, rcond=None)
        d = d + step
    return float(d[0]), float(d[1])
