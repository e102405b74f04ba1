"""Demonstration datasets from batched expert races.

Every car of every race is a demonstrator seen from its own seat, so "hours"
are car-hours at 100 Hz: 60 h = 21.6 M samples.

One shard = one jitted chunk: ``races_per_shard`` races of ``episode_steps``
steps with ``max_cars`` slots, made from S = ``races_per_shard //
episodes_per_start`` starts. A start is a rolling start of a pack at a
random place on the track (gaps, offsets and speeds drawn; see
:func:`jaxrace.race.grid.random_pack`), simulated for ``episodes_per_start``
episodes and stored as that many races: the first is the start itself, each
later one begins where the one before ended, in the middle of the race
under way. The first seconds after a rolling start hold little passing
(the pack settles into line) where later ones hold the drafting, passing
and defending of full races, so recording the race under way is what gives
a dataset the racing of full races, at no extra simulation: every simulated
step is recorded. The price is the chunk's width: S starts instead of
``races_per_shard`` races run side by side, for ``episodes_per_start``
times as many steps. On a CPU the cost of a car-step hardly changes with
the number of worlds down to a few dozen; a GPU, which runs a step's worlds
in parallel, wants more starts per shard (``--races-per-shard``);
``benchmarks/generate.py`` measures the whole run. The field size is 1 (a solo lap)
with probability ``solo_fraction`` and otherwise uniform in 2..max_cars, per
start. The field sizes of a shard are a stratified sample of that mix (its
quantiles at (k + 1/2) / S, in an order drawn from the shard's key), so the
car count of every shard is known before it is simulated and the dataset
holds at least the requested car-hours (:meth:`GenerateConfig.plan`)
instead of missing them by the luck of the draw. Personalities are drawn
per car, and vehicle parameters and road friction are optionally
randomised; all travel with a start's cars into its later races.

Packing: a start of n cars needs n slots, not ``max_cars``, so the starts of
a shard are packed into worlds of ``max_cars`` slots (first-fit decreasing
by field size: about 5.7 cars fill 11 slots per start on average) and
simulated together; cars of different starts in one world do not interact
(:attr:`jaxrace.race.state.RaceParams.group`). The writer copies each race's
cars from their world slots (:func:`race_records`), so the files hold one
race per race index with its cars in slots 0..n-1 of ``max_cars`` (the later
slots are not stored and read back as the fills), and a contact's partner
as its slot in the race: the world slot less the race's first.

Per car and step the shard keeps the state the expert acted on (pose,
velocities, yaw rate, steering, Frenet s/ey/epsi, laps, the last contact
and wall flags), the expert's commands and tactic, and the forward
controller's commands on the same state at look-ahead 4, 10, 15 and 24 m,
tracking the lane the expert follows (the race line shifted by the expert's
current tactical offset), so that expert minus forward is a residual of
control, not of the choice of lane.

Determinism: shard k's races are a pure function of (seed, k) and the
configuration; nothing depends on wall-clock time or the order shards are
written in, so a resumed run, or one whose shards several processes make,
writes the same bytes. The number of devices per process changes float
rounding only (XLA compiles the blocks of worlds for their own shapes; the
same races, positions within a millimetre), as does the host's instruction
set. A shard is written under a temporary name and renamed when complete;
a rerun skips the shards that exist and verify.

Devices: the worlds of a chunk are split over all local devices
(:mod:`jaxrace.race.devices`: ``jax.shard_map`` over a 1-D mesh, each device
simulating its block of worlds; on a CPU JAX has one device unless told
otherwise, and the ``jaxrace`` command asks for one per core,
:mod:`jaxrace._runtime`); with ``jax.distributed`` each process takes
the shards k with k % process_count == process_index and process 0 writes
the manifest listing them all.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import hashlib
import math
import numbers
import pathlib
import time
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np

from jaxrace import paths, resources
from jaxrace.config import integer, number
from jaxrace.control.forward import (
    RCP_LOOKAHEADS_M,
    ForwardConfig,
    grip_budget_banked,
    make_forward_controller,
    raceline_reference,
)
from jaxrace.data import store
from jaxrace.data.format import CAR_FIELDS, FORMAT_VERSION, RAW_BYTES_PER_SAMPLE, SAMPLES_PER_CAR_HOUR
from jaxrace.drivers.expert import (
    expert_controller,
    expert_driver,
    lookup,
    race_minor,
    steer_at,
    track_table,
)
from jaxrace.race.collision import sincos
from jaxrace.vehicle.params import resistance_accel
from jaxrace.errors import JaxraceError
from jaxrace.progress import bar as progress_bar
from jaxrace.race.devices import AXIS as RACE_AXIS
from jaxrace.race.devices import over_devices, race_mesh
from jaxrace.race.grid import random_pack
from jaxrace.race.rollout import params_axes
from jaxrace.race.state import RaceConfig, RaceParams
from jaxrace.race.step import race_step
from jaxrace.race.tracks import race_track
from jaxrace.track.builtin import BUILTIN, PROCEDURAL_PREFIX
from jaxrace.track.track import Track
from jaxrace.vehicle.params import av21, broadcast, randomize


RETIRE_MARGIN = 0.005
SEED_MAX = 2**63 - 1  # jax.random.PRNGKey takes an int64 seed
# Bytes a sample takes on disk at least: zstd takes about a fifth off the raw
# records (jaxrace.data.format); half of them is a bound no shard goes below,
# so a request refused for its disk space could never have fit.
MIN_STORED_BYTES_PER_SAMPLE = RAW_BYTES_PER_SAMPLE / 2


def _real(x) -> bool:
    return isinstance(x, numbers.Real) and not isinstance(x, (bool, np.bool_)) and math.isfinite(x)


def _track_key(name: str) -> str:
    """What makes two ``--track`` values the same track: a file's resolved path, else the name."""
    return str(pathlib.Path(name).resolve()) if _track_file(name) is not None else name


