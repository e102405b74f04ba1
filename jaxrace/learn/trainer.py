"""The training harness shared by every model: optimiser, jitted steps, runs.

One function, :func:`fit`, trains any pytree of parameters on a stream of
batches and leaves a run folder behind::

    run_dir/
      config.json        the caller's configuration (``run_config``), checked on resume
      metrics.jsonl      one JSON object per line: train lines every ``log_every``
                         steps, ``"split": "val"`` lines at each evaluation
      events.out.tfevents.*  the same scalars for TensorBoard, when tensorboardX
                         is installed (:class:`MetricsLog`)
      checkpoints/<step> orbax checkpoints of {params, opt_state, step} (jaxrace.models.checkpoint)

The train step is ``jax.value_and_grad`` of the caller's ``loss_fn`` followed
by the optax update, jitted with the parameters and optimiser state donated.
With ``steps_per_call = k`` one jitted call runs k steps under ``lax.scan``
over k stacked batches (fewer dispatches for small models). Chunks never
straddle a log, evaluation or checkpoint step, and their boundaries depend
only on the global step, so a run resumed from any checkpoint makes the same
calls on the same batches with the same keys (``fold_in(PRNGKey(seed),
step)``) as an uninterrupted run, and ends with the same parameters.

Host syncs happen only at log, evaluation and checkpoint steps.

Data parallel. The step runs on a 1-D device mesh (``mesh``, by default every
device of the job: :func:`jaxrace.data.parallel.batch_mesh`): each batch is
split along its leading axis over the devices, the parameters and optimiser
state are replicated, and the same jitted step is partitioned by XLA, the
gradient's mean over the batch becoming an all-reduce (no ``pmap``). The
parameters a step computes are those of one device at the same global batch,
up to the order of float additions. Under ``jax.distributed`` every process
runs ``fit`` with the same arguments; batches may come whole on every process
(each takes its rows) or already split (a Loader built with the mesh, each
process computing only its rows). Process 0 alone writes the run folder
(config.json, metrics.jsonl, the checkpoints, which must be on a filesystem
every process reads); every process reads it on resume. A checkpoint holds
one copy of the replicated arrays, so a run resumes on any number of
devices: the restored copy is placed on the new mesh.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from typing import Any, Callable, Iterator, Mapping

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import optax
from jax.sharding import Mesh

from jaxrace.config import integer, number
from jaxrace.data.parallel import batch_mesh, check_divisible, local_copy, replicate, replicated, shard_global
from jaxrace.data.store import config_differences
from jaxrace.errors import JaxraceError
from jaxrace.models.checkpoint import Checkpointer, read_json_object
from jaxrace.progress import bar as progress_bar

PyTree = Any
LossFn = Callable[[PyTree, Any, jax.Array], tuple[jax.Array, Mapping[str, jax.Array]]]


# ---------------------------------------------------------------------------
# Optimiser.


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    """AdamW with global-norm clipping, linear warm-up and cosine decay.

    Attributes:
      lr: peak learning rate.
      weight_decay: AdamW decoupled weight decay.
      warmup_steps: linear warm-up from 0 to ``lr`` (capped at a tenth of the run).
      clip_norm: global gradient norm clip (0 disables).
      end_lr_ratio: final learning rate as a fraction of ``lr``.
      b1, b2: Adam moment decay rates.
    """

    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 100
    clip_norm: float = 1.0
    end_lr_ratio: float = 0.01
    b1: float = 0.9
    b2: float = 0.999

    def __post_init__(self):
        for name in ("lr", "weight_decay", "clip_norm", "end_lr_ratio"):
            number(f"OptimConfig.{name}", getattr(self, name), 0, what="a finite number >= 0")
        if self.lr == 0:
            raise JaxraceError("OptimConfig.lr must be > 0")
        integer("OptimConfig.warmup_steps", self.warmup_steps, 0)


def learning_rate(config: OptimConfig, total_steps: int) -> optax.Schedule:
    """The schedule of :func:`make_optimizer` (step -> learning rate)."""
    total = max(int(total_steps), 1)
    warmup = min(config.warmup_steps, total // 10)
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0 if warmup else config.lr, peak_value=config.lr, warmup_steps=warmup,
        decay_steps=total, end_value=config.lr * config.end_lr_ratio)


def make_optimizer(config: OptimConfig, total_steps: int) -> optax.GradientTransformation:
    """Clip by global norm, then AdamW on :func:`learning_rate`."""
    parts = []
    if config.clip_norm > 0:
        parts.append(optax.clip_by_global_norm(config.clip_norm))
    parts.append(optax.adamw(learning_rate(config, total_steps), b1=config.b1, b2=config.b2,
                             weight_decay=config.weight_decay))
    return optax.chain(*parts)


# ---------------------------------------------------------------------------
# Run folder pieces.


class MetricsLog:
    """Append-only JSON-lines file, flushed per line, and the same scalars as TensorBoard events.

    ``truncate(step)`` drops lines logged after ``step`` (used on resume, so
    the file of a resumed run equals that of an uninterrupted one, except
    the wall-clock fields).

    TensorBoard: when ``tensorboardX`` is installed (the ``tensorboard``
    extra) and ``tensorboard`` is true, every numeric field of every record
    also goes to an event file in the same folder, tagged
    ``<split>/<field>`` (``train/loss``, ``val/nll_1s``; a record without a
    split is ``train``) at the record's step, so ``tensorboard --logdir``
    on the run folder (or a folder of runs) shows the curves. A resumed run
    opens a new event file that purges the events after its step, as the
    JSON lines are truncated. Without tensorboardX only the JSON lines are
    written.
    """

    def __init__(self, path: str, tensorboard: bool = True):
        self.path = path
        self._tensorboard = tensorboard
        self._board = None
        self._purge_step: int | None = None

    def truncate(self, step: int) -> None:
        self._purge_step = step + 1 if step >= 0 else None
        if not os.path.exists(self.path):
            return
        with open(self.path) as f:
            lines = [ln for ln in f if ln.strip()]
        keep = []
        for ln in lines:
            try:
                rec = json.loads(ln)
            except json.JSONDecodeError:  # a line cut by a kill
                continue
            if int(rec.get("step", 0)) <= step:
                keep.append(json.dumps(rec) + "\n")
        tmp = self.path + ".tmp"
        with open(tmp, "w") as f:
            f.writelines(keep)
        os.replace(tmp, self.path)

    def write(self, record: Mapping[str, Any]) -> None:
        record = _jsonable(record)
        with open(self.path, "a") as f:
            f.write(json.dumps(record) + "\n")
        board = self._events()
        if board is not None and "step" in record:
            split = record.get("split", "train")
            for key, value in record.items():
                if key not in ("step", "split") and isinstance(value, (int, float)) and not isinstance(value, bool):
                    board.add_scalar(f"{split}/{key}", value, int(record["step"]))
            board.flush()

    def close(self) -> None:
        """Closes the event file, if one was opened (the JSON lines need nothing)."""
        if self._board is not None:
            self._board.close()
            self._board = None

    def _events(self):
        """The TensorBoard writer, opened on first use; None without tensorboardX (or when off)."""
        if self._board is None and self._tensorboard:
            try:
                from tensorboardX import SummaryWriter
            except ImportError:
                self._tensorboard = False
                return None
            folder = os.path.dirname(os.path.abspath(self.path))
            # The event file is named by the second it opens in and the host: a
            # resume within the same second would reopen (and truncate) the
            # killed session's file, so each session's name also counts the
            # files already there.
            count = sum(name.startswith("events.out.tfevents.") for name in os.listdir(folder)) \
                if os.path.isdir(folder) else 0
            self._board = SummaryWriter(folder, purge_step=self._purge_step, filename_suffix=f".{count}")
        return self._board


def read_metrics(run_dir: str) -> list[dict]:
    """The records of ``run_dir/metrics.jsonl`` in order."""
    path = os.path.join(run_dir, "metrics.jsonl")
    if not os.path.exists(path):
        raise JaxraceError(f"{run_dir}: no metrics.jsonl (not a training run folder)")
    with open(path) as f:
        return [json.loads(ln) for ln in f if ln.strip()]


def _jsonable(x):
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        x = {f.name: getattr(x, f.name) for f in dataclasses.fields(x)}
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.ndarray, jax.Array)) and np.ndim(x) == 0:
        x = np.asarray(x).item()
    if isinstance(x, (np.floating, np.integer)):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return str(x)
    return x


# ---------------------------------------------------------------------------
# Batches.


def loader_batches(loader) -> Callable[[int], Iterator[Any]]:
    """Adapt a :class:`jaxrace.data.loader.Loader` to :func:`fit`'s ``batches``.

    Global step n is batch ``n % len(loader)`` of epoch ``n // len(loader)``,
    so a resumed run sees exactly the batches an uninterrupted run sees.
    """
    per_epoch = len(loader)
    if per_epoch == 0:
        raise JaxraceError(f"the loader has {loader.num_samples} samples, fewer than one batch of {loader.batch_size}")

    def batches(start_step: int):
        epoch, i = divmod(int(start_step), per_epoch)
        while True:
            yield from loader.epoch(epoch, start=i)
            epoch, i = epoch + 1, 0

    return batches


def _batch_size(batch) -> int:
    for leaf in jax.tree_util.tree_leaves(batch):
        if np.ndim(leaf) >= 1:
            return int(np.shape(leaf)[0])
    return 1


# ---------------------------------------------------------------------------
# fit.


@dataclasses.dataclass(frozen=True)
class FitConfig:
    """How :func:`fit` runs.

    Attributes:
      steps: total optimiser steps.
      seed: the step keys are ``fold_in(PRNGKey(seed), step)``.
      optim: optimiser settings.
      eval_every: evaluate every this many steps (0: only at the end).
      checkpoint_every: checkpoint every this many steps (0: at each
        evaluation and at the end).
      log_every: a train line in metrics.jsonl every this many steps.
      steps_per_call: optimiser steps per jitted call (lax.scan).
      progress: draw a progress bar on stderr (only on a terminal: :mod:`jaxrace.progress`).
      max_to_keep: checkpoints kept.
    """

    steps: int
    seed: int = 0
    optim: OptimConfig = OptimConfig()
    eval_every: int = 0
    checkpoint_every: int = 0
    log_every: int = 50
    steps_per_call: int = 1
    progress: bool = True
    max_to_keep: int = 2

    def __post_init__(self):
        for name in ("steps", "log_every", "steps_per_call", "max_to_keep"):
            integer(f"FitConfig.{name}", getattr(self, name))
        for name in ("eval_every", "checkpoint_every", "seed"):
            integer(f"FitConfig.{name}", getattr(self, name), 0)


@dataclasses.dataclass
class FitResult:
    """What :func:`fit` returns: the final parameters, the step reached, and
    every record it logged in this process (train and val lines)."""

    params: PyTree
    step: int
    history: list[dict]


def _boundaries(cfg: FitConfig) -> Callable[[int], int]:
    """step -> the end of the jitted chunk that starts at ``step``."""
    marks = [cfg.steps_per_call, cfg.log_every]
    if cfg.eval_every:
        marks.append(cfg.eval_every)
    ck = cfg.checkpoint_every or cfg.eval_every
    if ck:
        marks.append(ck)

    def chunk_end(step: int) -> int:
        return min([(step // m + 1) * m for m in marks] + [cfg.steps])

    return chunk_end


def _config_json(run_config) -> dict | None:
    if run_config is None:
        return None
    return json.loads(json.dumps(_jsonable(run_config)))


class TrainStep:
    """The jitted steps of :func:`fit` on a mesh (also what ``benchmarks/train_throughput.py`` times).

    ``single(params, opt_state, n, batch)`` runs global step n on one batch;
    ``multi(params, opt_state, n, batches)`` runs steps n, n + 1, ... on a
    tuple of batches under ``lax.scan``. Both donate the parameters and
    optimiser state and return ``(params, opt_state, (loss, aux, grad_norm))``
    with a leading step axis on the outputs, all replicated over the mesh.
    The step key is ``fold_in(PRNGKey(seed), n)``. Batches must already be
    laid out over the mesh (:func:`jaxrace.data.parallel.shard_global`).
    """

    def __init__(self, loss_fn: LossFn, tx: optax.GradientTransformation, seed: int, mesh: Mesh):
        base_key = jr.PRNGKey(seed)

        def one_step(carry, batch):
            p, o, n = carry
            (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(p, batch, jr.fold_in(base_key, n))
            updates, o = tx.update(grads, o, p)
            p = optax.apply_updates(p, updates)
            return (p, o, n + 1), (loss, dict(aux), optax.tree.norm(grads))

        def multi(p, o, n, batches):
            stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *batches)
            (p, o, n), outs = jax.lax.scan(one_step, (p, o, n), stacked)
            return p, o, outs

        def single(p, o, n, batch):
            (p, o, _), out = one_step((p, o, n), batch)
            return p, o, jax.tree.map(lambda x: x[None], out)

        self.mesh = mesh
        self.single = jax.jit(single, donate_argnums=(0, 1), out_shardings=replicated(mesh))
        self.multi = jax.jit(multi, donate_argnums=(0, 1), out_shardings=replicated(mesh))

    def __call__(self, params, opt_state, n: int, batches: list):
        """Steps n .. n + len(batches) - 1 (placed batches)."""
        step = replicate(np.int32(n), self.mesh)
        if len(batches) == 1:
            return self.single(params, opt_state, step, batches[0])
        return self.multi(params, opt_state, step, tuple(batches))


def fit(run_dir: str, params: PyTree, loss_fn: LossFn, batches: Callable[[int], Iterator[Any]], *,
        config: FitConfig, eval_fn: Callable[[PyTree], Mapping[str, float]] | None = None,
        run_config: Any = None, mesh: Mesh | None = None) -> FitResult:
    """Train ``params`` to minimise ``loss_fn``; resume ``run_dir`` if it holds a run.

    Args:
      run_dir: the run folder (created).
      params: initial parameters, any pytree of arrays (ignored on resume
        apart from its structure).
      loss_fn: ``(params, batch, key) -> (loss, aux)``, aux a dict of scalars
        (logged as their means over the logging window).
      batches: ``start_step -> iterator`` of the batches of global steps
        start_step, start_step + 1, ... (fixed shapes; deterministic).
      config: :class:`FitConfig`.
      eval_fn: ``params -> dict of floats``, run at each evaluation step.
      run_config: a dataclass or dict written to ``config.json``; a resumed
        run must have the same one.
      mesh: the devices (:func:`jaxrace.data.parallel.batch_mesh`; default
        every device of the job). Not part of the configuration: a run
        resumes on another device count. eval_fn gets the parameters
        replicated over it.

    Returns:
      :class:`FitResult` (the parameters as this process's single-device arrays).

    Raises:
      JaxraceError: ``run_dir`` holds a run with a different configuration,
        a batch does not split evenly over the devices, or the loss becomes
        non-finite.
    """
    cfg = config
    mesh = batch_mesh() if mesh is None else mesh
    writer = jax.process_index() == 0  # (the one process that writes the run folder)
    os.makedirs(run_dir, exist_ok=True)
    cfg_path = os.path.join(run_dir, "config.json")
    wanted = _config_json({"run": run_config, "fit": cfg}) if run_config is not None else _config_json({"fit": cfg})
    if os.path.exists(cfg_path):
        have = read_json_object(cfg_path)
        if have != wanted:
            raise JaxraceError(f"{run_dir} holds a run with a different configuration "
                               f"({config_differences(have, wanted, where=cfg_path)}); "
                               f"use a new folder or the same settings to resume")
    elif writer:
        tmp = cfg_path + ".tmp"
        with open(tmp, "w") as f:
            json.dump(wanted, f, indent=2)
        os.replace(tmp, cfg_path)

    params = jax.tree.map(jnp.array, params)  # a copy: the caller's arrays are not donated
    tx = make_optimizer(cfg.optim, cfg.steps)
    lr_at = learning_rate(cfg.optim, cfg.steps)
    opt_state = tx.init(params)
    ck_dir = os.path.join(run_dir, "checkpoints")
    os.makedirs(ck_dir, exist_ok=True)
    ckpt = Checkpointer(ck_dir, max_to_keep=cfg.max_to_keep, config=wanted, read_only=not writer)
    log = MetricsLog(os.path.join(run_dir, "metrics.jsonl"))
    step = 0
    latest = ckpt.latest_step()
    if latest is not None:
        restored = ckpt.restore(latest, {"params": params, "opt_state": opt_state, "step": jnp.int32(0)})
        params, opt_state, step = restored["params"], restored["opt_state"], int(restored["step"])
    if writer:
        log.truncate(-1 if latest is None else step)
    # One copy per device: the initial or restored values, the same on every process.
    params, opt_state = replicate((params, opt_state), mesh)
    train_step = TrainStep(loss_fn, tx, cfg.seed, mesh)

    chunk_end = _boundaries(cfg)
    history: list[dict] = []
    pending: list = []  # device outputs since the last log line
    window_t0 = time.perf_counter()
    window_samples = 0
    bar = progress_bar(cfg.steps, os.path.basename(os.path.normpath(run_dir)) or "train",
                       enabled=cfg.progress and writer, initial=step)
    stream = batches(step)
    ck_every = cfg.checkpoint_every or cfg.eval_every
    try:
        while step < cfg.steps:
            end = chunk_end(step)
            chunk = [next(stream) for _ in range(end - step)]
            for b in chunk:
                check_divisible(_batch_size(b), mesh, "a training batch of")
                window_samples += _batch_size(b)
            params, opt_state, out = train_step(params, opt_state, step, [shard_global(b, mesh) for b in chunk])
            pending.append(local_copy(out))
            bar.update(end - step)  # (per jitted chunk, from the host: no device value needed)
            step = end
            if step % cfg.log_every == 0 or step == cfg.steps:
                losses = np.concatenate([np.asarray(o[0]) for o in pending])
                if not np.all(np.isfinite(losses)):
                    raise JaxraceError(f"non-finite training loss at step <= {step}; lower OptimConfig.lr "
                                       f"or check the data")
                aux = {k: float(np.mean(np.concatenate([np.asarray(o[1][k]) for o in pending])))
                       for k in pending[0][1]}
                gnorm = float(np.mean(np.concatenate([np.asarray(o[2]) for o in pending])))
                dt = time.perf_counter() - window_t0
                rec = {"step": step, "split": "train", "loss": float(np.mean(losses)), **aux,
                       "grad_norm": gnorm, "lr": float(lr_at(step - 1)), "devices": mesh.size,
                       "samples_per_s": window_samples / dt if dt > 0 else float("nan")}
                if writer:
                    log.write(rec)
                history.append(rec)
                bar.set_postfix(loss=f"{rec['loss']:.4g}")
                pending, window_samples, window_t0 = [], 0, time.perf_counter()
            if eval_fn is not None and ((cfg.eval_every and step % cfg.eval_every == 0) or step == cfg.steps):
                rec = {"step": step, "split": "val", **{k: float(v) for k, v in eval_fn(params).items()}}
                if writer:
                    log.write(rec)
                history.append(rec)
                window_t0 = time.perf_counter()
            if writer and ((ck_every and step % ck_every == 0) or step == cfg.steps):
                ckpt.save(step, local_copy({"params": params, "opt_state": opt_state, "step": jnp.int32(step)}))
                window_t0 = time.perf_counter()
    finally:
        bar.close()
        log.close()
        ckpt.close()
    return FitResult(params=local_copy(params), step=step, history=history)
