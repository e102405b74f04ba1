"""Checkpoints: parameter pytrees in orbax folders, and the step checkpoints of a training run.

Everything that reads or writes weights goes through this module: the
models' folders (:func:`jaxrace.models.registry.save_planner`,
:func:`jaxrace.models.rcp.save_rcp`), the RCP policy folders and the
training harness's ``checkpoints/<step>`` (:class:`Checkpointer`, used by
:func:`jaxrace.learn.trainer.fit`). No pickle: orbax stores every array
with its shape and dtype, and :func:`load_params` compares them with the
model before it reads anything.

Integrity. Every checkpoint folder this module writes holds
``jaxrace_checksums.json``: the SHA-256 and size of each of its files and
the configuration it was made with (the JSON its model folder describes it
by: ``planner.json``, the RCP model's ``model.json``, a policy's
``policy.json``, a run's ``config.json``). Loading checks them all before a
byte is restored (:func:`verify_checksums`): a damaged or edited file is an
error naming it, and so is a configuration file that no longer matches its
weights; an empty folder is an error too. The restored arrays are then
checked to be finite, so damage that slips past (a checkpoint without
checksums) cannot reach a driver as NaN parameters.

A checkpoint saved before checksums existed (no ``jaxrace_checksums.json``)
is still loaded, with a warning naming the folder: its files cannot be
verified, the finite check still runs. Saving it again (or, once trusted,
:func:`write_checksums` on the folder) adds the checksums.

Every orbax object here works for this process alone (orbax's
``active_processes``), so under ``jax.distributed`` one process writes a
checkpoint without the others joining in (training writes from process 0,
:func:`jaxrace.learn.trainer.fit`), and any process reads one. Arrays are
read onto this process's first device, or onto the devices of the ``like``
arrays, never onto the devices recorded when they were written: a
checkpoint of a run on two devices restores on one.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import warnings
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from jaxrace.data.store import config_differences
from jaxrace.errors import JaxraceError
from jaxrace.paths import atomic_file

PyTree = Any
CHECKSUMS_FILE = "jaxrace_checksums.json"
CHECKSUMS_FORMAT = "jaxrace-checkpoint"
_SHA256_RE = re.compile(r"[0-9a-f]{64}")


def read_json_object(path: str) -> dict:
    """The JSON object in the file ``path``; a missing, unreadable or non-object file is an error naming it."""
    try:
        with open(path, encoding="utf-8") as f:
            value = json.load(f)
    except FileNotFoundError:
        raise JaxraceError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise JaxraceError(f"{path}: cannot be read ({e})") from None
    except json.JSONDecodeError as e:
        raise JaxraceError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(value, dict):
        raise JaxraceError(f"{path}: expected a JSON object, got {type(value).__name__}")
    return value


def built_from(path: str, build: Callable[[], Any]):
    """``build()``, with any error its values cause (a wrong type, an unknown name) as one naming ``path``."""
    try:
        return build()
    except JaxraceError as e:
        raise JaxraceError(e if str(path) in str(e) else f"{path}: {e}") from None
    except (KeyError, TypeError, ValueError, AttributeError, IndexError) as e:
        raise JaxraceError(f"{path}: does not describe a model this jaxrace can build "
                           f"({type(e).__name__}: {e})") from None


def _canonical(config) -> Any:
    return None if config is None else json.loads(json.dumps(config, sort_keys=True))


def _files(folder: str) -> list[str]:
    """Every file under ``folder`` but the checksum file, as sorted '/'-separated relative paths."""
    out = []
    for root, _, names in os.walk(folder):
        for name in names:
            rel = os.path.relpath(os.path.join(root, name), folder).replace(os.sep, "/")
            if rel != CHECKSUMS_FILE:
                out.append(rel)
    return sorted(out)


def _sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_checksums(folder: str, config: Any = None) -> None:
    """Records the SHA-256 and size of every file of the checkpoint ``folder``, and ``config``, in it.

    ``config``: the JSON-able configuration the checkpoint was made with
    (None: none recorded).
    """
    files = _files(folder)
    if not files:
        raise JaxraceError(f"{folder}: no checkpoint files to record")
    record = {"format": CHECKSUMS_FORMAT, "config": _canonical(config),
              "files": {rel: {"sha256": _sha256(os.path.join(folder, rel)),
                              "bytes": os.path.getsize(os.path.join(folder, rel))} for rel in files}}
    with atomic_file(os.path.join(folder, CHECKSUMS_FILE)) as tmp, open(tmp, "w", encoding="utf-8") as f:
        f.write(json.dumps(record, sort_keys=True, indent=1) + "\n")


def _recorded(record_path: str) -> tuple[dict, Any]:
    """(files, config) of a checksum file, its form checked."""
    record = read_json_object(record_path)
    files = record.get("files")
    ok = record.get("format") == CHECKSUMS_FORMAT and isinstance(files, dict) and files and all(
        isinstance(rel, str) and rel and not rel.startswith("/") and ".." not in rel.split("/")
        and isinstance(e, dict) and isinstance(e.get("sha256"), str) and _SHA256_RE.fullmatch(e["sha256"])
        and isinstance(e.get("bytes"), int) and not isinstance(e.get("bytes"), bool)
        for rel, e in files.items())
    if not ok:
        raise JaxraceError(f"{record_path}: not a jaxrace checkpoint checksum file")
    return files, record.get("config")


def verify_checksums(folder: str, config: Any = None, config_file: str | None = None) -> bool:
    """Checks every file of the checkpoint ``folder`` against its recorded checksums (see the module docstring).

    Args:
      folder: the orbax folder.
      config: the configuration the caller builds the model from (None:
        not compared); it must be the one recorded.
      config_file: the file ``config`` was read from, for the message.

    Returns:
      True if verified, False for a checkpoint without checksums (loaded
      with a warning).

    Raises:
      JaxraceError: naming the folder or the file: missing, empty, a file
        missing, of another size or checksum, or another configuration.
    """
    if not os.path.isdir(folder):
        raise JaxraceError(f"{folder}: no such checkpoint folder")
    present = _files(folder)
    if not present:
        raise JaxraceError(f"{folder}: empty checkpoint folder (no weight files)")
    record_path = os.path.join(folder, CHECKSUMS_FILE)
    if not os.path.exists(record_path):
        warnings.warn(f"{folder}: checkpoint without checksums (saved by an older jaxrace), loaded unverified; "
                      "saving it again adds them", stacklevel=3)
        return False
    files, recorded_config = _recorded(record_path)
    for rel, entry in sorted(files.items()):
        path = os.path.join(folder, *rel.split("/"))
        if not os.path.isfile(path):
            raise JaxraceError(f"{path}: missing from the checkpoint ({record_path} lists it)")
        size = os.path.getsize(path)
        if size != entry["bytes"]:
            raise JaxraceError(f"{path}: {size} bytes, {entry['bytes']} when the checkpoint was saved "
                               "(truncated or changed since)")
        if _sha256(path) != entry["sha256"]:
            raise JaxraceError(f"{path}: sha256 checksum mismatch: the file changed since the checkpoint was saved "
                               "(damaged or edited)")
    if config is not None and _canonical(config) != recorded_config:
        where = os.path.basename(config_file) if config_file else "the configuration given"
        diffs = config_differences(recorded_config if isinstance(recorded_config, dict) else None,
                                   _canonical(config), where="the checkpoint", other=where)
        raise JaxraceError(f"{config_file or folder}: not the configuration the weights in {folder} were saved "
                           f"with ({diffs})")
    return True


def _check_finite(path: str, tree: PyTree) -> None:
    """Refuses restored arrays holding NaN or infinity: weights that no training leaves."""
    bad, count = [], 0
    for name, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        a = np.asarray(leaf)
        if a.dtype.kind in "fc":
            n = int(a.size - np.count_nonzero(np.isfinite(a)))
            if n:
                bad.append(jax.tree_util.keystr(name))
                count += n
    if bad:
        raise JaxraceError(f"{path}: {count} non-finite values in {len(bad)} arrays ({', '.join(bad[:3])}"
                           f"{', ...' if len(bad) > 3 else ''}); the checkpoint is damaged")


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
      config: the run's configuration, recorded with every step's checksums
        (:func:`write_checksums`) and compared on restore.
      read_only: restore only (the processes of a job other than the one that writes).
    """

    def __init__(self, directory: str, max_to_keep: int = 2, config: Any = None, read_only: bool = False):
        self.directory = os.path.abspath(directory)
        self.config = config
        self.manager = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, enable_async_checkpointing=False,
                                                 create=not read_only, read_only=read_only,
                                                 multiprocessing_options=_this_process()))

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def _step_dir(self, step: int) -> str:
        return os.path.join(self.directory, str(int(step)))

    def save(self, step: int, tree: PyTree) -> None:
        self.manager.save(int(step), args=ocp.args.StandardSave(_host(tree)), force=True)
        self.manager.wait_until_finished()
        write_checksums(self._step_dir(step), self.config)

    def restore(self, step: int, like: PyTree) -> PyTree:
        """Step ``step``'s tree, shaped like ``like``, after checking its files (:func:`verify_checksums`)."""
        verify_checksums(self._step_dir(step), self.config)
        try:
            tree = self.manager.restore(int(step), args=ocp.args.StandardRestore(_abstract(like)))
        except (ValueError, KeyError, TypeError, OSError) as e:
            raise JaxraceError(f"{self._step_dir(step)}: checkpoint cannot be restored "
                               f"({str(e).splitlines()[0] if str(e) else type(e).__name__})") from e
        _check_finite(self._step_dir(step), tree)
        return tree

    def close(self) -> None:
        self.manager.close()