@dataclasses.dataclass(frozen=True)
class GenerateConfig:
    """What ``jaxrace generate`` makes (all of it goes into the manifest).

    ``track`` is one track, or a tuple of several for a mixed dataset: the
    hours are split between them by ``track_shares`` (relative weights,
    normalised; None: equal shares) and every shard holds the races of one
    track (:meth:`parts`: one single-track configuration per track, each
    planned on its own). One track, as a string or a 1-tuple, makes the
    dataset it always made (the shares are then moot and left out of the
    manifest).
    """

    hours: float = 0.5
    track: str | tuple[str, ...] = "lvms"
    max_cars: int = 11
    solo_fraction: float = 0.15
    races_per_shard: int = 512
    episode_steps: int = 1000
    episodes_per_start: int = 16
    seed: int = 0
    randomize: float = 0.0
    mu_range: tuple[float, float] = (1.0, 1.0)
    speed_range: tuple[float, float] = (45.0, 80.0)
    track_shares: tuple[float, ...] | None = None

    @property
    def tracks(self) -> tuple[str, ...]:
        """The tracks, in the order given."""
        return (self.track,) if isinstance(self.track, str) else tuple(self.track)

    @property
    def is_mixed(self) -> bool:
        return len(self.tracks) > 1

    @property
    def shares(self) -> tuple[float, ...]:
        """Each track's share of the hours, summing to 1 (equal without ``track_shares``)."""
        if self.track_shares is None:
            return tuple(1.0 / len(self.tracks) for _ in self.tracks)
        total = math.fsum(self.track_shares)
        return tuple(float(w) / total for w in self.track_shares)

    def parts(self) -> list["GenerateConfig"]:
        """One single-track configuration per track, with that track's share of the hours
        (one track: this configuration with ``track`` its name)."""
        self.validate()
        if not self.is_mixed:
            return [dataclasses.replace(self, track=self.tracks[0], track_shares=None)]
        return [dataclasses.replace(self, track=name, track_shares=None, hours=self.hours * share)
                for name, share in zip(self.tracks, self.shares)]

    def _validate_tracks(self):
        tracks = self.tracks
        if not tracks or not all(isinstance(t, str) and t for t in tracks):
            raise JaxraceError(f"--track must name a track, got {self.track!r}")
        keys = [_track_key(t) for t in tracks]
        twice = [t for i, t in enumerate(tracks) if keys[i] in keys[:i]]
        if twice:
            raise JaxraceError(f"--track {twice[0]} is given twice ({', '.join(tracks)}): give each track once, "
                               "and --track-share to weigh one more")
        if self.track_shares is None:
            return
        shares = self.track_shares
        if not isinstance(shares, (tuple, list)) or len(shares) != len(tracks):
            count = len(shares) if isinstance(shares, (tuple, list)) else shares
            raise JaxraceError(f"--track-share given {count} times for {len(tracks)} track(s) ({', '.join(tracks)}): "
                               "give one per --track, in the same order, or none for equal shares")
        for w in shares:
            if not (_real(w) and w > 0):
                raise JaxraceError(f"--track-share must be positive and finite, got {w!r}")

    def validate(self):
        """Checks every setting on the host; messages name the ``jaxrace generate`` flags."""
        number("--hours", self.hours, 0, low_open=True, what="positive and finite")
        integer("--cars", self.max_cars, 1, 32, what="between 1 and 32")
        integer("--races-per-shard", self.races_per_shard, 1, what="an integer >= 1")
        integer("--episode-steps", self.episode_steps, 10, what="an integer >= 10")
        integer("--seed", self.seed, 0, SEED_MAX, what=f"an integer in 0..{SEED_MAX} (64 bits)")
        # vehicle.params.randomize's scale: U(1 - r, 1 + r) factors, positive for r < 1.
        number("--randomize", self.randomize, 0.0, 1.0, high_open=True)
        self._validate_tracks()
        integer("--episodes-per-start", self.episodes_per_start, 1, self.races_per_shard,
                what=f"between 1 and the races per shard ({self.races_per_shard})")
        number("solo fraction", self.solo_fraction, 0.0, 1.0)
        for name in ("mu_range", "speed_range"):
            lo_hi = getattr(self, name)
            if not (isinstance(lo_hi, (tuple, list)) and len(lo_hi) == 2 and all(_real(v) for v in lo_hi)
                    and 0 < lo_hi[0] <= lo_hi[1]):
                raise JaxraceError(f"GenerateConfig.{name} must be two finite numbers 0 < lo <= hi, got {lo_hi!r}")

    @property
    def expected_cars(self) -> float:
        """Mean active cars per race (solo with ``solo_fraction``, else uniform 2..max_cars)."""
        multi = (2 + self.max_cars) / 2 if self.max_cars > 1 else 1.0
        return self.solo_fraction * 1.0 + (1 - self.solo_fraction) * multi

    @property
    def starts_per_shard(self) -> int:
        """Starts simulated per shard: each is recorded as ``episodes_per_start`` races."""
        return self.races_per_shard // self.episodes_per_start

    @property
    def start_steps(self) -> int:
        """Steps simulated from each start: ``episodes_per_start`` episodes of ``episode_steps``."""
        return self.episodes_per_start * self.episode_steps

    def field_sizes(self, num_starts: int) -> np.ndarray:
        """Field sizes of a shard of ``num_starts`` starts, ascending: the mix's quantiles at (k + 1/2) / S."""
        u = (np.arange(num_starts) + 0.5) / num_starts
        if self.max_cars == 1:
            return np.ones(num_starts, np.int32)
        p = self.solo_fraction
        multi = 2 + np.floor((u - p) / max(1.0 - p, 1e-12) * (self.max_cars - 1))
        return np.where(u < p, 1, np.clip(multi, 2, self.max_cars)).astype(np.int32)

    def plan(self) -> tuple[int, int]:
        """(shards, races per shard): the fewest shards of at most ``races_per_shard`` races, then the
        fewest races per shard (a multiple of ``episodes_per_start``: whole starts), whose field sizes
        hold at least the requested car-hours plus :data:`RETIRE_MARGIN` (cars that retire before
        the episode ends stop being logged). A mixed configuration plans each of its :meth:`parts`."""
        self.validate()
        if self.is_mixed:
            raise JaxraceError(f"a configuration of {len(self.tracks)} tracks is planned per track: plan its parts()")
        target = self.hours * SAMPLES_PER_CAR_HOUR * (1.0 + RETIRE_MARGIN)
        cap, steps = self.starts_per_shard, self.start_steps
        shards = max(1, math.ceil(target / (cap * steps * self.expected_cars)))
        while True:
            start = max(1, math.floor(target / (shards * steps * self.expected_cars)) - self.max_cars)
            for r in range(min(start, cap), cap + 1):
                if shards * int(self.field_sizes(r).sum()) * steps >= target:
                    return shards, r * self.episodes_per_start
            shards += 1

    def num_shards(self) -> int:
        """Shards of the dataset (of all its tracks)."""
        if self.is_mixed:
            return sum(part.num_shards() for part in self.parts())
        return self.plan()[0]

    def sized(self) -> "GenerateConfig":
        """The same configuration with ``races_per_shard`` cut to what :meth:`plan` needs."""
        return dataclasses.replace(self, races_per_shard=self.plan()[1])


