"""Slipstream (drafting) for one race: drag and downforce multipliers per car.

For a pair of cars i, j the geometry is taken along their mean heading
h = (h_i + h_j) / |h_i + h_j| (h = (cos yaw, sin yaw)), with d = p_j - p_i:

    x  = d . h                           centre distance along h, > 0: j is ahead
    dy = d . (-h_y, h_x)                 lateral offset
    g  = |x| - (length_i + length_j) / 2 bumper-to-bumper gap

On a straight the mean heading is the leader's heading, the suggested form.
On a curve it is better: for two cars on one circular line the chord between
them is parallel to the mean of their tangents, so a follower in the leader's
tyre tracks has dy = 0 at any gap (the leader's own frame would put it
gap^2 / (2 R) to the side, 2.7 m at 40 m on a 300 m turn, and lose the draft).

Wake weight of the car ahead on the car behind (0 outside the wake):

    W = G(x; L, R - g0) * Q(dy / (1 + k x / w)) * A(g),  x = max(g - g0, 0)
    G(x; L, X) = (exp(-x/L) - exp(-X/L)) / (1 - exp(-X/L)) for x < X, else 0
    Q(dy)      = (exp(-(dy/w)^2) - exp(-(c/w)^2)) / (1 - exp(-(c/w)^2)) for |dy| < c, else 0
    A(g)       = clip(1 + 2 g / (length_i + length_j), 0, 1)

G is the exponential decay over L, shifted down so that it reaches exactly 0
at the range R (no jump there); Q the Gaussian lateral profile of width w with
the same treatment at the cut-off c. The wake spreads as it trails the car:
at gap g its width is w + k x and its cut-off c (1 + k x / w) (k =
lateral_spread, 0.12 by default: 2.3 m wide at a 10 m gap, 3.5 m at 20 m,
where TORCS's cone of about 10 degrees reaches 3.5 m to either side), so a
follower that pulls out of line to pass keeps part of the tow for longer
the further back it starts. A fades the wake out as the follower's
nose moves alongside the leader (g < 0), because cars side by side do not
draft. A pair counts only when both cars are active and faster than
min_speed and their headings differ by less than max_heading_diff. A
follower takes the strongest wake over all cars ahead,

    W_i = max_j W_ij,  drag_i = 1 - r_max W_i,  downforce_i = 1 - k_df W_i.

The maximum, not a product: the nearest car's wake shields the follower from
those further up the line (a third car in a train gets about what the second
gets, not the product), and the factor never falls below 1 - r_max, so a pack
cannot reach an unphysical near-zero drag. (TORCS also uses the strongest
single effect.) The leader's gain is a second, independent mechanism (the
follower fills the leader's low-pressure base), so it multiplies the drag
factor: with V_j = max_i W_ij over the cars i behind j and the integer
n = round(L / leader_decay_m), which turns exp(-x / L) into about
exp(-x / leader_decay_m) and narrows the lateral profile,

    drag_j *= 1 - leader_gain V_j^n.

Both factors are in (0, 1]: slipstream only ever lowers drag (never below
(1 - r_max)(1 - leader_gain)) and only a follower loses downforce. The
downforce factor applies to the car's total downforce (the real loss is
mostly at the front wing).

Default drag factor of a follower exactly behind an identical leader
(bumper-to-bumper gap; centre distance is gap + 4.9 m): 0.50 up to 2 m,
0.55 at 5 m, 0.63 at 10 m, 0.75 at 20 m, 0.90 at 40 m, 1 at 80 m and beyond;
the leader's factor is 0.92 up to 2 m, 0.96 at 5 m, 0.99 at 10 m.

Batching: like ``collision.resolve_collisions``, a vmapped call runs one
kernel over all races with the pair axis major and the race axis minor.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxrace.config import number
from jaxrace.errors import JaxraceError
from jaxrace.race.collision import batched_over_races, sincos


@dataclasses.dataclass(frozen=True)
class SlipstreamConfig:
    """Static slipstream settings (hashable; pass as a static argument).

    Attributes:
        enabled: when False every factor is 1.
        max_reduction: r_max, the follower's drag reduction at gaps <= g0.
        decay_m: L, the wake's exponential decay length, m.
        gap_offset_m: g0, gap below which the wake is at full strength, m.
        lateral_width_m: w, Gaussian width of the wake's lateral profile, m.
        lateral_cutoff_m: c, |dy| beyond which there is exactly no effect, m.
        range_m: R, gap beyond which there is exactly no effect, m.
        leader_gain: the leader's drag reduction with a follower at gap <= g0.
        leader_decay_m: decay length of the leader's gain, m (about a car
            length; applied as the power round(decay_m / leader_decay_m) of
            the wake weight).
        follower_downforce_loss: k_df, the follower's downforce loss at gap <= g0.
        min_speed: both cars must be faster than this, m/s.
        max_heading_diff: largest yaw difference that still drafts, rad
            (< pi / 2).
        lateral_spread: k, growth of the wake's width (and cut-off) per metre
            of gap beyond g0: at gap g the lateral profile has width
            w (1 + k max(g - g0, 0) / w) and cut-off c (1 + k max(g - g0, 0) / w).
    """

    enabled: bool = True
    max_reduction: float = 0.5
    decay_m: float = 28.0
    gap_offset_m: float = 2.0
    lateral_width_m: float = 1.3
    lateral_cutoff_m: float = 4.0
    range_m: float = 80.0
    leader_gain: float = 0.08
    leader_decay_m: float = 5.0
    follower_downforce_loss: float = 0.15
    min_speed: float = 10.0
    max_heading_diff: float = 0.35
    lateral_spread: float = 0.12

    def __post_init__(self):
        for name in ("max_reduction", "leader_gain", "follower_downforce_loss"):
            number(name, getattr(self, name), 0.0, 1.0, high_open=True)
        for name in ("decay_m", "lateral_width_m", "lateral_cutoff_m", "leader_decay_m"):
            number(name, getattr(self, name), 0.0, low_open=True)
        if not 0.0 <= self.gap_offset_m < self.range_m:
            raise JaxraceError(
                f"need 0 <= gap_offset_m < range_m, got gap_offset_m={self.gap_offset_m!r}, "
                f"range_m={self.range_m!r}"
            )
        number("lateral_spread", self.lateral_spread, 0.0)
        number("min_speed", self.min_speed, 0.0)
        number("max_heading_diff", self.max_heading_diff, 0.0, math.pi / 2, low_open=True, high_open=True,
               what="in (0, pi/2) rad")


def _leader_power(config: SlipstreamConfig) -> int:
    return max(1, round(config.decay_m / config.leader_decay_m))


def _tapered_exp(x, scale, cutoff):
    """exp(-x/scale) shifted and rescaled to 1 at x = 0 and exactly 0 at x >= cutoff."""
    floor = math.exp(-cutoff / scale)
    return jnp.maximum((jnp.exp(-x / scale) - floor) / (1.0 - floor), 0.0)


@functools.lru_cache(maxsize=None)
def _tables(num_cars: int):
    """Pairs in cyclic order: block k (shift k = 1..C // 2), row i pairs a = i
    with b = (i + k) mod C, each unordered pair once (for even C the rows of
    shift C / 2 with i >= C / 2 repeat a pair and are masked). Returns the
    one-hot matrix [I; I] (2C, C) that lays a car array out race-minor and
    stacked on itself (rows k .. k + C - 1: the cars rolled by -k), the row
    mask (K, C, 1) and K."""
    num_shifts = num_cars // 2
    eye = np.eye(num_cars, dtype=np.float32)
    keep = np.ones((num_shifts, num_cars, 1), bool)
    if num_cars % 2 == 0 and num_shifts:
        keep[num_shifts - 1, num_shifts:] = False
    return np.concatenate([eye, eye]), keep, num_shifts


def _per_car_max(signed, num_cars, num_shifts):
    """Per-car strongest wake taken and given, from signed pair weights.

    ``signed`` (K, C, R): +W when b is ahead (a follows b), -W when a is
    ahead. Block k holds a = i at row i and b = i + k, so the b side is the
    block rolled down by k. Both sides come from one batched one-hot matmul
    ([I; roll_k] per block): the dot makes XLA write every pair row once to
    a buffer; fused into a roll, XLA recomputed the pair math for every
    output element, strided, 10x slower.

    Returns (taken, given), each (C, R): max over a car's pairs of the wake
    it sits in and of the wake it casts on the car behind.
    """
    eye = np.eye(num_cars, dtype=np.float32)
    mats = np.stack([np.concatenate([eye, np.roll(eye, k, axis=0)]) for k in range(1, num_shifts + 1)])
    both = jnp.einsum("kec,kcr->ker", jnp.asarray(mats, signed.dtype), signed)  # (K, 2C, R)
    as_a, as_b = both[:, :num_cars], both[:, num_cars:]
    taken = functools.reduce(jnp.maximum, [jnp.maximum(as_a[k], -as_b[k]) for k in range(num_shifts)])
    given = functools.reduce(jnp.maximum, [jnp.maximum(-as_a[k], as_b[k]) for k in range(num_shifts)])
    return jnp.maximum(taken, 0.0), jnp.maximum(given, 0.0)


def _slipstream(config: SlipstreamConfig, pos, yaw, vel, length, active, group=None, batched=False):
    """Slipstream kernel for R races: per-car arrays (R, C), pos and vel (R, C, 2).

    Pair arrays are race-minor, (C, R) per shift k. One exact one-hot matmul
    lays the car arrays out race-minor and stacked on themselves (2C, R), so
    that both cars of every pair of a shift are contiguous slices of one
    buffer (no gather; the pair quantities are computed where they are used,
    not written to memory for all 55 pairs first).
    """
    num_races, num_cars = yaw.shape
    dtype = pos.dtype
    twice_eye, keep, num_shifts = _tables(num_cars)
    active = active.astype(bool)
    # Inactive slots may hold anything, NaN included: zero them so that no
    # 0 * NaN from the one-hot matmul reaches a real car's pairs.
    finite = lambda x: jnp.where(active, x, 0.0)  # noqa: E731
    raw = (pos[..., 0], pos[..., 1], yaw, vel[..., 0], vel[..., 1], length)
    raw = [finite(x) for x in raw] + [active.astype(dtype)] + ([] if group is None else [group.astype(dtype)])
    # (2C, 7R): [I; I] @ X^T with X the raw fields stacked along the race
    # axis (a plain copy); the per-car maths below then runs race-minor,
    # where it vectorises (fused into the concatenation it ran as scalar code).
    twice = jnp.einsum("kc,rc->kr", jnp.asarray(twice_eye, dtype), jnp.concatenate(raw, axis=0))
    field = lambda f: twice[:, f * num_races:(f + 1) * num_races]  # noqa: E731
    px, py, yaw_t, vx, vy, length_t, active_t = (field(f) for f in range(7))
    c, s = sincos(yaw_t)
    ok = ((active_t > 0.5) & (vx**2 + vy**2 >= config.min_speed**2)).astype(dtype)
    cars = (px, py, c, s, length_t, ok)
    px, py, ca, sa, len_a, ok_a = (x[:num_cars] for x in cars)
    group_t = None if group is None else field(7)

    reach = config.range_m - config.gap_offset_m
    w2 = config.lateral_width_m**2
    lat_floor = math.exp(-(config.lateral_cutoff_m**2) / w2)
    u_max = math.sin(0.5 * config.max_heading_diff) ** 2
    signed = []
    for k in range(1, num_shifts + 1):
        qx, qy, cb, sb, len_b, ok_b = (x[k:k + num_cars] for x in cars)
        dx, dy = qx - px, qy - py
        hx, hy = ca + cb, sa + sb
        # 1 / |h_a + h_b| = 1 / (2 cos(dyaw / 2)) = 1 / (2 sqrt(1 - u)), u =
        # sin^2(dyaw / 2) = 1 - |h|^2 / 4 <= 0.03 where a pair counts: a short
        # series avoids a sqrt and a division (error < 1e-6 there).
        u = 1.0 - 0.25 * (hx**2 + hy**2)
        inv_h = 0.5 * (1.0 + u * (0.5 + u * (0.375 + u * 0.3125)))
        along = (dx * hx + dy * hy) * inv_h
        lateral = (dy * hx - dx * hy) * inv_h
        half_len = 0.5 * (len_a + len_b)
        gap = jnp.abs(along) - half_len
        x = jnp.maximum(gap - config.gap_offset_m, 0.0)
        if config.lateral_spread > 0.0:  # the wake widens behind the car
            lateral = lateral / (1.0 + (config.lateral_spread / config.lateral_width_m) * x)
        valid = (
            jnp.asarray(keep[k - 1])
            & (ok_a + ok_b > 1.5)
            & (u <= u_max)
            & (gap < config.range_m)
            & (jnp.abs(lateral) < config.lateral_cutoff_m)
        )
        if group_t is not None:  # cars of different groups are in different races
            valid = valid & (group_t[k:k + num_cars] == group_t[:num_cars])
        lat_w = jnp.maximum((jnp.exp(-(lateral**2) / w2) - lat_floor) / (1.0 - lat_floor), 0.0)
        # The floor only keeps a padded zero-length pair finite (value and gradient).
        alongside = jnp.clip(1.0 + gap / jnp.maximum(half_len, 1e-3), 0.0, 1.0)
        wake = jnp.where(valid, _tapered_exp(x, config.decay_m, reach) * lat_w * alongside, 0.0)
        signed.append(jnp.where(along > 0, wake, -wake))
    follow, cast = _per_car_max(jnp.stack(signed), num_cars, num_shifts)
    # The leader's weight: the strongest wake it casts, to the integer power
    # n = round(L / L_leader), which turns the exponential factor exp(-x / L)
    # into about exp(-x / L_leader) (and sharpens the lateral profile).
    lead = jax.lax.integer_pow(cast, _leader_power(config))
    drag_scale = (1.0 - config.max_reduction * follow) * (1.0 - config.leader_gain * lead)
    downforce_scale = 1.0 - config.follower_downforce_loss * follow
    # Back to (R, C) by a one-hot matmul, exact: a transpose would be fused
    # with all of the above and run in the output's race-major order, strided
    # over the pair arrays (30x slower on XLA:CPU).
    eye = jnp.eye(num_cars, dtype=dtype)
    both_scales = jnp.concatenate([drag_scale, downforce_scale], axis=1)  # (C, 2R)
    out = jnp.einsum("cr,ck->rk", both_scales, eye)
    return out[:num_races], out[num_races:]


@functools.lru_cache(maxsize=None)
def _factors(config: SlipstreamConfig):
    return batched_over_races(functools.partial(_slipstream, config))


def slipstream_factors(config: SlipstreamConfig, pos, yaw, vel, length, active, group=None):
    """Aero drag and downforce multipliers from the cars around each car.

    Args:
        config: static ``SlipstreamConfig``.
        pos: (C, 2) CoG positions, m (world frame). yaw: (C,) rad.
        vel: (C, 2) velocities, m/s (world frame). length: (C,) body length, m.
        active: (C,) bool; inactive cars neither give nor take a draft.
        group: None, or (C,) int32: no draft between cars of different
            groups (:attr:`jaxrace.race.state.RaceParams.group`).

    Returns:
        drag_scale: (C,) in (0, 1], multiplies each car's aero drag.
        downforce_scale: (C,) in (0, 1], multiplies each car's downforce.
        vmap it over races: the vmapped call runs one batched kernel.
    """
    num_cars = jnp.shape(pos)[0]
    dtype = jnp.result_type(pos)
    if not config.enabled or num_cars < 2:
        ones = jnp.ones((num_cars,), dtype)
        return ones, ones
    return _factors(config)(pos, yaw, vel, length, active, *(() if group is None else (group,)))
