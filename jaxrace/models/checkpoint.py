"""Checkpoints: parameter pytrees in orbax folders, and the step checkpoints of a training run.

Everything that reads or writes weights goes through this module: the
models' folders (:func:`jaxrace.models.registry.save_planner`,
:func:`jaxrace.models.rcp.save_rcp`), the RCP policy folders and the
training harness's ``checkpoints/<step>`` (:class:`Checkpointer`, used by
:func:`jaxrace.learn.trainer.fit`). No pickle: orbax stores every array
with its shape and dtype, and :func:`load_params` compares them with the
model before it reads anything.

Every orbax object here works for this process alone (orbax's
``active_processes``), so under ``jax.distributed`` one process writes a
checkpoint without the others joining in (training writes from process 0,
:func:`jaxrace.learn.trainer.fit`), and any process reads one. Arrays are
read onto this process's first device, or onto the devices of the ``like``
arrays, never onto the devices recorded when they were written: a
checkpoint of a run on two devices restores on one.
"""

from __future__ import annotations

import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from jaxrace.errors import JaxraceError

PyTree = Any


def _this_process() -> ocp.options.MultiprocessingOptions:
    """Orbax's options for a checkpointer of this process only (no barriers with the others)."""
    me = jax.process_index()
    return ocp.options.MultiprocessingOptions(primary_host=me, active_processes={me},
                                              barrier_sync_key_prefix=f"jaxrace-process-{me}")


def _host(tree: PyTree) -> PyTree:
    """Host copies of the arrays to write: with several processes orbax writes only NumPy from one
    of them (a device array of one process is refused)."""
    return jax.device_get(tree)


def _abstract(like: PyTree) -> PyTree:
    """Shapes, dtypes and target devices of a restore: those of ``like``'s arrays on this process,
    else this process's first device."""
    here = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])

    def one(x):
        sharding = x.sharding if isinstance(x, jax.Array) and x.is_fully_addressable else here
        return jax.ShapeDtypeStruct(np.shape(x), jnp.asarray(x).dtype, sharding=sharding)

    return jax.tree.map(one, like)


class Checkpointer:
    """Orbax checkpoints of a pytree under ``directory/<step>``, synchronous.

    Args:
      directory: the checkpoints folder (created).
      max_to_keep: newest checkpoints kept.
      read_only: restore only (the processes of a job other than the one that writes).
    """

    def __init__(self, directory: str, max_to_keep: int = 2, read_only: bool = False):
        self.directory = os.path.abspath(directory)
        self.manager = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, enable_async_checkpointing=False,
                                                 create=not read_only, read_only=read_only,
                                                 multiprocessing_options=_this_process()))

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def save(self, step: int, tree: PyTree) -> None:
        self.manager.save(int(step), args=ocp.args.StandardSave(_host(tree)), force=True)
        self.manager.wait_until_finished()

    def restore(self, step: int, like: PyTree) -> PyTree:
        return self.manager.restore(int(step), args=ocp.args.StandardRestore(_abstract(like)))

    def close(self) -> None:
        self.manager.close()


def save_params(path: str, params: PyTree) -> None:
    """Write a parameter pytree to the orbax folder ``path`` (replaced if present)."""
    ckpt = ocp.StandardCheckpointer(multiprocessing_options=_this_process())
    ckpt.save(os.path.abspath(path), _host(params), force=True)
    ckpt.wait_until_finished()
    ckpt.close()


def load_params(path: str, like: PyTree) -> PyTree:
    """Read a pytree written by :func:`save_params`, shaped like ``like``.

    Raises:
      JaxraceError: ``path`` is missing or does not match ``like``.
    """
    if not os.path.isdir(path):
        raise JaxraceError(f"{path}: no such checkpoint folder")
    abstract = _abstract(like)
    ckpt = ocp.StandardCheckpointer(multiprocessing_options=_this_process())
    try:
        # Compared before reading: a restore that fails part-way leaves orbax's
        # pending reads to be garbage-collected later, with a warning.
        problem = _mismatch(_stored_leaves(ckpt, os.path.abspath(path)), abstract)
        if problem:
            raise JaxraceError(f"{path}: checkpoint does not match the model ({problem})")
        return ckpt.restore(os.path.abspath(path), abstract)
    except (ValueError, KeyError, TypeError) as e:
        raise JaxraceError(f"{path}: checkpoint does not match the model ({str(e).splitlines()[0]})") from e
    finally:
        ckpt.close()


def _stored_leaves(ckpt, path: str) -> dict[str, tuple] | None:
    """{leaf path: (shape, dtype)} of a checkpoint's arrays from its metadata; None if it has none."""
    try:
        meta = ckpt.metadata(path)
    except (ValueError, KeyError, TypeError, OSError):
        return None
    tree = getattr(getattr(meta, "item_metadata", meta), "tree", None)
    if tree is None:
        return None
    if not all(hasattr(x, "shape") and hasattr(x, "dtype") for x in jax.tree.leaves(tree)):
        return None
    return _leaf_table(tree)


def _leaf_table(tree: PyTree) -> dict[str, tuple]:
    """{``a/b/0``: (shape, dtype)} of a tree's leaves (orbax stores a list's items under "0", "1", ...)."""
    def name(path):
        return "/".join(str(getattr(k, "key", getattr(k, "idx", getattr(k, "name", k)))) for k in path)

    return {name(k): (tuple(x.shape), np.dtype(x.dtype)) for k, x in jax.tree_util.tree_flatten_with_path(tree)[0]}


def _mismatch(stored: dict[str, tuple] | None, abstract: PyTree) -> str:
    """The first difference between a checkpoint's leaves and the model's, or "" (also without metadata)."""
    if stored is None:
        return ""
    want = _leaf_table(abstract)
    if set(stored) != set(want):
        return (f"stored leaves {sorted(set(stored) - set(want))} not in the model, model leaves "
                f"{sorted(set(want) - set(stored))} not stored")
    for name in sorted(want):
        if stored[name] != want[name]:
            (s_shape, s_dtype), (m_shape, m_dtype) = stored[name], want[name]
            return f"{name}: stored {s_shape} {s_dtype}, the model has {m_shape} {m_dtype}"
    return ""