def pack_worlds(sizes, max_cars: int) -> list[list[int]]:
    """First-fit decreasing of races (``sizes`` cars each) into worlds of ``max_cars`` slots.

    Returns the race indices of every world, largest races first (ties by
    index), so the packing is a pure function of ``sizes``.
    """
    sizes = np.asarray(sizes)
    if sizes.size and (sizes.min() < 1 or sizes.max() > max_cars):
        raise JaxraceError(f"field sizes must be in 1..{max_cars}, got {sizes.min()}..{sizes.max()}")
    worlds, room = [], []
    for r in sorted(range(len(sizes)), key=lambda r: (-int(sizes[r]), r)):
        n = int(sizes[r])
        for w, left in enumerate(room):
            if left >= n:
                worlds[w].append(r)
                room[w] -= n
                break
        else:
            worlds.append([r])
            room.append(max_cars - n)
    return worlds


class Packing:
    """Where every car of a shard's races sits in the packed worlds.

    Attributes:
      src: (W, C) int, flat index race * C + car of the car in each world slot
        (an inactive car's slot for an empty world slot).
      group: (W, C) int32, the race's place in its world (-1: empty slot).
      world: (R, C) int, world of each race slot (-1: beyond the field).
      slot: (R, C) int, slot within that world.
    """

    def __init__(self, sizes, max_cars: int):
        sizes = np.asarray(sizes)
        c = max_cars
        worlds = pack_worlds(sizes, c)
        spare = np.flatnonzero(sizes < c)
        empty = int(spare[0]) * c + c - 1 if spare.size else 0  # an inactive car of some race
        self.src = np.full((len(worlds), c), empty, np.int64)
        self.group = np.full((len(worlds), c), -1, np.int32)
        self.world = np.full((len(sizes), c), -1, np.int64)
        self.slot = np.zeros((len(sizes), c), np.int64)
        for w, races in enumerate(worlds):
            j = 0
            for g, r in enumerate(races):
                n = int(sizes[r])
                self.src[w, j:j + n] = r * c + np.arange(n)
                self.group[w, j:j + n] = g
                self.world[r, :n] = w
                self.slot[r, :n] = j + np.arange(n)
                j += n

    @property
    def num_worlds(self) -> int:
        return self.src.shape[0]

    def pack(self, tree, num_races: int):
        """Gathers every (R, C, ...) leaf into (W, C, ...); other leaves are kept."""
        c = self.src.shape[1]

        def one(x):
            if np.ndim(x) < 2 or np.shape(x)[:2] != (num_races, c):
                return x
            # On the host: a device gather here would compile one program per leaf shape.
            return jnp.asarray(np.reshape(np.asarray(x), (num_races * c,) + np.shape(x)[2:])[self.src])

        return jax.tree_util.tree_map(one, tree)

    def unpack(self, x, car_axis: int = 1, fill=0):
        """A world array (world axis first, the car axis at ``car_axis``) -> the same layout per race.

        Race r's cars land in slots 0..n_r - 1; the slots beyond its field hold ``fill``.
        """
        x = np.moveaxis(np.asarray(x), car_axis, 1)  # (W, C, ...)
        out = x[np.maximum(self.world, 0), self.slot]  # (R, C, ...)
        mask = (self.world >= 0).reshape(self.world.shape + (1,) * (x.ndim - 2))
        out = np.where(mask, out, np.asarray(fill, x.dtype))
        return np.moveaxis(out, 1, car_axis)


# XLA:CPU compiles the generation programs at backend optimisation level 2
# (LLVM -O2) instead of its default 3: the chunk's LLVM code generation, the
# largest part of a cold start's compile, takes about half as long, and the
# compiled chunk runs as fast (its per-kernel profile, and whole chunks timed
# alternately at both levels in one process). Its records differ from level
# 3's in the last bits (other instruction choices round differently; level 1
# gives level 2's bits). The shard set-up program gives the same bits at
# either level and compiles a little faster. GPUs keep XLA's defaults
# (:func:`_compiler_options`). The reasoning, and the flags tried and not
# kept, are in docs/performance.md.
CPU_COMPILER_OPTIONS = {"xla_backend_optimization_level": 2}


def _compiler_options(devices=None) -> dict | None:
    """:data:`CPU_COMPILER_OPTIONS` where the programs run on CPU devices, else XLA's defaults."""
    platform = (list(devices)[0] if devices else jax.local_devices()[0]).platform
    return dict(CPU_COMPILER_OPTIONS) if platform == "cpu" else None


def _shard_races(config: GenerateConfig, track, key, arrays):
    """Params, initial states and field sizes of one shard's starts (pure in the key), packed into worlds.

    ``arrays``: :func:`_shard_arrays` of ``config``, built once per run (a new one compiles again).
    Returns (world params, world states, field sizes (S,), world driver keys, start params, Packing)
    for the shard's S = ``config.starts_per_shard`` starts.
    """
    r, c = config.starts_per_shard, config.max_cars
    n, veh, mu, states, k_drv = arrays(key, track)
    params = RaceParams(track=track, vehicle=veh, mu_scale=mu)
    packing = Packing(np.asarray(n), c)
    w = packing.num_worlds
    world_params = RaceParams(track=track, vehicle=packing.pack(veh, r), mu_scale=packing.pack(mu, r),
                              group=jnp.asarray(packing.group))
    world_states = packing.pack(states, r)
    world_states = world_states.replace(t=jnp.zeros((w,), world_states.t.dtype))
    return world_params, world_states, n, jr.split(k_drv, w), params, packing


