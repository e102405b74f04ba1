"""Batched training loader: shuffled samples -> jitted features, prefetched.

The races of a split are decoded once, packed as NumPy float32 and put on
the device as one :class:`~jaxrace.data.features.RaceArrays` with the races
stacked in time (race k occupies rows ``k * T .. k * T + T - 1``). A sample
is a (row, car) pair; the valid ones (full past and future inside the race,
ego active, optionally a scene) are listed once on the host. Each epoch is a
permutation of them drawn from ``numpy.random.default_rng((seed, epoch))``;
a batch is B consecutive entries of it (the ragged end is dropped, or padded
with ``weight`` 0), and its features are one jitted call
(:func:`~jaxrace.data.features.batch_features`) that gathers every window by
index from the device arrays. No per-sample Python work.

Tracks. Races may come from several tracks (a mixed dataset: each shard
holds races of one track). With one track the features take its geometry as
it is; with several, the tracks are stacked
(:func:`jaxrace.track.track.stack_tracks`) and every sample is computed on
its own race's track (``which`` of :func:`~jaxrace.data.features.batch_features`),
the same features it has on that track alone.

Prefetch. JAX dispatch is asynchronous: calling the jitted extractor returns
at once and the computation runs on XLA's threads. The loader keeps
``prefetch`` batches dispatched ahead of the one it hands out (double
buffering for prefetch=1), so features for the next batches are computed while
the consumer works on the current one; nothing needs a Python thread.

Determinism: the sample order depends only on (seed, epoch) and the race ids;
motion dropout draws from ``fold_in(fold_in(PRNGKey(seed), epoch), batch)``.

Data parallel (``mesh``, :mod:`jaxrace.data.parallel`): each batch is laid
out over the mesh's devices, and under ``jax.distributed`` every process
computes only its own rows of each batch (its block of the same global
order, with the dropout draws the whole batch would make), so N hosts train
on the batches one host would. Every host decodes the whole split: a batch's
rows come from any race. The features of a process's rows are gathered on
its first device, where the race arrays are, then spread over its devices
(a copy of the batch, small beside a train step, instead of a copy of the
race arrays on every device).

Scene weighting (off unless a :class:`SceneWeighting` is given): samples of
an ego car within a window around an event it takes part in (an overtake,
made or suffered, the start of a defence or of a yield, by default; the
events of :mod:`jaxrace.data.interactions`, counted from the records as
``jaxrace inspect`` counts them) appear ``repeat`` times in every epoch,
the others once, so the rarer racing the driver must learn weighs more in
the loss without inventing any sample. An epoch is then a permutation of
that multiset, drawn as above.
"""

from __future__ import annotations

import collections
import functools
import dataclasses
from typing import Iterator, Sequence

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from flax import struct
from jax.sharding import Mesh

from jaxrace.config import integer
from jaxrace.data import features as Fe
from jaxrace.data import interactions
from jaxrace.data.parallel import check_divisible, process_rows, shard_rows
from jaxrace.data.store import Dataset
from jaxrace.errors import JaxraceError
from jaxrace.track.track import Track, stack_tracks


