"""Car-car collisions for one race: oriented rectangles, impulses, projection.

Each car body is a rectangle of ``length`` x ``width`` centred on the CoG and
aligned with the yaw (a simplification: the real AV-21 CoG sits about 0.3 m
behind the middle of the body). ``resolve_collisions`` takes one race of C
cars; the caller vmaps it over races.

Broad phase. Every pair (a, b), a < b, takes a separating-axis test with the
largest body of the batch (a conservative superset of the true overlaps); the
first K = ``max_contacts`` candidates of a race, in pair order, get a slot.
The test itself runs in a cyclic order (car i against car i + k mod C,
k = 1..C/2: the partner rows are contiguous slices of the cars stacked on
themselves, with no gather); the prefix counts that assign the slots map it
back to pair order, so the choice of slots is the same. Given the cars'
progress along the lap (the race step passes it on a track with a declared
crossover), a pair whose progress differs by more than
``max_progress_gap_m`` (modulo the lap) is never a candidate: on a track that
crosses itself (a bridge, :mod:`jaxrace.track.prepare`) two cars can share an
x-y position on different levels. Bodies that touch on one level are at most
a body diagonal d apart, which along the centre line is at most
d / (1 - kappa ey) <= d / 0.195 = 27 m for the AV-21 (track preparation
keeps the Frenet Jacobian 1 - kappa ey at least 0.195 across the road),
plus the metre each car moved since its progress was measured, so the 50 m
default never drops a real contact, and a crossover's branches are at least
200 m apart. The fractional lap s / L - floor(s / L) of each car is
compared, so the test needs no modulo per pair.

Narrow phase (separating-axis test). For a slot with centre offset
d = p_b - p_a, face axis k of a (unit u_a or v_a) and half extents
(h_a, w_a), (h_b, w_b), the overlap along k is

    ov_k = h_a(k) + h_b |u_b . k| + w_b |v_b . k| - |d . k|.

The rectangles intersect iff all four face overlaps (two of a, two of b) are
positive; the SAT depth is their minimum. The contact normal is the face axis
that was penetrated last: the one with the smallest ov_k / max(c_k, v_floor),
where c_k = -sign(d . k) (v_b - v_a) . k is the closing speed of the centres
along k. At rest this is the minimum-overlap axis; when moving fast it is the
face that was actually struck (a 90 m/s head-on that also overlaps 0.3 m
sideways is pushed apart lengthwise, not sideways). The normal n points from
a to b. The contact point is on the reference face: the incident body's
vertices weighted by their penetration max(h - x_n, 0), their tangent
coordinate clipped to the reference face, at half the depth.

Velocity solve (sequential-impulse form, Jacobi over all contacts at once).
With lever arms r_a = P - p_a, r_b = P - p_b and the 2-D cross r x n:

    K_n = s_a/m_a + s_b/m_b + s_a (r_a x n)^2 / I_a + s_b (r_b x n)^2 / I_b
    dJ_n = (e max(-v_n0, 0) - v_n) / K_n,  J_n <- max(J_n + dJ_n, 0)
    dJ_t = -v_t / K_t,                     J_t <- clip(J_t + dJ_t, +-mu J_n)

where v_n, v_t are the relative velocity of b's and a's material points at P
along n and t = (-n_y, n_x), v_n0 the value before the solve, e the
restitution and mu the Coulomb friction. s_a is the number of contacts of car
a (mass splitting, Tonge et al. 2012): with one contact it is the exact
two-body solve, with several the Jacobi sweep never over-shoots, so it never
adds energy. Impulses act with equal and opposite sign at the same point, so
linear and angular momentum are conserved exactly by the velocity update.

Position correction (translation only, no velocity change). Per contact a
pseudo-impulse lambda >= 0 removes the overlap along the chosen normal,
split by inverse mass:

    dlambda = (beta (ov + sep) - (dp_b - dp_a) . n) / (1/m_a + 1/m_b),
    dp_b += dlambda n / m_b,  dp_a -= dlambda n / m_a,

a few Gauss-Seidel sweeps over the contacts of a race. A translation along n
lowers the overlap along n by exactly its projection, and the SAT depth is at
most that overlap, so a pair whose corrected overlap is <= 0 really is
separated. An isolated pair is separated in the first sweep; a four-car
pile-up in about five. The centre of mass of every pair stays where it was.

No tunnelling: at 100 Hz a 90 m/s closing speed moves 0.9 m per step, less
than half a body dimension, and every step ends separated, so a discrete test
each step always sees the overlap from the right side.

Batching. XLA:CPU vectorises along the minor axis; under a plain vmap that is
the car or pair axis (11 or 55 long) and the code runs 10-30x below what the
hardware allows. So ``resolve_collisions`` carries a custom vmap rule: a
vmapped call runs one batched kernel with the pair arrays race-minor, packs
the contact slots of all races into ``batch_slots_per_race * num_races``
shared slots (a step with more contacts than fit runs them again, page by page),
skips the solver on a step without any contact and runs only as many
Gauss-Seidel passes as the busiest race needs. Results equal those of the
per-race call up to float rounding. Reverse-mode gradients go through the
per-race computation; forward mode (jvp) is not supported.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxrace.config import integer, number


@dataclasses.dataclass(frozen=True)
class CollisionConfig:
    """Static collision settings (hashable; pass as a static argument).

    Attributes:
        enabled: when False, ``resolve_collisions`` is the identity.
        restitution: normal coefficient of restitution e in [0, 1].
        friction: Coulomb friction coefficient mu >= 0 between bodies.
        iterations: Jacobi sweeps of the velocity (impulse) solve, >= 1.
        position_iterations: Gauss-Seidel sweeps of the position correction, >= 1.
        correction_fraction: share beta of the overlap removed per step, (0, 1];
            1 leaves no overlap.
        separation_m: gap in metres the position correction leaves between
            bodies; a small positive value keeps float32 rounding at km-scale
            coordinates from leaving them touching (a negative value acts as
            a Box2D-style slop, leaving that much overlap).
        axis_speed_floor_mps: speed floor v_floor (m/s) in the choice of the
            contact axis, ov / max(closing speed, v_floor); below it the axis
            of least overlap wins.
        max_contacts: K, overlapping pairs resolved per race and step; the
            narrow phase and solver run on K slots, not on all C (C - 1) / 2
            pairs. Further pairs, in pair order, wait for the next step.
        batch_slots_per_race: contact slots per race shared by a vmapped
            batch (e.g. 0.25 gives 1024 slots for 4096 races). A step with
            more contacts than that runs the slots again on the races that
            did not fit (as many pages as it needs): same result, slower.
        max_progress_gap_m: m; when the cars' progress is given, pairs whose
            progress differs by more than this modulo the lap never collide
            (cars on the two levels of a crossover; module docstring).
    """

    enabled: bool = True
    restitution: float = 0.2
    friction: float = 0.5
    iterations: int = 3
    position_iterations: int = 5
    correction_fraction: float = 1.0
    separation_m: float = 1e-3
    axis_speed_floor_mps: float = 1.0
    max_contacts: int = 4
    batch_slots_per_race: float = 0.25
    max_progress_gap_m: float = 50.0

    def __post_init__(self):
        number("restitution", self.restitution, 0.0, 1.0)
        number("friction", self.friction, 0.0)
        for name in ("iterations", "position_iterations", "max_contacts"):
            integer(name, getattr(self, name), what="an integer >= 1")
        number("correction_fraction", self.correction_fraction, 0.0, 1.0, low_open=True)
        number("separation_m", self.separation_m, -0.1, 0.1, what="within +-0.1 m")
        number("axis_speed_floor_mps", self.axis_speed_floor_mps, 0.0, low_open=True)
        number("batch_slots_per_race", self.batch_slots_per_race, 0.0, low_open=True)
        number("max_progress_gap_m", self.max_progress_gap_m, 0.0, low_open=True)


@struct.dataclass
class ContactRecord:
    """Per-car summary of this step's car-car contacts (leading car axis C).

    Attributes:
        partner: (C,) int32, index of the car with which this car exchanged
            the largest impulse (the deepest contact if all impulses are
            zero), -1 if not in contact.
        rel_speed: (C,) float32, m/s, closing speed along the contact normal at
            the contact point with ``partner`` before resolution (>= 0).
        impulse: (C,) float32, N s, magnitude of the impulse (normal and
            friction) exchanged with ``partner``.
        in_contact: (C,) bool, the body overlapped another active car (and
            the contact was resolved this step).
    """

    partner: jax.Array
    rel_speed: jax.Array
    impulse: jax.Array
    in_contact: jax.Array

    @classmethod
    def empty(cls, num_cars: int, dtype=jnp.float32) -> "ContactRecord":
        """A record with no contacts for ``num_cars`` cars."""
        return cls(
            partner=jnp.full((num_cars,), -1, jnp.int32),
            rel_speed=jnp.zeros((num_cars,), dtype),
            impulse=jnp.zeros((num_cars,), dtype),
            in_contact=jnp.zeros((num_cars,), bool),
        )


# ---------------------------------------------------------------------------
# Geometry


def _sign(x):
    # +1 at exactly 0 (coincident centres) so a normal is never the zero vector.
    return jnp.where(x >= 0, 1.0, -1.0).astype(x.dtype)


def _face_contact(dx, dy, ca, sa, len_a, wid_a, cb, sb, len_b, wid_b, dvx=None, dvy=None,
                  speed_floor=1.0):
    """Overlap of rectangle b against the two face axes of rectangle a.

    All arguments broadcast together. ``dx, dy``: p_b - p_a; ``ca, sa`` and
    ``cb, sb``: cos / sin of the yaws; ``dvx, dvy``: v_b - v_a (None: choose
    the axis by overlap alone).

    Returns:
        ov_min: min overlap over a's two axes (geometry only), m.
        ov: overlap along the chosen axis of a, m.
        score: the axis-choice key (ov / closing speed, or ov), smaller wins.
        nx, ny: unit normal (world), from a towards b.
        rx, ry: contact point minus p_a (world), m.
    """
    ha, wa = 0.5 * len_a, 0.5 * wid_a
    hb, wb = 0.5 * len_b, 0.5 * wid_b
    du = dx * ca + dy * sa  # offset in a's frame
    dv = -dx * sa + dy * ca
    cr = ca * cb + sa * sb  # cos(yaw_b - yaw_a)
    sr = ca * sb - sa * cb  # sin(yaw_b - yaw_a)
    acr, asr = jnp.abs(cr), jnp.abs(sr)
    ov_u = ha + hb * acr + wb * asr - jnp.abs(du)
    ov_v = wa + hb * asr + wb * acr - jnp.abs(dv)
    sig_u, sig_v = _sign(du), _sign(dv)
    if dvx is None:
        score_u, score_v = ov_u, ov_v
    else:
        close_u = -sig_u * (dvx * ca + dvy * sa)
        close_v = -sig_v * (-dvx * sa + dvy * ca)
        score_u = ov_u / jnp.maximum(close_u, speed_floor)
        score_v = ov_v / jnp.maximum(close_v, speed_floor)
    use_u = score_u <= score_v
    ov = jnp.where(use_u, ov_u, ov_v)
    score = jnp.where(use_u, score_u, score_v)
    sig = jnp.where(use_u, sig_u, sig_v)
    h_face = jnp.where(use_u, ha, wa)  # reference face offset along the normal
    e_face = jnp.where(use_u, wa, ha)  # reference face half extent along the tangent

    # Incident vertices of b in a's frame: centre +- half-length +- half-width vectors.
    lx, ly = hb * cr, hb * sr
    wx, wy = -wb * sr, wb * cr
    pen_sum = jnp.zeros_like(ov)
    tan_sum = jnp.zeros_like(ov)
    for sl, sw in ((1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0)):
        vx = du + sl * lx + sw * wx
        vy = dv + sl * ly + sw * wy
        vn = sig * jnp.where(use_u, vx, vy)
        vt = jnp.where(use_u, vy, vx)
        w = jnp.maximum(h_face - vn, 0.0)
        pen_sum = pen_sum + w
        tan_sum = tan_sum + w * jnp.clip(vt, -e_face, e_face)
    # Double where: without contact no vertex penetrates and pen_sum is 0; the
    # guarded denominator keeps 0/0 (and its NaN gradient) out of both branches.
    has_pen = pen_sum > 0
    t_c = jnp.where(has_pen, tan_sum / jnp.where(has_pen, pen_sum, 1.0), 0.0)
    n_c = h_face - 0.5 * ov

    # Back to world: normal axis of a (signed) and its tangent axis.
    ax_x = jnp.where(use_u, ca, -sa)
    ax_y = jnp.where(use_u, sa, ca)
    tg_x = jnp.where(use_u, -sa, ca)
    tg_y = jnp.where(use_u, ca, sa)
    nx, ny = sig * ax_x, sig * ax_y
    rx = n_c * nx + t_c * tg_x
    ry = n_c * ny + t_c * tg_y
    return jnp.minimum(ov_u, ov_v), ov, score, nx, ny, rx, ry


def rectangle_overlap(pos_a, yaw_a, len_a, wid_a, pos_b, yaw_b, len_b, wid_b):
    """Separating-axis overlap of two oriented rectangles centred on pos.

    Args:
        pos_a, pos_b: (..., 2) centres, m. yaw_a, yaw_b: (...,) rad.
        len_a, wid_a, len_b, wid_b: (...,) full length / width, m.
        All leading shapes broadcast.

    Returns:
        depth: (...,) penetration depth, m (minimum overlap over the four
            face axes); > 0 when the rectangles intersect, <= 0 when
            separated (then -depth is a lower bound on their distance).
        normal: (..., 2) unit normal of that axis, pointing from a to b.
    """
    pos_a = jnp.asarray(pos_a)
    pos_b = jnp.asarray(pos_b)
    dx = pos_b[..., 0] - pos_a[..., 0]
    dy = pos_b[..., 1] - pos_a[..., 1]
    ca, sa = sincos(yaw_a)
    cb, sb = sincos(yaw_b)
    _, ov_ab, _, nx_ab, ny_ab, _, _ = _face_contact(dx, dy, ca, sa, len_a, wid_a, cb, sb, len_b, wid_b)
    _, ov_ba, _, nx_ba, ny_ba, _, _ = _face_contact(-dx, -dy, cb, sb, len_b, wid_b, ca, sa, len_a, wid_a)
    use_a = ov_ab <= ov_ba
    depth = jnp.minimum(ov_ab, ov_ba)
    normal = jnp.stack(
        [jnp.where(use_a, nx_ab, -nx_ba), jnp.where(use_a, ny_ab, -ny_ba)], axis=-1
    )
    return depth, normal


# Cody-Waite split of pi/2: the first two parts have short mantissas, so
# k * part is exact in float32 for |k| < 2^11 (|angle| < 3000 rad).
_PIO2_1 = 1.5703125
_PIO2_2 = 4.837512969970703125e-4
_PIO2_3 = 7.549789948768648e-8


def sincos(angle):
    """(cos, sin) of ``angle`` (rad), float32 error about 1e-7.

    XLA:CPU's sin and cos take about 20 ns per element (a scalar path);
    this quadrant reduction plus two short polynomials vectorises and is
    5-20x faster. float64 input uses jnp.cos / jnp.sin.
    """
    angle = jnp.asarray(angle)
    if angle.dtype == jnp.float64:
        return jnp.cos(angle), jnp.sin(angle)
    k = jnp.round(angle * (2.0 / math.pi))
    r = ((angle - k * _PIO2_1) - k * _PIO2_2) - k * _PIO2_3  # in [-pi/4, pi/4]
    r2 = r * r
    sin_r = r + r * r2 * (-1.0 / 6 + r2 * (1.0 / 120 + r2 * (-1.0 / 5040 + r2 * (1.0 / 362880))))
    cos_r = 1.0 + r2 * (-0.5 + r2 * (1.0 / 24 + r2 * (
        -1.0 / 720 + r2 * (1.0 / 40320 + r2 * (-1.0 / 3628800)))))
    q = k.astype(jnp.int32) & 3
    sin = jnp.where(q == 0, sin_r, jnp.where(q == 1, cos_r, jnp.where(q == 2, -sin_r, -cos_r)))
    cos = jnp.where(q == 0, cos_r, jnp.where(q == 1, -sin_r, jnp.where(q == 2, -cos_r, sin_r)))
    return cos, sin


def _cross(ax, ay, bx, by):
    return ax * by - ay * bx


# ---------------------------------------------------------------------------
# Batching: batch kernels behind a per-race API


def batched_over_races(core):
    """Turns a kernel over a batch of races into a per-race function.

    ``core(*arrays, batched=False)`` takes arrays with a leading race axis R
    and returns a pytree of arrays with a leading race axis; ``batched`` is
    True in the vmapped (forward-only) call, where the kernel may use
    data-dependent control flow. The result ``f(*arrays)``
    takes one race (no race axis); under ``jax.vmap`` it calls ``core`` once
    on the whole batch instead of letting vmap batch every op of a one-race
    program, so the kernel can lay its pair arrays out race-minor, where
    XLA:CPU vectorises (a plain vmap puts the 11-car or 55-pair axis minor
    and runs 10-30x slower). Reverse-mode gradients differentiate the
    one-race computation (under vmap, a plain vmap of it); forward mode is
    not available (a ``custom_vjp``).
    """

    def single(*args):
        out = core(*[jnp.asarray(x)[None] for x in args])
        return jax.tree.map(lambda y: y[0], out)

    batched = jax.custom_batching.custom_vmap(single)

    @batched.def_vmap
    def _rule(axis_size, in_batched, *args):
        args = [
            x if b else jnp.broadcast_to(x, (axis_size,) + jnp.shape(x))
            for x, b in zip(args, in_batched)
        ]
        out = core(*args, batched=True)
        return out, jax.tree.map(lambda _: True, out)

    f = jax.custom_vjp(batched)

    def fwd(*args):
        return batched(*args), args

    def bwd(args, cotangent):
        diff = [jnp.issubdtype(jnp.result_type(x), jnp.inexact) for x in args]

        def of_inexact(*xs):
            it = iter(xs)
            return single(*[next(it) if d else x for x, d in zip(args, diff)])

        _, pull = jax.vjp(of_inexact, *[x for x, d in zip(args, diff) if d])
        grads = iter(pull(cotangent))
        return tuple(next(grads) if d else None for d in diff)

    f.defvjp(fwd, bwd)
    return f


# ---------------------------------------------------------------------------
# The collision kernel (leading race axis; pair arrays race-minor)


@functools.lru_cache(maxsize=None)
def _pair_tables(num_cars: int):
    """Pair tables.

    Pairs (a, b), a < b, in row-major order as index lists ia, ib (P,), and
    the prefix-count matrix of the broad phase's cyclic order, ``tri_cyc``
    (P, K C): ``tri_cyc @ candidate`` gives the inclusive candidate counts
    in pair order. The broad phase tests row k C + i (shift k = 1..C // 2)
    on cars i and (i + k) mod C, each unordered pair once (``keep`` (K C, 1)
    masks the repeated rows of shift C / 2 for even C), reading both as
    contiguous rows of the cars laid out race-minor and stacked on
    themselves by the one-hot [I; I] (2C, C).
    """
    ia, ib = np.triu_indices(num_cars, 1)
    num_pairs = len(ia)
    pair_of = {(int(i), int(j)): p for p, (i, j) in enumerate(zip(ia, ib))}
    num_shifts = num_cars // 2
    perm = np.zeros((num_pairs, num_shifts * num_cars), np.float32)
    keep = np.zeros((num_shifts * num_cars, 1), bool)
    for k in range(1, num_shifts + 1):
        for i in range(num_cars):
            if 2 * k == num_cars and i >= k:
                continue  # the same pair as row (k, i - k)
            j = (i + k) % num_cars
            row = (k - 1) * num_cars + i
            perm[pair_of[(min(i, j), max(i, j))], row] = 1.0
            keep[row] = True
    tri = np.tril(np.ones((num_pairs, num_pairs), np.float32))
    eye = np.eye(num_cars, dtype=np.float32)
    return ia.astype(np.int32), ib.astype(np.int32), tri @ perm, keep, np.concatenate([eye, eye])


def _broad_phase(px, py, c, s, h, w, active, twice_eye, keep, group=None, lap_frac=None, lap=None, gap=None):
    """Conservative SAT of all pairs with the batch's largest body: (K C, R) bool.

    px, py, c, s, active: (R, C); h, w: largest half length / width
    (scalars); rows in the cyclic order of :func:`_pair_tables`. ``group``
    (R, C) or None: pairs of different groups are never candidates.
    ``lap_frac`` (R, C) or None: each car's fractional lap s / L - floor(s / L)
    in [0, 1), with ``lap`` (R,) the lap length L, m: pairs more than ``gap``
    m apart in progress (the shorter way round) are never candidates.

    The overlap of b along a's long axis is h_a + h_b |cos| + w_b |sin| <=
    h (1 + |cos|) + w |sin| for the largest half extents h, w, and likewise
    for the other three face axes, so no overlapping pair is ever missed.
    The test is symmetric in a and b.
    """
    num_races, num_cars = px.shape
    dtype = px.dtype
    # Inactive cars are parked far apart, far away: they pass no test and
    # need no mask of their own.
    parked = 1.0e6 + 1.0e3 * jnp.arange(num_cars, dtype=dtype)[None, :]
    px = jnp.where(active, px, parked)
    py = jnp.where(active, py, 1.0e6)
    # The cars race-minor and stacked on themselves, (2C, 4R), by one exact
    # one-hot matmul [I; I] @ X^T, X the four fields stacked along the race
    # axis (one term is 1, the rest 0; the inputs are finite): the
    # partner of row i at shift k is row i + k, a contiguous slice, so the
    # pair loop reads no gather (XLA:CPU fuses a gather into the pair loop
    # and runs it 1.5-2x slower) and no pair array is written to memory.
    extra = [] if group is None else [group.astype(dtype)]
    if lap_frac is not None:
        extra.append(lap_frac)
        gap_frac = gap / lap  # (R,): the gap as a fraction of the lap
    fields = [px, py, c, s] + extra
    twice = jnp.einsum("kc,rc->kr", jnp.asarray(twice_eye, dtype), jnp.concatenate(fields, axis=0))
    field = lambda f, k: twice[k:k + num_cars, f * num_races:(f + 1) * num_races]  # noqa: E731
    blocks = []
    for k in range(1, num_cars // 2 + 1):
        dx, dy = field(0, k) - field(0, 0), field(1, k) - field(1, 0)
        ca, sa, cb, sb = field(2, 0), field(3, 0), field(2, k), field(3, k)
        acr = jnp.abs(ca * cb + sa * sb)
        asr = jnp.abs(ca * sb - sa * cb)
        r_long = h * (1.0 + acr) + w * asr
        r_lat = w * (1.0 + acr) + h * asr
        hit = ((jnp.abs(dx * ca + dy * sa) < r_long)
               & (jnp.abs(dy * ca - dx * sa) < r_lat)
               & (jnp.abs(dx * cb + dy * sb) < r_long)
               & (jnp.abs(dy * cb - dx * sb) < r_lat))
        if group is not None:
            hit = hit & (field(4, k) == field(4, 0))
        if lap_frac is not None:
            f = 4 if group is None else 5
            apart = jnp.abs(field(f, k) - field(f, 0))
            hit = hit & (jnp.minimum(apart, 1.0 - apart) <= gap_frac)
        blocks.append(hit)
    return jnp.concatenate(blocks, axis=0) & jnp.asarray(keep)


def _kth_pair(cum, k):
    """Index of the (k+1)-th candidate given inclusive counts ``cum`` (P, ...):
    #{p : cum_p <= k}, which is the position of the first p with cum_p = k + 1."""
    return jnp.sum((cum <= k).astype(jnp.int32), axis=0)


def _collide(config: CollisionConfig, pos, yaw, vel, omega, mass, iz, length, width, active, group=None,
             progress=None, lap=None, batched=False):
    """Collision kernel for R races: per-car arrays (R, C), pos and vel (R, C, 2).

    ``progress`` (R, C) and ``lap`` (R,), m, or None: the cars' progress and
    the lap length, for the broad phase's progress filter.

    ``batched``: the vmapped (forward-only) call. It runs the solver on
    shared slots, page by page (:func:`_paged`; none on a step without
    contacts), with only as many Gauss-Seidel passes as the page's busiest
    race needs (data-dependent loops, which reverse mode cannot
    differentiate; gradients use the one-race call, K slots per race and
    fixed loops).
    """
    num_races, num_cars = yaw.shape
    dtype = pos.dtype
    active = active.astype(bool)
    ia, ib, tri, keep, twice_eye = _pair_tables(num_cars)
    num_pairs = len(ia)
    k_max = min(config.max_contacts, num_pairs)
    # Inactive slots may hold anything, NaN included: zero them so that no
    # 0 * NaN from the one-hot matmuls or an empty slot reaches a real car.
    finite = lambda x: jnp.where(active, x, 0.0)
    px, py = finite(pos[..., 0]), finite(pos[..., 1])
    c, s = sincos(finite(yaw))

    # Broad phase race-minor: pair arrays (P, R). The body bound is the
    # largest in the whole batch (a per-race max is fused into the pair loop
    # and recomputed per pair by XLA:CPU); with equal cars it is the same.
    length, width = finite(length), finite(width)
    h = 0.5 * jnp.max(length)
    w = 0.5 * jnp.max(width)
    lap_frac = None
    if progress is not None:
        turns = finite(progress) / lap[:, None]
        lap_frac = turns - jnp.floor(turns)
    candidate = _broad_phase(px, py, c, s, h, w, active, twice_eye, keep, group, lap_frac, lap,
                             config.max_progress_gap_m)
    cand_f = candidate.astype(dtype)  # (K C, R), cyclic order
    tri = jnp.asarray(tri, dtype)  # cyclic order -> inclusive counts in pair order
    count = jnp.minimum(jnp.sum(cand_f, axis=0), k_max).astype(jnp.int32)  # (R,) slots per race

    # Flat per-car arrays, race-major: index race * C + car.
    flat = lambda x: x.reshape(-1)
    # Double where: padded (inactive) cars may carry mass 0; 1/0 in the unused
    # branch would still give a NaN gradient.
    inv_m = jnp.where(active, 1.0 / jnp.where(active, mass, 1.0), 0.0)
    inv_i = jnp.where(active, 1.0 / jnp.where(active, iz, 1.0), 0.0)
    cars = dict(
        px=flat(px), py=flat(py), c=flat(c), s=flat(s), length=flat(length),
        width=flat(width), inv_m=flat(inv_m), inv_i=flat(inv_i), active=flat(active),
        vx=flat(finite(vel[..., 0])), vy=flat(finite(vel[..., 1])), omega=flat(finite(omega)),
    )
    solve = functools.partial(_solve_slots, config, num_cars, num_races, k_max, cars, ia, ib)

    def per_race_slots():
        # Slot m = k * R + race holds the race's (k+1)-th candidate.
        cum = tri @ cand_f  # (P, R) inclusive counts
        k = jnp.arange(k_max)[:, None]
        pair = jnp.stack([_kth_pair(cum, kk) for kk in range(k_max)])  # (K, R)
        race = jnp.broadcast_to(jnp.arange(num_races), (k_max, num_races))
        rank = jnp.broadcast_to(k, (k_max, num_races))
        return solve(None, flat(race), flat(pair), flat(rank), flat(k < count[None, :]))

    if not batched:
        out = per_race_slots()
    else:
        num_shared = min(k_max * num_races, max(k_max, math.ceil(config.batch_slots_per_race * num_races)))
        out = _paged(solve, tri, cand_f, count, cars, num_cars, num_shared)

    shift_x, shift_y, vx, vy, om, partner, rel_speed, impulse, in_contact = out
    unflat = lambda x: x.reshape(num_races, num_cars)
    # Inactive cars keep their inputs exactly.
    keep = lambda new, old: jnp.where(active, new, old)
    new_pos = pos + jnp.stack([unflat(shift_x), unflat(shift_y)], axis=-1)
    new_pos = jnp.where(active[..., None], new_pos, pos)
    new_vel = jnp.where(active[..., None], jnp.stack([unflat(vx), unflat(vy)], axis=-1), vel)
    record = ContactRecord(
        partner=unflat(partner),
        rel_speed=unflat(rel_speed),
        impulse=unflat(impulse),
        in_contact=unflat(in_contact),
    )
    return new_pos, new_vel, keep(unflat(om), omega), record


def _paged(solve, tri, cand_f, count, cars, num_cars, num_shared):
    """The batched solve: every race's contacts on S = ``num_shared`` shared slots, page by page.

    A page is the longest run of races from ``start`` whose contacts fit in
    the S slots (slot m holds the j-th candidate of the race whose range of
    slot numbers [end_r - count_r, end_r) contains m); a race never needs
    more than K <= S. Races do not interact and keep the order of their own
    contacts on any page, so a page's results for its races are those of one
    solve over the whole batch. Steps without contacts run no page; a step
    with more contacts than S (a pile-up in many races at once) runs as many
    pages as it needs. One solver in the program, not one per slot layout
    (a second layout of K slots per race for such steps had the compiled
    race step hold two copies of the solver, its largest part).
    """
    num_races = count.shape[0]
    races = jnp.arange(num_races)
    m = jnp.arange(num_shared)
    flat_size = num_races * num_cars
    zero = jnp.zeros(flat_size, cars["vx"].dtype)
    none = jnp.full(flat_size, -1, jnp.int32)

    def remaining(start):
        return jnp.where(races >= start, count, 0)

    def page(carry):
        start, out = carry
        later = remaining(start)
        in_page = (races >= start) & (jnp.cumsum(later) <= num_shared)
        page_count = jnp.where(in_page, count, 0)
        end = jnp.cumsum(page_count)
        race = jnp.minimum(jnp.searchsorted(end, m, side="right"), num_races - 1)
        j = m - (end[race] - page_count[race])
        cum = tri @ cand_f[:, race]  # (P, S) inclusive counts of the slots' races
        new = solve(jnp.max(page_count), race, _kth_pair(cum, j[None, :]), j, m < end[-1])
        mine = jnp.repeat(in_page, num_cars)  # flat, race-major
        out = tuple(jnp.where(mine, a, b) for a, b in zip(new, out))
        return start + jnp.sum(in_page, dtype=start.dtype), out

    def more(carry):
        return jnp.sum(remaining(carry[0])) > 0

    no_contacts = (zero, zero, cars["vx"], cars["vy"], cars["omega"], none, zero, zero, none >= 0)
    return jax.lax.while_loop(more, page, (jnp.int32(0), no_contacts))[1]


def _solve_slots(config, num_cars, num_races, num_ranks, cars, ia, ib, ranks_used, race, pair,
                 rank, filled):
    """Narrow phase, impulses and projection on S slots.

    race, pair, rank (the slot's contact number within its race, < num_ranks)
    and filled: (S,). ``ranks_used``: None for a fixed pass count, or a traced
    bound on ``rank`` (forward-only, fewer passes).

    Returns the per-car (flat, R * C) position shifts, velocities, yaw rates
    and record fields.
    """
    num_flat = num_cars * num_races
    pair = jnp.minimum(pair, len(ia) - 1)
    a = jnp.asarray(ia)[pair]
    b = jnp.asarray(ib)[pair]
    fa = race * num_cars + a  # flat car indices
    fb = race * num_cars + b
    g = lambda name, f: cars[name][f]

    pax, pay, pbx, pby = g("px", fa), g("py", fa), g("px", fb), g("py", fb)
    ca, sa, cb, sb = g("c", fa), g("s", fa), g("c", fb), g("s", fb)
    la, wa, lb, wb = g("length", fa), g("width", fa), g("length", fb), g("width", fb)
    dx, dy = pbx - pax, pby - pay
    dvx, dvy = g("vx", fb) - g("vx", fa), g("vy", fb) - g("vy", fa)
    floor = config.axis_speed_floor_mps
    ovmin_a, ov_a, score_a, nx_a, ny_a, rx_a, ry_a = _face_contact(
        dx, dy, ca, sa, la, wa, cb, sb, lb, wb, dvx, dvy, floor)
    ovmin_b, ov_b, score_b, nx_b, ny_b, rx_b, ry_b = _face_contact(
        -dx, -dy, cb, sb, lb, wb, ca, sa, la, wa, -dvx, -dvy, floor)
    use_a = score_a <= score_b
    contact = filled & g("active", fa) & g("active", fb) & (jnp.minimum(ovmin_a, ovmin_b) > 0)
    nx = jnp.where(use_a, nx_a, -nx_b)  # from a towards b
    ny = jnp.where(use_a, ny_a, -ny_b)
    tx, ty = -ny, nx
    depth = jnp.where(contact, jnp.where(use_a, ov_a, ov_b), 0.0)
    rax = jnp.where(use_a, rx_a, dx + rx_b)  # contact point - p_a
    ray = jnp.where(use_a, ry_a, dy + ry_b)
    rbx, rby = rax - dx, ray - dy  # contact point - p_b

    contact_f = contact.astype(depth.dtype)
    count = jnp.zeros(num_flat, depth.dtype).at[fb].add(contact_f).at[fa].add(contact_f)
    split = jnp.maximum(count, 1.0)
    inv_m, inv_i = cars["inv_m"], cars["inv_i"]
    wm_a, wm_b = (split * inv_m)[fa], (split * inv_m)[fb]
    wi_a, wi_b = (split * inv_i)[fa], (split * inv_i)[fb]
    ran, rbn = _cross(rax, ray, nx, ny), _cross(rbx, rby, nx, ny)
    rat, rbt = _cross(rax, ray, tx, ty), _cross(rbx, rby, tx, ty)
    # Empty slots may hold zero inverse masses; K is then unused, but guard it
    # so 1/K cannot put an inf or NaN into the masked branch.
    k_n = jnp.where(contact, wm_a + wm_b + wi_a * ran**2 + wi_b * rbn**2, 1.0)
    k_t = jnp.where(contact, wm_a + wm_b + wi_a * rat**2 + wi_b * rbt**2, 1.0)

    vx, vy, om = cars["vx"], cars["vy"], cars["omega"]
    im_a, im_b, ii_a, ii_b = inv_m[fa], inv_m[fb], inv_i[fa], inv_i[fb]

    def rel_normal_tangent(vx, vy, om):
        # Velocity of b's material point at P minus a's: v + omega x r.
        rvx = (vx[fb] - om[fb] * rby) - (vx[fa] - om[fa] * ray)
        rvy = (vy[fb] + om[fb] * rbx) - (vy[fa] + om[fa] * rax)
        return rvx * nx + rvy * ny, rvx * tx + rvy * ty

    vn0, _ = rel_normal_tangent(vx, vy, om)
    closing = jnp.where(contact, jnp.maximum(-vn0, 0.0), 0.0)
    target_vn = config.restitution * closing
    mu = config.friction

    # The sweeps are loops, not unrolled: a small program compiles in a
    # fraction of the time and runs as fast (the state is a few arrays).
    def impulse_sweep(_, carry):
        jn, jt, vx, vy, om = carry
        vn, vt = rel_normal_tangent(vx, vy, om)
        jn_new = jnp.where(contact, jnp.maximum(jn + (target_vn - vn) / k_n, 0.0), 0.0)
        lim = mu * jn_new
        jt_new = jnp.where(contact, jnp.clip(jt - vt / k_t, -lim, lim), 0.0)
        djn, djt = jn_new - jn, jt_new - jt
        fx = djn * nx + djt * tx  # impulse on b; -(fx, fy) on a
        fy = djn * ny + djt * ty
        # Scatter into the per-car state in place: O(S) per sweep, not O(R C).
        vx = vx.at[fb].add(im_b * fx).at[fa].add(-im_a * fx)
        vy = vy.at[fb].add(im_b * fy).at[fa].add(-im_a * fy)
        om = om.at[fb].add(ii_b * _cross(rbx, rby, fx, fy)).at[fa].add(-ii_a * _cross(rax, ray, fx, fy))
        return jn_new, jt_new, vx, vy, om

    zero = jnp.zeros_like(depth)
    jn, jt, vx, vy, om = jax.lax.fori_loop(
        0, config.iterations, impulse_sweep, (zero, zero, vx, vy, om))

    # Position projection along the contact normal, split by inverse mass,
    # Gauss-Seidel over the contacts of a race (pass k updates every race's
    # k-th contact): Jacobi can oscillate forever when a car is pushed from
    # both ends (a pile-up), Gauss-Seidel converges for any layout.
    k_p = jnp.where(contact, im_a + im_b, 1.0)
    target = jnp.where(contact, config.correction_fraction * (depth + config.separation_m), 0.0)

    def position_pass(i, carry):
        lam, shift_x, shift_y = carry
        this = contact & (rank == i % num_ranks)  # i < num_ranks in the dynamic loop
        moved = (shift_x[fb] - shift_x[fa]) * nx + (shift_y[fb] - shift_y[fa]) * ny
        lam_new = jnp.where(this, jnp.maximum(lam + (target - moved) / k_p, 0.0), lam)
        dlam = lam_new - lam
        shift_x = shift_x.at[fb].add(im_b * dlam * nx).at[fa].add(-im_a * dlam * nx)
        shift_y = shift_y.at[fb].add(im_b * dlam * ny).at[fa].add(-im_a * dlam * ny)
        return lam_new, shift_x, shift_y

    no_shift = jnp.zeros(num_flat, depth.dtype)
    if ranks_used is None:
        _, shift_x, shift_y = jax.lax.fori_loop(
            0, config.position_iterations * num_ranks, position_pass, (zero, no_shift, no_shift))
    else:
        ranks = jnp.maximum(ranks_used, 1)

        def dyn_pass(i, carry):
            return position_pass(i % ranks, carry)

        _, shift_x, shift_y = jax.lax.fori_loop(
            0, config.position_iterations * ranks, dyn_pass, (zero, no_shift, no_shift))

    # Per-car record: the contact with the largest impulse among the car's.
    j2 = jn**2 + jt**2
    # Double where: the gradient of sqrt at 0 is inf, and 0 * inf = NaN.
    j_mag = jnp.where(j2 > 0, jnp.sqrt(jnp.where(j2 > 0, j2, 1.0)), 0.0)
    # Impulses rank first; depth (m, far below any real impulse in N s)
    # breaks ties among contacts that exchanged none.
    score = jnp.where(contact, j_mag + 1e-3 * depth, -1.0)
    best = jnp.full(num_flat, -1.0, score.dtype).at[fa].max(score).at[fb].max(score)
    # Write each slot to the cars for which it is the best; others go to a
    # dropped index. Exact float ties (practically never) keep one of them.
    drop = num_flat
    win_a = jnp.where(contact & (score == best[fa]), fa, drop)
    win_b = jnp.where(contact & (score == best[fb]), fb, drop)

    def record(value_for_a, value_for_b, init):
        out = jnp.full(num_flat, init, value_for_a.dtype)
        return out.at[win_a].set(value_for_a, mode="drop").at[win_b].set(value_for_b, mode="drop")

    partner = record(b, a, -1).astype(jnp.int32)
    rel_speed = record(closing, closing, 0.0)
    impulse = record(j_mag, j_mag, 0.0)
    in_contact = partner >= 0
    return shift_x, shift_y, vx, vy, om, partner, rel_speed, impulse, in_contact


@functools.lru_cache(maxsize=None)
def _resolver(config: CollisionConfig, with_group: bool, with_progress: bool):
    def core(pos, yaw, vel, omega, mass, iz, length, width, active, *optional, batched=False):
        optional = list(optional)
        group = optional.pop(0) if with_group else None
        progress, lap = (optional[0], optional[1]) if with_progress else (None, None)
        return _collide(config, pos, yaw, vel, omega, mass, iz, length, width, active, group, progress, lap,
                        batched=batched)

    return batched_over_races(core)


def resolve_collisions(config: CollisionConfig, pos, yaw, vel, omega, mass, iz, length, width, active,
                       group=None, progress=None, lap_length=None):
    """Detects and resolves all car-car contacts of one race.

    Args:
        config: static ``CollisionConfig``.
        pos: (C, 2) CoG positions, m (world frame). yaw: (C,) rad.
        vel: (C, 2) CoG velocities, m/s (world frame). omega: (C,) yaw rate, rad/s.
        mass: (C,) kg. iz: (C,) yaw inertia, kg m^2.
        length, width: (C,) body rectangle, m, centred on the CoG.
        active: (C,) bool; inactive cars neither collide nor move.
        group: None, or (C,) int32: cars of different groups pass through
            each other (:attr:`jaxrace.race.state.RaceParams.group`).
        progress: None, or (C,) progress along the track, m (counts laps),
            with ``lap_length`` () m: cars more than
            ``config.max_progress_gap_m`` apart in progress modulo the lap pass
            through each other (the two levels of a crossover).

    Returns:
        (pos, vel, omega, ContactRecord) with the corrected positions and
        post-impact velocities; yaw is unchanged (the correction translates).
        At most ``config.max_contacts`` overlapping pairs are resolved per
        call (the first in pair order); any further ones wait a step.
        vmap it over races: the vmapped call runs one batched kernel.
    """
    num_cars = jnp.shape(pos)[0]
    if not config.enabled or num_cars < 2:
        return pos, vel, omega, ContactRecord.empty(num_cars, jnp.result_type(pos))
    if (progress is None) != (lap_length is None):
        raise ValueError("progress and lap_length go together")
    args = (pos, yaw, vel, omega, mass, iz, length, width, active) + (() if group is None else (group,))
    if progress is not None:
        dtype = jnp.result_type(pos)
        args += (jnp.asarray(progress, dtype), jnp.asarray(lap_length, dtype))
    return _resolver(config, group is not None, progress is not None)(*args)