def _shard_arrays(config: GenerateConfig):
    """``(key, track) -> (field sizes, vehicles, friction, initial states, driver key)`` of one shard's
    starts, jitted.

    One compiled call instead of the few hundred small ones that running it
    op by op dispatches and compiles (about half the first shard's set-up time).
    """
    r, c = config.starts_per_shard, config.max_cars
    sizes = config.field_sizes(r)

    @functools.partial(jax.jit, compiler_options=_compiler_options())
    def arrays(key, track):
        k_n, k_solo, k_veh, k_mu, k_start, k_drv = jr.split(key, 6)
        del k_solo  # (kept so the other keys of a shard stay what they were)
        n = jr.permutation(k_n, jnp.asarray(sizes))
        base = broadcast(av21(), c)
        if config.randomize > 0:
            veh = jax.vmap(lambda k: randomize(k, base, config.randomize))(jr.split(k_veh, r))
        else:
            veh = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (r,) + x.shape), base)
        mu = jr.uniform(k_mu, (r, 1), minval=config.mu_range[0], maxval=config.mu_range[1]) * jnp.ones((1, c))

        def one(k, v, m, nc):
            p = RaceParams(track=track, vehicle=v, mu_scale=m)
            return random_pack(k, p, nc, c, speed_min=config.speed_range[0], speed_max=config.speed_range[1])

        states = jax.vmap(one)(jr.split(k_start, r), veh, mu, n)
        return n, veh, mu, states, k_drv

    return arrays


def lane_forward_commands(track, vehicle=None, config: ForwardConfig = ForwardConfig(),
                          lookaheads=RCP_LOOKAHEADS_M):
    """The forward controller on a race's cars, tracking the race line shifted by an offset.

    Returns ``f(params, state, offset) -> (steer (C, len(lookaheads)), accel (C,))``:
    :func:`jaxrace.control.forward.forward_commands` of every car (to float32
    rounding), batched race-minor under vmap (:func:`jaxrace.drivers.expert.race_minor`)
    with one table row per track lookup, of only the columns it needs.
    """
    vehicle = av21() if vehicle is None else vehicle
    ref = raceline_reference(track)
    ctrl = make_forward_controller(vehicle, config)
    table = track_table(track, ref, ref.v, ref.ax)

    def commands(veh, cars, s, ey, epsi, offset):
        vx = cars.vx
        here = lookup(table, s, ("kappa", "slope", "kc", "ax", "bank"))
        v_ahead = lookup(table, s + vx * config.preview_s, ("v",))["v"]
        rl_ahead = lookup(table, jnp.stack([s + d for d in lookaheads]), ("rl",))["rl"]
        kappa_ref = here["kappa"]
        cos_e, sin_e = sincos(epsi)
        e_psi = epsi - here["slope"]
        cos_p, sin_p = sincos(e_psi)
        de_y = vx * sin_p + cars.vy * cos_p
        de_psi = cars.r - vx * kappa_ref
        kc = here["kc"]
        steer = [steer_at(ctrl, vx, cars.steer,
                          [ey + d * sin_e - 0.5 * kc * d * d - rl_ahead[k] - offset,
                           de_y, e_psi, de_psi], kappa_ref, kappa_ref)
                 for k, d in enumerate(lookaheads)]
        scale = config.speed_scale
        v_target = v_ahead * scale
        ax_ff = here["ax"] * scale * scale
        accel = ax_ff + config.speed_gain * (v_target - vx) + resistance_accel(veh, vx)
        cos_b, sin_b = sincos(here["bank"])
        brake, drive = grip_budget_banked(veh, vx, vx * cars.r, cos_b, sin_b)
        return jnp.stack(steer, axis=-1), jnp.clip(accel, -brake, drive)

    batched = race_minor(commands)
    return lambda params, state, offset: batched(params.vehicle, state.cars, state.s, state.ey, state.epsi,
                                                 offset)


# Record fields computed by the drivers, which run car-major and race-minor
# (:func:`jaxrace.drivers.expert.race_minor`): the chunk stacks them (T, C,
# W, ...) so that each step writes them as they are computed. Stacked (T, W, C) like
# the state fields, every step's write held a transpose that XLA:CPU fused
# with the forward controller's maths and ran as scalar code (a sizeable
# share of a chunk in a profile).
CAR_MAJOR_FIELDS = frozenset({"steer_cmd", "accel_cmd", "fwd_steer", "fwd_accel", "tactic"})


FLOAT16_FIELDS = tuple(k for k, f in CAR_FIELDS.items() if f.np_dtype == np.float16)


def _storage_dtypes(out, real):
    """One world's step records in the files' dtypes: float16 fields rounded as NumPy rounds them.

    ``real`` (C,): the slots that hold a car of some race. Returns (records,
    {float16 field: bool}: a real car's finite value overflowed float16).
    Cast here, in the chunk, the records leave the device in the files'
    layout of dtypes and the writer copies each race's slots straight from
    the packed worlds (:func:`race_records`).
    """
    out, overflow = dict(out), {}
    for k in FLOAT16_FIELDS:
        x16 = out[k].astype(jnp.float16)
        overflow[k] = jnp.any(jnp.isfinite(out[k]) & ~jnp.isfinite(x16) & real)
        out[k] = x16
    return out, overflow


def _first_slot(group):
    """(C,) the first world slot of each slot's race: a race's cars sit in consecutive slots
    (:class:`Packing`), so a world slot minus it is the car's slot in its own race."""
    return jnp.argmax(group[None, :] == group[:, None], axis=1)


def _car_major(x):
    """(W, C, ...) -> (C, W, ...): the layout in which the drivers compute a field."""
    return jnp.swapaxes(x, 0, 1)