@dataclasses.dataclass(frozen=True)
class SceneWeighting:
    """Oversampling of the samples around the racing events of their ego car.

    Attributes:
      events: the events looked for (names of
        :data:`jaxrace.data.interactions.CAR_EVENTS`).
      before_s: seconds of samples before the event's record that count as
        around it; after_s: seconds after it.
      repeat: times such a sample appears in an epoch (an integer >= 2; the
        other samples appear once).
    """

    events: tuple[str, ...] = ("overtake", "defend", "yield")
    before_s: float = 2.0
    after_s: float = 2.0
    repeat: int = 4

    def __post_init__(self):
        object.__setattr__(self, "events", tuple(self.events))
        bad = [e for e in self.events if e not in interactions.CAR_EVENTS]
        if bad or not self.events:
            raise JaxraceError(f"SceneWeighting.events: unknown or no events {bad or []}; choose from "
                               f"{', '.join(interactions.CAR_EVENTS)}")
        for name in ("before_s", "after_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= v < float("inf"):
                raise JaxraceError(f"SceneWeighting.{name} must be a finite number >= 0, got {v!r}")
        if isinstance(self.repeat, bool) or not isinstance(self.repeat, int) or self.repeat < 2:
            raise JaxraceError(f"SceneWeighting.repeat must be an integer >= 2, got {self.repeat!r}")

    @classmethod
    def from_dict(cls, d: dict | None) -> "SceneWeighting | None":
        """The inverse of ``dataclasses.asdict`` (None stays None: no weighting)."""
        return None if d is None else cls(**d)


@struct.dataclass
class Batch:
    """One batch of B samples.

    Attributes:
      tpp: TPPFeatures with a leading B axis (None for kind "rcp").
      rcp: RCPFeatures with a leading B axis (None for kind "tpp").
      race: (B,) int32 global race ids (as in the Dataset), host NumPy.
      t: (B,) int32 step within the race, host NumPy.
      car: (B,) int32 ego car slot, host NumPy.
      weight: (B,) float32, 1 for a real sample, 0 for padding, host NumPy
        (only the last batch of an epoch with drop_last=False has padding).

    From a Loader with a ``mesh`` every field is a global ``jax.Array``
    split over the mesh along B.
    """

    tpp: Fe.TPPFeatures | None
    rcp: Fe.RCPFeatures | None
    race: jnp.ndarray
    t: jnp.ndarray
    car: jnp.ndarray
    weight: jnp.ndarray


@functools.partial(jax.jit, static_argnums=(1, 2, 3))
def _row_keys(key, size: int, start: int, stop: int):
    """Rows start..stop-1 of the per-sample dropout keys of a batch of ``size`` (features.batch_features)."""
    return jr.split(key, size)[start:stop]


class Loader:
    """Shuffled, fixed-shape feature batches over a set of races.

    Args:
      dataset: an open :class:`~jaxrace.data.store.Dataset`.
      race_ids: global race ids to draw from (e.g. one side of
        :func:`jaxrace.data.split`).
      config: feature settings (the window lengths also decide validity).
      batch_size: B, samples per batch.
      seed: sample order and motion dropout seed.
      kind: "tpp", "rcp" or "both". "rcp" samples every active car-step;
        "tpp" and "both" only those with a full past and future.
      shuffle: permute the samples each epoch (False: race, t, car order).
      dropout: apply ``config.motion_dropout`` (True for training, False
        for evaluation).
      scene: None, "solo" or "four_player": keep only samples of that scene.
      drop_last: drop the ragged end of an epoch (fixed shapes either way:
        False pads the last batch, ``weight`` 0).
      prefetch: batches dispatched ahead of the one handed out.
      mesh: a :func:`~jaxrace.data.parallel.batch_mesh`: batches laid out
        over its devices, each process computing only its rows (module
        docstring); None: whole batches on the default device.
      weighting: None (every sample once per epoch) or a
        :class:`SceneWeighting`: the samples around racing events of their
        ego car appear ``repeat`` times per epoch.

    Races may be on several tracks (a mixed dataset): each sample's features
    use the geometry of its own race's track (:attr:`tracks`,
    :meth:`track_of`); races of one track take the single-track path.

    Raises:
      JaxraceError: bad arguments, no valid sample.
    """

    def __init__(self, dataset: Dataset, race_ids: Sequence[int], config: Fe.FeatureConfig = Fe.FeatureConfig(),
                 *, batch_size: int = 512, seed: int = 0, kind: str = "tpp", shuffle: bool = True,
                 dropout: bool = True, scene: str | None = None, drop_last: bool = True, prefetch: int = 2,
                 mesh: Mesh | None = None, weighting: SceneWeighting | None = None):
        if not isinstance(config, Fe.FeatureConfig):
            raise JaxraceError(f"config must be a FeatureConfig, got {type(config).__name__}")
        if kind not in Fe.KINDS:
            raise JaxraceError(f"kind must be one of {Fe.KINDS}, got {kind!r}")
        integer("batch_size", batch_size)
        integer("prefetch", prefetch, 0)
        if mesh is not None:
            check_divisible(batch_size, mesh, "batch_size")
        if scene is not None and scene not in Fe.SCENES:
            raise JaxraceError(f"unknown scene {scene!r}; choose one of {sorted(Fe.SCENES)}")
        if weighting is not None and not isinstance(weighting, SceneWeighting):
            raise JaxraceError(f"weighting must be a SceneWeighting or None, got {type(weighting).__name__}")
        ids = np.asarray(race_ids, dtype=np.int64).reshape(-1)
        if ids.size == 0:
            raise JaxraceError("race_ids is empty")
        if len(np.unique(ids)) != ids.size:
            raise JaxraceError("race_ids lists a race more than once")
        bad = ids[(ids < 0) | (ids >= len(dataset))]
        if bad.size:
            raise JaxraceError(f"race id {int(bad[0])} out of range: {dataset.folder} holds {len(dataset)} races")
        self.dataset = dataset
        self.config = config
        self.batch_size = int(batch_size)
        self.seed = int(seed)
        self.kind = kind
        self.shuffle = bool(shuffle)
        self.dropout = bool(dropout) and config.motion_dropout > 0 and kind != "rcp"
        self.scene = scene
        self.drop_last = bool(drop_last)
        self.prefetch = int(prefetch)
        self.mesh = mesh
        # This process's rows of every batch (all of them on one process).
        self._mine = slice(0, self.batch_size) if mesh is None else process_rows(mesh, self.batch_size)
        self.weighting = weighting
        self.race_ids = np.sort(ids)  # sorted: each shard is decoded once
        self._next_epoch = 0
        self._build()

    def _build(self):
        ds, cfg = self.dataset, self.config
        rcp = self.kind != "tpp"
        # The distinct tracks of the races (every race of a shard shares its shard's track), and
        # the track of each race: features use the geometry of the track a sample was driven on.
        shared_of: list[dict] = []
        track_of_shard: dict[int, int] = {}
        race_track = []
        packed, masks, around = [], [], []
        wt = self.weighting
        for k in self.race_ids:
            shard = ds.locate(int(k))[0]
            if shard not in track_of_shard:
                shared = ds.track(int(k))
                same = [i for i, other in enumerate(shared_of) if Fe.same_track(other, shared)]
                if not same:
                    shared_of.append(shared)
                track_of_shard[shard] = same[0] if same else len(shared_of) - 1
            race_track.append(track_of_shard[shard])
            rec = ds.race(int(k))
            h = Fe.host_race_arrays(rec, rcp=rcp)
            if wt is not None:
                dt = 1.0 / Fe.SAMPLE_RATE_HZ
                ev = interactions.race_events(rec, dt=dt, car_length_m=interactions.car_lengths(rec["meta"]),
                                              track_length_m=shared_of[race_track[-1]].get("length_m"))
                around.append(interactions.within_window(interactions.car_events(ev, wt.events),
                                                         round(wt.before_s / dt), round(wt.after_s / dt)))
            del rec
            if self.kind == "rcp":
                mask = h["pose"][..., 4] > 0.5
            else:
                mask = Fe.valid_mask({"active": h["pose"][..., 4]}, cfg)
            if self.scene is not None:
                mask = mask & Fe.scene_mask({"x": h["pose"][..., 0], "y": h["pose"][..., 1],
                                             "active": h["pose"][..., 4]}, self.scene)
            packed.append(h)
            masks.append(mask)
        t_len = max(h["pose"].shape[0] for h in packed)
        num_cars = max(h["pose"].shape[1] for h in packed)

        def stack(name):
            if packed[0][name] is None:
                return None
            out = np.zeros((t_len * len(packed), num_cars) + packed[0][name].shape[2:], np.float32)
            for j, h in enumerate(packed):
                a = h[name]
                out[j * t_len:j * t_len + a.shape[0], :a.shape[1]] = a
                h[name] = None  # free as we go
            return out

        rows, cars, race_of, weighted = [], [], [], []
        for j, mask in enumerate(masks):
            t, c = np.nonzero(mask)
            rows.append(t.astype(np.int64) + j * t_len)
            cars.append(c)
            race_of.append(np.full(t.shape, j))
            if wt is not None:
                weighted.append(around[j][t, c])
        self._rows = np.concatenate(rows).astype(np.int32)
        self._cars = np.concatenate(cars).astype(np.int32)
        self._race_index = np.concatenate(race_of).astype(np.int32)
        # The samples of an epoch: every valid one, those around events repeated.
        self._epoch_samples = np.arange(self._rows.size)
        self.num_weighted = 0
        if wt is not None:
            hot = np.flatnonzero(np.concatenate(weighted))
            self.num_weighted = int(hot.size)
            self._epoch_samples = np.concatenate([self._epoch_samples, np.repeat(hot, wt.repeat - 1)])
        self._t_len = t_len
        if self._rows.size == 0:
            raise JaxraceError(f"no valid samples in {len(packed)} races (kind {self.kind!r}, scene "
                               f"{self.scene!r}, past {cfg.past_steps} + future {cfg.future_steps} steps)")
        if self.drop_last and self._epoch_samples.size < self.batch_size:
            raise JaxraceError(f"{self._rows.size} valid samples make no full batch of {self.batch_size}")
        pose, s_arr, rcp_arr = stack("pose"), stack("s"), stack("rcp")
        self.tracks = [Fe.track_from_shared(shared) for shared in shared_of]
        # One track: the features take it as it is (which None). Several: stacked, each sample
        # with the index of its race's track.
        if len(self.tracks) == 1:
            self._feature_track, self._race_track = self.tracks[0], None
        else:
            self._feature_track = stack_tracks(self.tracks)
            self._race_track = np.asarray(race_track, np.int32)
        self.races = Fe.RaceArrays(pose=jnp.asarray(pose), s=jnp.asarray(s_arr),
                                   rcp=None if rcp_arr is None else jnp.asarray(rcp_arr))
        self._race_ids32 = self.race_ids.astype(np.int32)
        self._base_key = jr.PRNGKey(self.seed)

    @property
    def track(self) -> Track:
        """The track of every sample (a Loader over races of one track; :attr:`tracks` lists them all).

        Raises:
          JaxraceError: the races are on several tracks.
        """
        if len(self.tracks) > 1:
            raise JaxraceError(f"the loader's races are on {len(self.tracks)} tracks "
                               f"({', '.join(t.name for t in self.tracks)}), not one: use track_of(race) or tracks")
        return self.tracks[0]

    def track_of(self, race: int) -> Track:
        """The track of global race id ``race`` (one of the loader's races)."""
        j = int(np.searchsorted(self.race_ids, race))
        if j >= self.race_ids.size or self.race_ids[j] != race:
            raise JaxraceError(f"race {race} is not one of the loader's races")
        return self.tracks[0 if self._race_track is None else int(self._race_track[j])]

    # Sizes.

    @property
    def num_samples(self) -> int:
        """Valid samples over all races."""
        return int(self._rows.size)

    @property
    def epoch_size(self) -> int:
        """Samples one epoch draws (before dropping the ragged end): :attr:`num_samples`, plus
        ``repeat - 1`` more for each of the :attr:`num_weighted` samples around events when weighted."""
        return int(self._epoch_samples.size)

    def __len__(self) -> int:
        """Batches per epoch."""
        n, b = self.epoch_size, self.batch_size
        return n // b if self.drop_last else -(-n // b)

    @property
    def device_bytes(self) -> int:
        return sum(int(a.nbytes) for a in jax.tree_util.tree_leaves(self.races))

    # Batches.

    def order(self, epoch: int) -> np.ndarray:
        """Sample order of ``epoch`` (indices into the valid-sample list; repeated ones when weighted)."""
        if not self.shuffle:
            return self._epoch_samples
        return self._epoch_samples[np.random.default_rng((self.seed, int(epoch))).permutation(self.epoch_size)]

    def _dispatch(self, idx: np.ndarray, weight: np.ndarray, key) -> Batch:
        mine = self._mine
        if mine != slice(0, self.batch_size):  # (one process of several: its rows only)
            idx, weight = idx[mine], weight[mine]
            key = _row_keys(key, self.batch_size, mine.start, mine.stop) if self.dropout else key
        rows, cars = self._rows[idx], self._cars[idx]
        ri = self._race_index[idx]
        which = None if self._race_track is None else self._race_track[ri]
        tpp, rcp = Fe.batch_features(self.config, self._feature_track, self.races, rows, cars,
                                     key if self.dropout else None, kind=self.kind, which=which)
        t = rows - ri * self._t_len
        batch = Batch(tpp=tpp, rcp=rcp, race=self._race_ids32[ri], t=t, car=cars, weight=weight)
        return batch if self.mesh is None else shard_rows(batch, self.mesh)

    def epoch(self, epoch: int = 0, start: int = 0) -> Iterator[Batch]:
        """The batches of ``epoch`` from batch index ``start`` on, ``prefetch`` dispatched ahead.

        Batch i is the same whatever ``start`` is (a resumed run skips the
        batches it already trained on without computing them).
        """
        integer("start", start, 0)
        order = self.order(epoch)
        b = self.batch_size
        num = len(self)
        ekey = jr.fold_in(self._base_key, int(epoch))
        ones = np.ones(b, np.float32)
        pending: collections.deque[Batch] = collections.deque()
        for i in range(int(start), num):
            idx = order[i * b:(i + 1) * b]
            weight = ones
            if idx.size < b:  # drop_last=False: pad the last batch
                weight = np.concatenate([ones[:idx.size], np.zeros(b - idx.size, np.float32)])
                idx = np.concatenate([idx, np.resize(order, b - idx.size)])
            pending.append(self._dispatch(idx, weight, jr.fold_in(ekey, i)))
            if len(pending) > self.prefetch:
                yield pending.popleft()
        while pending:
            yield pending.popleft()

    def __iter__(self) -> Iterator[Batch]:
        """The next epoch (0 the first time, then 1, 2, ...)."""
        e = self._next_epoch
        self._next_epoch += 1
        return self.epoch(e)

    def stream(self, start_epoch: int = 0) -> Iterator[Batch]:
        """Endless batches, epoch after epoch."""
        e = start_epoch
        while True:
            yield from self.epoch(e)
            e += 1
