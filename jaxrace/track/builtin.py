"""Built-in tracks: the LVMS-like oval and procedural road courses.

``lvms``: a counter-clockwise D-oval built from a closed curvature-segment
model of Las Vegas Motor Speedway (published geometry, recipe of
racing-facts.md 2.3): two 445 m turn cores of radius 232 m joined to the
straights by 130 m clothoids, a 700 m front-stretch dogleg of radius 625 m and
a straight back stretch whose length is solved so that the loop closes; 15 m
wide (7.5 m each side); banking 20 deg in the turns, 9 deg on the front
stretch, 6 deg on the back stretch, ramped linearly across the clothoids.
s = 0 is the start/finish line in the middle of the front stretch.

``procedural:<seed>``: a road course from a smooth random star-shaped outline
r(theta) = R0 (1 + sum_k a_k cos(k theta + phi_k)), which cannot intersect
itself; the amplitudes shrink until the minimum radius of curvature is at
least ``min_radius_m``, then the outline is scaled to a length drawn in
``length_range_m``. Widths vary smoothly in ``width_range_m``. Every seed
gives a valid circuit.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
from scipy.optimize import brentq

from jaxrace.errors import JaxraceError
from jaxrace.track.track import Track, make_track

# LVMS recipe (racing-facts.md 2.3)
LVMS_TURN_RADIUS_M = 232.0
LVMS_CLOTHOID_M = 130.0
LVMS_DOGLEG_CURVATURE = 0.0016  # 1/m (R 625 m)
LVMS_DOGLEG_M = 700.0
LVMS_HALF_WIDTH_M = 7.5
LVMS_BANK_TURNS_DEG = 20.0
LVMS_BANK_FRONT_DEG = 9.0
LVMS_BANK_BACK_DEG = 6.0


def _integrate_segments(segments, step=0.05):
    """Integrates (length, kappa0, kappa1, bank0, bank1) segments into x, y, heading, bank."""
    pieces_k, pieces_b = [], []
    for length, k0, k1, b0, b1 in segments:
        n = max(2, int(np.ceil(length / step)))
        u = (np.arange(n) + 0.5) / n
        pieces_k.append((k0 + (k1 - k0) * u, np.full(n, length / n)))
        pieces_b.append(b0 + (b1 - b0) * u)
    kappa = np.concatenate([k for k, _ in pieces_k])
    dl = np.concatenate([d for _, d in pieces_k])
    bank = np.concatenate(pieces_b)
    heading = np.concatenate([[0.0], np.cumsum(kappa * dl)])
    mid = 0.5 * (heading[1:] + heading[:-1])
    x = np.concatenate([[0.0], np.cumsum(np.cos(mid) * dl)])
    y = np.concatenate([[0.0], np.cumsum(np.sin(mid) * dl)])
    s = np.concatenate([[0.0], np.cumsum(dl)])
    return s, x, y, heading, np.concatenate([bank, bank[:1]])


def _lvms_segments(back_half):
    kc = 1.0 / LVMS_TURN_RADIUS_M
    kf = LVMS_DOGLEG_CURVATURE
    lr = LVMS_CLOTHOID_M
    core = (np.pi - lr * kc / 2 - lr * (kc + kf) / 2 - kf * LVMS_DOGLEG_M / 2) / kc
    bt, bf, bb = np.deg2rad([LVMS_BANK_TURNS_DEG, LVMS_BANK_FRONT_DEG, LVMS_BANK_BACK_DEG])
    return [
        (back_half, 0.0, 0.0, bb, bb),
        (lr, 0.0, kc, bb, bt),
        (core, kc, kc, bt, bt),
        (lr, kc, kf, bt, bf),
        (LVMS_DOGLEG_M, kf, kf, bf, bf),
        (lr, kf, kc, bf, bt),
        (core, kc, kc, bt, bt),
        (lr, kc, 0.0, bt, bb),
        (back_half, 0.0, 0.0, bb, bb),
    ]


def lvms_outline(spacing=1.0):
    """Centre line (M,2), half widths and banking of the LVMS oval, s = 0 at start/finish."""

    def x_gap(back_half):
        _, x, _, _, _ = _integrate_segments(_lvms_segments(back_half), step=0.25)
        return x[-1]

    back_half = brentq(x_gap, 50.0, 400.0, xtol=1e-6)
    s, x, y, _, bank = _integrate_segments(_lvms_segments(back_half))
    length = s[-1]
    # Start at the back-straight midpoint heading +x; the front stretch midpoint
    # is half a lap on. Close exactly (the residual is well under a millimetre).
    num = int(round(length / spacing))
    s_new = (np.arange(num) * (length / num) + 0.5 * length) % length
    xy = np.stack([np.interp(s_new, s, x), np.interp(s_new, s, y)], axis=1)
    bank_new = np.interp(s_new, s, bank)
    # Orient so the front stretch runs east along the south side (x east, y north).
    xy = -xy
    xy -= xy.mean(axis=0)
    half = np.full(num, LVMS_HALF_WIDTH_M)
    return xy, half, half.copy(), bank_new, float(back_half)


@dataclasses.dataclass(frozen=True)
class ProceduralConfig:
    """Settings of the procedural road-course generator."""

    length_range_m: tuple[float, float] = (2500.0, 4500.0)
    width_range_m: tuple[float, float] = (11.0, 16.0)  # total width
    min_radius_m: float = 30.0
    harmonics: int = 7
    points: int = 720


def procedural_outline(seed: int, config: ProceduralConfig = ProceduralConfig()):
    """Centre line (M,2), half widths (M,), (M,) of a procedural road course."""
    rng = np.random.default_rng(np.random.SeedSequence([0x6A61, int(seed)]))
    m = config.points
    theta = np.arange(m) * (2 * np.pi / m)
    k = np.arange(2, config.harmonics + 2)
    amp = rng.uniform(0.3, 1.0, k.size) / k**1.1
    amp *= rng.uniform(0.25, 0.55) / amp.sum()
    phase = rng.uniform(0, 2 * np.pi, k.size)
    clockwise = bool(rng.integers(2))
    target_len = rng.uniform(*config.length_range_m)
    width_mean = rng.uniform(*config.width_range_m)
    w_amp = rng.uniform(0.0, 0.2)
    w_phase = rng.uniform(0, 2 * np.pi, 2)
    for _ in range(60):
        r = 1.0 + np.sum(amp[:, None] * np.cos(k[:, None] * theta[None] + phase[:, None]), axis=0)
        xy = np.stack([r * np.cos(theta), r * np.sin(theta)], axis=1)
        seg = np.linalg.norm(np.roll(xy, -1, 0) - xy, axis=1)
        scale = target_len / seg.sum()
        xy *= scale
        d1 = (np.roll(xy, -1, 0) - np.roll(xy, 1, 0)) / 2
        d2 = np.roll(xy, -1, 0) - 2 * xy + np.roll(xy, 1, 0)
        kappa = np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / np.linalg.norm(d1, axis=1) ** 3
        if np.all(kappa * config.min_radius_m < 1.0) and np.all(r > 0.2):
            break
        amp *= 0.85
    else:  # pragma: no cover - the amplitudes shrink to a circle, which always passes
        raise JaxraceError(f"procedural:{seed}: could not generate a valid course")
    if clockwise:
        xy = xy[::-1].copy()
    u = np.arange(m) / m * 2 * np.pi
    width = width_mean * (1 + w_amp * np.sin(2 * u + w_phase[0]) * np.cos(3 * u + w_phase[1]))
    half = 0.5 * np.clip(width, *config.width_range_m)
    # Start on the longest low-curvature stretch so a grid sits on a straight.
    start = int(np.argmin(np.convolve(np.tile(kappa, 2), np.ones(31), "same")[m // 2: m // 2 + m])
                + m // 2) % m
    xy = np.roll(xy, -start, 0)
    half = np.roll(half, -start)
    return xy, half, half.copy()


BUILTIN = ("lvms",)
PROCEDURAL_PREFIX = "procedural:"


@functools.lru_cache(maxsize=16)
def _builtin_cached(name: str) -> Track:
    # Analytic outlines carry no survey noise: no smoothing.
    if name == "lvms":
        xy, wl, wr, bank, _ = lvms_outline()
        return make_track(xy, wl, wr, bank, name="lvms", source="builtin track lvms", smoothing_m=0.0)
    seed_text = name[len(PROCEDURAL_PREFIX):]
    xy, wl, wr = procedural_outline(int(seed_text))
    return make_track(xy, wl, wr, None, name=name, source=name, smoothing_m=0.0)


def builtin_track(name: str) -> Track:
    """A built-in track by name: ``lvms`` or ``procedural:<seed>`` (its geometry, cached per process)."""
    if name in BUILTIN:
        return _builtin_cached(name)
    if name.startswith(PROCEDURAL_PREFIX):
        seed_text = name[len(PROCEDURAL_PREFIX):]
        if not seed_text.isdigit():
            raise JaxraceError(f"procedural track seed must be a non-negative integer, got {seed_text!r} "
                               f"in {name!r}")
        return _builtin_cached(f"{PROCEDURAL_PREFIX}{int(seed_text)}")
    raise JaxraceError(f"unknown track {name!r}; built-in tracks are {', '.join(BUILTIN)} and "
                       f"{PROCEDURAL_PREFIX}<seed>, or give a path to a .csv track file")