def make_chunk_fn(config: GenerateConfig, track, race_config: RaceConfig = RaceConfig(), devices=None):
    """The jitted function that simulates one shard and returns its records.

    ``chunk(world params, world states, world keys) -> (records, personalities,
    overflow)``: records of the T = ``config.start_steps`` steps simulated
    from the starts, in the files' dtypes, (W, T, C, ...) per field; overflow
    {float16 field: (W,) bool}, where a car's finite value overflowed float16
    (:func:`_storage_dtypes`). With several ``devices`` (default: the local
    devices) the worlds are split between them, W a multiple of their count
    (:func:`_mesh_put`).
    """
    drv = expert_driver(track)
    forward = lane_forward_commands(track)

    def step(params: RaceParams, race, ds, key, i):
        controls, ds = drv.act(ds, params, race, jr.fold_in(key, i + 1))
        # The forward controller on the same state, tracking the lane the
        # expert follows (the race line shifted by its tactical offset).
        fwd = forward(params, race, ds.offset)
        cars = race.cars
        out = {
            "x": cars.x, "y": cars.y, "yaw": cars.yaw, "vx": cars.vx, "vy": cars.vy, "r": cars.r,
            "steer": cars.steer, "ax": cars.ax, "steer_cmd": controls.steer, "accel_cmd": controls.accel,
            "fwd_steer": fwd[0], "fwd_accel": fwd[1], "s": race.s, "ey": race.ey, "epsi": race.epsi,
            "laps": race.laps.astype(jnp.int16),
            "contact": jnp.where(race.contact.in_contact, race.contact.partner - _first_slot(params.group),
                                 -1).astype(jnp.int8),
            "contact_speed": race.contact.rel_speed, "wall": race.wall_contact.astype(jnp.uint8),
            "tactic": ds.tactic.astype(jnp.int8), "active": race.active.astype(jnp.uint8),
        }
        out, overflow = _storage_dtypes(out, params.group >= 0)
        new, _ = race_step(params, race, controls, race_config)
        return new, ds, out, overflow

    def chunk(params, states, keys):
        axes = params_axes(params)
        dstates = jax.vmap(lambda p, s, k: drv.init(jr.fold_in(k, 0), p, s), in_axes=(axes, 0, 0))(
            params, states, keys)
        batched_step = jax.vmap(step, in_axes=(axes, 0, 0, 0, None))

        def body(carry, i):
            races, ds, overflow = carry
            races, ds, out, over = batched_step(params, races, ds, keys, i)
            out = {k: _car_major(v) if k in CAR_MAJOR_FIELDS else v for k, v in out.items()}
            overflow = {k: overflow[k] | over[k] for k in overflow}
            return (races, ds, overflow), out

        no_overflow = {k: jnp.zeros(keys.shape[:1], bool) for k in FLOAT16_FIELDS}
        (_, ds, overflow), rec = jax.lax.scan(body, (states, dstates, no_overflow), jnp.arange(config.start_steps))
        # World-major, (W, T, C, ...): a race's records are then rows of
        # consecutive slots, which the writer copies at memory speed.
        rec = {k: jnp.moveaxis(v, 2, 0) if k in CAR_MAJOR_FIELDS else jnp.swapaxes(v, 0, 1)
               for k, v in rec.items()}
        return rec, ds.personality, overflow

    # Worlds never interact: each device runs the chunk on its block of
    # worlds (jaxrace.race.devices), with no traffic between devices.
    world_axes = ({k: 0 for k in CAR_FIELDS}, 0, 0)
    in_axes = (RaceParams(track=None, vehicle=0, mu_scale=0, group=0), 0, 0)
    return jax.jit(over_devices(chunk, in_axes, world_axes, devices), compiler_options=_compiler_options(devices))


def _world_blocks(x) -> list[np.ndarray]:
    """A chunk output's blocks of worlds (its axis 0), one per device, in world order.

    On a CPU the arrays are the device buffers themselves (no copy).
    """
    return [np.asarray(sh.data) for sh in sorted(x.addressable_shards, key=lambda sh: sh.index[0].start or 0)]


def race_records(rec, overflow, packing: Packing, sizes, episodes: int = 1) -> list[dict[str, np.ndarray]]:
    """Per race, field -> (T, n, ...) view of the chunk's records in its cars' world slots.

    ``rec``, ``overflow``: :func:`make_chunk_fn`'s records and float16
    overflow flags (world axes possibly split over devices and padded);
    ``sizes`` (S,): the starts' field sizes. The records of each start are
    cut into ``episodes`` races of T = (steps simulated) / ``episodes``
    steps; race ``k * episodes + j`` is episode j of start k. A start's cars
    sit in consecutive slots of one world (:class:`Packing`), so each view is
    a strided slice, which :func:`jaxrace.data.store.write_races` copies as
    it encodes. A real car's float16 overflow is an error naming the fields.
    """
    w = packing.num_worlds
    bad = sorted(k for k, flag in jax.device_get(overflow).items() if flag[:w].any())
    if bad:
        raise JaxraceError(f"record fields {bad}: values beyond the range of float16 "
                           f"(max {np.finfo(np.float16).max})")
    blocks = {k: _world_blocks(x) for k, x in rec.items()}
    first = next(iter(blocks.values()))
    block_start = np.cumsum([0] + [len(b) for b in first[:-1]])  # every field splits alike
    steps = first[0].shape[1] // episodes
    races = []
    for r, n in enumerate(np.asarray(sizes)):
        world, j = int(packing.world[r, 0]), int(packing.slot[r, 0])
        b = int(np.searchsorted(block_start, world, side="right")) - 1
        for e in range(episodes):
            rows = slice(e * steps, (e + 1) * steps)
            races.append({k: parts[b][world - block_start[b], rows, j:j + n] for k, parts in blocks.items()})
    return races


def _shared_meta(track):
    return {"name": track.name, "length_m": float(track.length),
            "xy": np.asarray(track.xy), "w_left": np.asarray(track.w_left),
            "w_right": np.asarray(track.w_right), "bank": np.asarray(track.bank),
            "heading": np.asarray(track.heading), "curvature": np.asarray(track.curvature),
            "raceline_ey": np.asarray(track.raceline_ey), "raceline_v": np.asarray(track.raceline_v)}