def save_params(path: str, params: PyTree, config: Any = None) -> None:
    """Write a parameter pytree to the orbax folder ``path`` (replaced if present), with its checksums.

    ``config``: the JSON-able configuration the parameters belong to
    (recorded; :func:`load_params` compares it).
    """
    ckpt = ocp.StandardCheckpointer(multiprocessing_options=_this_process())
    ckpt.save(os.path.abspath(path), _host(params), force=True)
    ckpt.wait_until_finished()
    ckpt.close()
    write_checksums(path, config)


def load_params(path: str, like: PyTree, config: Any = None, config_file: str | None = None) -> PyTree:
    """Read a pytree written by :func:`save_params`, shaped like ``like``.

    Args:
      path: the orbax folder.
      like: a pytree of the model's arrays (shapes and dtypes to restore).
      config: the configuration the caller built the model from (compared
        with the recorded one; None: not compared).
      config_file: the file ``config`` came from, for messages.

    Raises:
      JaxraceError: ``path`` is missing, empty or damaged (naming the file),
        was saved with another configuration, does not match ``like``, or
        holds non-finite values.
    """
    verify_checksums(path, config, config_file)
    abstract = _abstract(like)
    ckpt = ocp.StandardCheckpointer(multiprocessing_options=_this_process())
    try:
        # Compared before reading: a restore that fails part-way leaves orbax's
        # pending reads to be garbage-collected later, with a warning.
        problem = _mismatch(_stored_leaves(ckpt, os.path.abspath(path)), abstract)
        if problem:
            raise JaxraceError(f"{path}: checkpoint does not match the model ({problem})")
        tree = ckpt.restore(os.path.abspath(path), abstract)
    except JaxraceError:
        raise
    except (ValueError, KeyError, TypeError) as e:
        raise JaxraceError(f"{path}: checkpoint does not match the model ({str(e).splitlines()[0]})") from e
    except OSError as e:
        raise JaxraceError(f"{path}: checkpoint cannot be read ({e})") from e
    finally:
        ckpt.close()
    _check_finite(path, tree)
    return tree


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