def _race_meta(config, shard, n, pers, params, dt):
    """Metadata of a shard's races: ``config.episodes_per_start`` per start, in order (:func:`race_records`).

    ``start`` says where a race began: ``{"kind": "fresh", "from": its own
    id, "t_s": 0}`` for the rolling start of a pack, ``{"kind": "continued",
    "from": the id of the fresh race whose start it continues, "previous":
    the race it follows on from, "t_s": seconds since that start}`` for the
    later episodes of the same simulated race (the same cars, personalities
    and vehicles, their state and memory as the previous episode left them).
    """
    metas = []
    n = np.asarray(n)
    pers = jax.tree_util.tree_map(np.asarray, pers)
    mass = np.asarray(params.vehicle.mass)
    length = np.asarray(params.vehicle.length)
    mu = np.asarray(params.mu_scale)
    m = config.episodes_per_start
    for k in range(n.shape[0]):
        c = int(n[k])
        first = k * m
        for e in range(m):
            start = {"kind": "fresh" if e == 0 else "continued", "from": f"{shard}/{first}",
                     "t_s": round(e * config.episode_steps * dt, 6)}
            if e:
                start["previous"] = f"{shard}/{first + e - 1}"
            metas.append({
                "track": config.track, "id": f"{shard}/{first + e}", "seed": config.seed, "cars": c,
                "start": start,
                "personality": {f.name: getattr(pers, f.name)[k, :c].round(4).tolist()
                                for f in dataclasses.fields(pers)},
                "vehicle_mass": mass[k, :c].round(3).tolist(), "vehicle_length": length[k, :c].round(4).tolist(),
                "mu_scale": [float(mu[k, 0])],
            })
    return metas


def num_worlds(config: GenerateConfig) -> int:
    """Worlds a shard of ``config`` packs into (the same for every shard: first-fit decreasing
    sees the field sizes largest first, and every shard holds the same sizes in another order)."""
    return len(pack_worlds(config.field_sizes(config.starts_per_shard), config.max_cars))


def _shard_shapes(config: GenerateConfig, track, arrays):
    """Shapes and dtypes of :func:`_shard_races`' (world params without track, world states, world
    keys), placed as :func:`_mesh_put` places them: what the chunk is lowered for, before any
    shard's arrays exist."""
    r, c, w = config.starts_per_shard, config.max_cars, num_worlds(config)
    _, veh, mu, states, k_drv = jax.eval_shape(arrays, jr.PRNGKey(0), track)

    def packed(x):
        return jax.ShapeDtypeStruct((w, c) + x.shape[2:], x.dtype) if x.shape[:2] == (r, c) else x

    params = RaceParams(track=None, vehicle=jax.tree_util.tree_map(packed, veh), mu_scale=packed(mu),
                        group=jax.ShapeDtypeStruct((w, c), jnp.int32))
    states = jax.tree_util.tree_map(packed, states).replace(t=jax.ShapeDtypeStruct((w,), states.t.dtype))
    keys = jax.eval_shape(lambda k: jr.split(k, w), k_drv)
    return _mesh_put((params, states, keys), w)


def _mesh_put(tree, num_races: int):
    """Shards the leading (race) axis of every leaf over all local devices.

    The race axis is padded (repeating the last race) to a multiple of the
    device count; the caller drops the padding, so what a shard holds does
    not depend on how many devices made it. ``jax.ShapeDtypeStruct`` leaves
    get the padded shape and the sharding.
    """
    mesh = race_mesh()
    if mesh.size == 1:
        return tree
    pad = -num_races % mesh.size
    spec = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(RACE_AXIS))

    def put(x):
        if np.ndim(x) < 1 or np.shape(x)[0] != num_races:
            return x
        if isinstance(x, jax.ShapeDtypeStruct):  # (shapes to lower for: _shard_shapes)
            return jax.ShapeDtypeStruct((num_races + pad,) + x.shape[1:], x.dtype, sharding=spec)
        if pad:
            x = jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)], axis=0)
        return jax.device_put(x, spec)

    return jax.tree_util.tree_map(put, tree)


def shard_identity(config: GenerateConfig) -> dict:
    """What makes a shard's bytes: the configuration (sized, for one track), the format version and
    the track files.

    Every shard carries it (:func:`jaxrace.data.store.write_races`'s
    ``config``) and a resumed run compares it, so a folder never mixes the
    shards of two configurations. A track file's SHA-256 is part of the
    identity (an edited file is another track); a built-in track is defined by
    its name and the package. One track: ``track_file_sha256`` is that file's
    digest; several (every shard of a mixed dataset carries the whole mix):
    {track as given: digest} of those that are files.
    """
    identity = {"format_version": FORMAT_VERSION, "GenerateConfig": _config_dict(config)}
    files = {name: _track_file(name) for name in config.tracks}
    digests = {name: hashlib.sha256(pathlib.Path(path).read_bytes()).hexdigest()
               for name, path in files.items() if path is not None}
    if config.is_mixed:
        if digests:
            identity["track_file_sha256"] = digests
    elif digests:
        identity["track_file_sha256"] = digests[config.tracks[0]]
    return identity


def _track_file(name: str) -> str | None:
    """The file ``name`` is, when :func:`~jaxrace.track.io.get_track` reads the track from one."""
    if name in BUILTIN or name.startswith(PROCEDURAL_PREFIX):
        return None
    return name if pathlib.Path(name).is_file() else None


def check_resources(config: GenerateConfig, out: pathlib.Path,
                    todo: Sequence[tuple[GenerateConfig, int]] | None = None) -> None:
    """Refuses a request whose shards cannot fit the memory or the disk, before anything is allocated.

    Memory: a shard's records, (worlds, steps, car slots) x 70 bytes, exist
    once on the device and, while the writer encodes one shard and the next
    is simulated, twice on the host. Disk: the shards still to write
    (``todo``: (sized single-track configuration, shards of it still to
    write) per track), at :data:`MIN_STORED_BYTES_PER_SAMPLE`; without
    ``todo`` (before the shard plan, whose search grows with the hours) the
    requested car-hours less the shards already in ``out``. All are lower
    bounds (see :mod:`jaxrace.resources`). ``config`` need not be sized: a
    shard holds at most the races the hours need.
    """
    target = config.hours * SAMPLES_PER_CAR_HOUR * (1.0 + RETIRE_MARGIN)
    races = min(config.races_per_shard,
                math.ceil(target / (config.episode_steps * config.expected_cars)) + config.max_cars)
    shard_bytes = races * config.expected_cars * config.episode_steps * RAW_BYTES_PER_SAMPLE
    what = (f"a shard of {races} races x {config.episode_steps} steps (--races-per-shard, --episode-steps, "
            f"--cars {config.max_cars})")
    have, where = resources.device_memory_available()
    if where != "host":
        resources.check_memory(what, shard_bytes, have, where)
    resources.check_memory(what, 2 * shard_bytes, resources.host_memory_available(), "host")
    if todo is None:
        samples = config.hours * SAMPLES_PER_CAR_HOUR
        present = sum(p.stat().st_size for p in out.glob("*.mcap")) if out.is_dir() else 0
        resources.check_disk(f"--hours {config.hours:g} ({samples:.3g} samples)",
                             samples * MIN_STORED_BYTES_PER_SAMPLE - present, out)
    else:
        num_todo = sum(n for _, n in todo)
        samples = sum(n * part.start_steps * int(part.field_sizes(part.starts_per_shard).sum()) for part, n in todo)
        resources.check_disk(f"--hours {config.hours:g} ({num_todo} shards still to write, {samples:.3g} samples)",
                             samples * MIN_STORED_BYTES_PER_SAMPLE, out)


class _Part(NamedTuple):
    """One track's share of a dataset: its sized single-track configuration, its track and its shards."""

    config: GenerateConfig
    track: Track  # with its race line
    first: int  # dataset index of its first shard
    num_shards: int


def _race_track_of(name: str):
    """The track ``--track name`` names, with its race line; errors name the flag where they do not."""
    try:
        return race_track(name)
    except JaxraceError as e:
        raise JaxraceError(str(e) if name in str(e) else f"--track {name}: {e}") from None


def generate(out_dir, config: GenerateConfig, *, progress: bool = True, log=print) -> dict:
    """Generates (or resumes) a dataset in ``out_dir``; returns the manifest dict.

    Everything is checked before the folder is made: the settings, the output
    path, the tracks, the memory a shard needs and the disk the dataset needs
    (:func:`check_resources`), and that the shards and manifest already in the
    folder were made with this configuration (:func:`shard_identity`). A run
    stopped before its first shard (an error, Ctrl-C, SIGTERM through the
    ``jaxrace`` command) removes the folders it made; one stopped later
    finishes the shard being written and keeps the complete ones, and a
    rerun resumes from them.

    Several tracks (``config.track`` a tuple): each track's share of the
    hours is planned as a dataset of its own (:meth:`GenerateConfig.parts`)
    and its shards follow the previous track's, so every shard holds races of
    one track and shard k's races are still a pure function of (seed, k) and
    the configuration; the manifest's ``extra["tracks"]`` lists each track
    with its share, shards, races and car-hours.

    The manifest's ``extra["phases_s"]`` gives this process's seconds in each
    phase: ``setup`` (tracks, race lines, the shard plan), ``compile`` (tracing
    and compiling the chunk, once per track), ``simulate`` (the chunks and
    their host-side packing; the writer compresses and writes beside it in its
    thread) and ``write`` (waiting for the writer after the last chunk).

    Raises:
      JaxraceError: a bad setting, path or track, a request too large for
        the machine, or a folder holding a dataset of another configuration.
    """
    t_start = time.perf_counter()
    config.validate()
    out = paths.output_folder(out_dir, "--out")
    # The cheap bound first: plan() below sizes arrays by races_per_shard.
    check_resources(config, out)
    sized = [part.sized() for part in config.parts()]
    # One track: the sized configuration is the dataset's (as it always was); several: the mix as given.
    config = sized[0] if not config.is_mixed else config
    manifest_path = out / "manifest.json"
    if manifest_path.exists():
        old_config = store.load_manifest(out).get("config")
        if old_config != _config_dict(config):
            diffs = store.config_differences({"GenerateConfig": old_config} if isinstance(old_config, dict)
                                             else None, {"GenerateConfig": _config_dict(config)}, "its manifest")
            raise JaxraceError(f"{out}: holds a dataset made with another configuration ({diffs}); "
                               "choose another --out or delete it")
    pool = concurrent.futures.ThreadPoolExecutor(max_workers=1)
    try:
        # The gain schedule's program compiles in the writer's thread while
        # this one builds the tracks and their race lines; the drivers built
        # below (in make_chunk_fn) then find it compiled.
        pool.submit(expert_controller)
        parts, first = [], 0
        for part in sized:
            n = part.num_shards()
            parts.append(_Part(part, _race_track_of(part.track), first, n))
            first += n
        identity = shard_identity(config)
        done = store.complete_shards(out, identity) if out.is_dir() else set()
        check_resources(config, out, [(p.config, len(set(range(p.first, p.first + p.num_shards)) - done))
                                      for p in parts])
        with paths.made_folder(out):
            return _generate(out, config, parts, identity, done, pool, progress, t_start)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)  # a write under way finishes; queued ones do not start


def _generate(out: pathlib.Path, config: GenerateConfig, parts: list[_Part], identity: dict, done: set[int],
              pool, progress: bool, t_start: float) -> dict:
    """:func:`generate` once everything is checked and the folder exists."""
    race_config = RaceConfig()
    num_shards = sum(p.num_shards for p in parts)
    pid, nproc = jax.process_index(), jax.process_count()
    todo = [[k for k in range(p.first, p.first + p.num_shards) if k % nproc == pid and k not in done]
            for p in parts]
    t0 = time.perf_counter()
    base_key = jr.PRNGKey(config.seed)
    samples_done = 0
    target = config.hours * SAMPLES_PER_CAR_HOUR
    pending, written_by = [], []
    phases = {"setup": time.perf_counter() - t_start, "compile": 0.0, "simulate": 0.0}
    bar = progress_bar(sum(len(ks) for ks in todo), "generating", enabled=progress, unit="shard")
    for part, ks in zip(parts, todo):
        if not ks:
            continue
        pc, track = part.config, part.track
        mark = time.perf_counter()
        arrays = _shard_arrays(pc)

        def write(k, races, metas, pc=pc, track=track):
            return store.write_races(store.shard_path(out, k), races, metas, _shared_meta(track),
                                     num_cars=pc.max_cars, config=identity)

        def shard(k, pc=pc, track=track, arrays=arrays):
            return _shard_races(pc, track, jr.fold_in(base_key, k), arrays)

        # The chunk is traced for a shard's shapes (one core of Python), then the
        # first shard's races are made in the writer's thread while it compiles
        # (XLA's compile lets go of the interpreter; traced beside it, each of the
        # two took twice as long).
        chunk = make_chunk_fn(pc, track, race_config)
        params_a, states_a, keys_a = _shard_shapes(pc, track, arrays)
        lowered = chunk.lower(params_a.replace(track=track), states_a, keys_a)
        first = pool.submit(shard, ks[0])
        run = lowered.compile()
        phases["compile"] += time.perf_counter() - mark
        mark = time.perf_counter()
        for j, k in enumerate(ks):
            world_params, states, n, keys, params, packing = first.result() if j == 0 else shard(k)
            w = packing.num_worlds
            params_s, states_s, keys_s = _mesh_put((world_params.replace(track=None), states, keys), w)
            rec, pers, overflow = run(params_s.replace(track=track), states_s, keys_s)
            # The writer copies each race's cars from the world records as it
            # encodes them (padding worlds unread), in its thread while the next
            # chunk computes.
            races = race_records(rec, overflow, packing, n, pc.episodes_per_start)
            pers = jax.tree_util.tree_map(lambda x: packing.unpack(np.asarray(x)[:w]), pers)
            metas = _race_meta(pc, k, n, pers, params, race_config.dt)
            pending.append(pool.submit(write, k, races, metas))
            written_by.append(k)
            samples_done += sum(int(np.count_nonzero(race["active"])) for race in races)
            bar.set_postfix_str(f"{samples_done / SAMPLES_PER_CAR_HOUR:.2f} car-h, "
                                f"{samples_done / max(time.perf_counter() - t0, 1e-9) / 1e3:.1f} k samples/s",
                                refresh=False)
            bar.update(1)
        phases["simulate"] += time.perf_counter() - mark
    bar.close()
    written = {k: f.result() for k, f in zip(written_by, pending)}
    phases["write"] = time.perf_counter() - t_start - sum(phases.values())
    if nproc > 1:
        _wait_for_all_processes("jaxrace-generate-shards")
    manifest = None
    if pid == 0:
        # This run's shards as their writer hashed them (no second pass over
        # the files); the others' (a resumed run, other processes) read, and
        # checked to carry this configuration.
        infos = []
        for k in range(num_shards):
            if k not in written:
                store.check_shard_config(store.shard_path(out, k), identity)
            infos.append(written[k] if k in written else store.shard_info(store.shard_path(out, k)))
        extra = {
            "seeds": {"base": config.seed, "shard_key": "fold_in(PRNGKey(seed), shard)"},
            "target_samples": int(target), "processes": nproc,
            "devices_per_process": len(jax.local_devices()),
            "generation_s": round(time.perf_counter() - t0, 2),
            "phases_s": {name: round(seconds, 3) for name, seconds in phases.items()}}
        if config.is_mixed:
            extra["tracks"] = _track_table(config, parts, infos)
        store.write_manifest(out, _config_dict(config), infos, extra=extra, shard_config=identity)
        manifest = store.load_manifest(out)
    return manifest


def _track_table(config: GenerateConfig, parts: list[_Part], infos) -> list[dict]:
    """Each track of a mixed dataset: its share, the hours asked of it, its shards and what they hold."""
    rows = []
    for part, share in zip(parts, config.shares):
        mine = infos[part.first:part.first + part.num_shards]
        samples = sum(int(info.samples) for info in mine)
        rows.append({"track": part.config.track, "name": part.track.name, "share": share,
                     "hours_requested": part.config.hours, "first_shard": part.first, "shards": part.num_shards,
                     "races_per_shard": part.config.races_per_shard, "races": sum(int(i.races) for i in mine),
                     "samples": samples, "car_hours": samples / SAMPLES_PER_CAR_HOUR})
    return rows


BARRIER_TIMEOUT_S = 24 * 3600  # processes may finish their shards hours apart


def _wait_for_all_processes(name: str) -> None:
    """Blocks until every process of the ``jax.distributed`` job gets here.

    A barrier of the coordination service, not a device collective: the
    first CPU collective (``multihost_utils.sync_global_devices``) sets up
    its Gloo context with a fixed 30 s wait, which a process that finishes
    its shards earlier than the others (or a loaded machine) exceeds. JAX's
    public API has no such barrier; orbax's public
    ``multihost.get_barrier_sync_fn`` waits at one on the client that
    ``jax.distributed.initialize`` started, with a timeout.
    """
    if not jax.distributed.is_initialized():  # several processes without jax.distributed: only the collective
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)
        return
    from orbax.checkpoint import multihost

    multihost.get_barrier_sync_fn()(key=name, timeout_ms=BARRIER_TIMEOUT_S * 1000)


def _config_dict(config: GenerateConfig) -> dict:
    """The configuration as the manifest and the shard identity record it. One track: ``track`` its
    name and no shares (what a single-track dataset has always recorded); several: the list of
    tracks and their normalised ``track_shares``."""
    d = dataclasses.asdict(config)
    d["mu_range"] = list(d["mu_range"])
    d["speed_range"] = list(d["speed_range"])
    if config.is_mixed:
        d["track"], d["track_shares"] = list(config.tracks), list(config.shares)
    else:
        d["track"] = config.tracks[0]
        del d["track_shares"]
    return d
