"""Trajectory planners by name: the TPP and the baselines behind one interface.

A planner model is a Flax NNX module built for one
:class:`~jaxrace.data.features.FeatureConfig` (its ``feature_config``) that
takes batched :class:`~jaxrace.data.features.TPPFeatures` and satisfies
:class:`jaxrace.models.planner.Planner`:

* ``plan(features) -> (B, H, 2)``: the ego-frame path it would drive, m;
* ``log_prob(features) -> (B, num_horizons)``: log q of the demonstrated
  path up to each horizon, nats per 2-D point in metres (None without a
  density);

and, for training, ``loss(features, weight) -> (loss, aux)`` (a scalar and
a dict of scalars to log; ``weight`` (B,) the sample weights, padding 0).
:func:`jit_planner` wraps a model in a jitted :class:`~jaxrace.models.planner.Planner`.

The registry maps a name to a factory ``make(feature_config, config, seed)``
and the type of its config, so the evaluation harness, the closed-loop driver
and the training entry points build any planner the same way::

    planner = make_planner("mtp", FeatureConfig(), MTPConfig(num_modes=3), seed=0)

The baselines register themselves when :mod:`jaxrace.models.baselines` is
imported; :func:`make_planner` imports the modules of the built-in names on
first use, so callers need not.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import os
from typing import Any, Callable

import jax
from flax import nnx

from jaxrace.config import integer
from jaxrace.data.features import FeatureConfig
from jaxrace.errors import JaxraceError
from jaxrace.models.checkpoint import built_from, load_params, read_json_object, save_params

# Built-in planners and the module that registers each (imported on first use).
BUILTIN_MODULES = {
    "bc": "jaxrace.models.baselines",
    "mtp": "jaxrace.models.baselines",
    "csp": "jaxrace.models.baselines",
    "dirl": "jaxrace.models.baselines",
    "tpp": "jaxrace.models.tpp",
}


@dataclasses.dataclass(frozen=True)
class PlannerSpec:
    """One registered planner.

    Attributes:
      name: registry key.
      make: ``(feature_config, config, seed) -> planner module``.
      config_type: the dataclass type of ``config`` (``config_type()`` is the default).
      description: one line for listings.
    """

    name: str
    make: Callable[..., Any]
    config_type: type
    description: str = ""


_PLANNERS: dict[str, PlannerSpec] = {}


def register_planner(name: str, make: Callable[..., Any], config_type: type, description: str = "", *,
                     overwrite: bool = False) -> PlannerSpec:
    """Adds a planner to the registry.

    Args:
      name: lower-case key, e.g. "mtp".
      make: ``(feature_config, config, seed) -> planner``.
      config_type: dataclass type of the planner's config.
      description: one line.
      overwrite: replace an existing entry (else a second registration of
        the same name with a different factory is an error).

    Raises:
      JaxraceError: a bad name, or the name is taken.
    """
    if not isinstance(name, str) or not name or name != name.lower() or not name.replace("_", "").isalnum():
        raise JaxraceError(f"planner name must be a non-empty lower-case identifier, got {name!r}")
    if not callable(make):
        raise JaxraceError(f"planner {name!r}: make must be callable, got {type(make).__name__}")
    if not isinstance(config_type, type):
        raise JaxraceError(f"planner {name!r}: config_type must be a type, got {config_type!r}")
    old = _PLANNERS.get(name)
    if old is not None and not overwrite and (old.make is not make or old.config_type is not config_type):
        raise JaxraceError(f"planner {name!r} is already registered; pass overwrite=True to replace it")
    spec = PlannerSpec(name, make, config_type, description)
    _PLANNERS[name] = spec
    return spec


def _load_builtin(name: str) -> None:
    module = BUILTIN_MODULES.get(name)
    if module is not None and name not in _PLANNERS:
        try:
            importlib.import_module(module)
        except ImportError as e:  # a built-in whose module is not installed
            raise JaxraceError(f"planner {name!r}: its module {module} cannot be imported ({e})") from e


def planner_spec(name: str) -> PlannerSpec:
    """The registry entry of ``name``.

    Raises:
      JaxraceError: unknown name (the message lists the known ones).
    """
    _load_builtin(name)
    if name not in _PLANNERS:
        raise JaxraceError(f"unknown planner {name!r}; known: {', '.join(planner_names())}")
    return _PLANNERS[name]


def planner_names() -> list[str]:
    """Registered names and the built-in ones, sorted."""
    return sorted(set(_PLANNERS) | set(BUILTIN_MODULES))


def make_planner(name: str, feature_config, config=None, seed: int = 0):
    """Builds planner ``name`` for ``feature_config``.

    Args:
      name: a registered name.
      feature_config: the :class:`~jaxrace.data.features.FeatureConfig` of its inputs.
      config: the planner's config (None: its defaults).
      seed: parameter initialisation seed.

    Raises:
      JaxraceError: unknown name, or a config of the wrong type.
    """
    spec = planner_spec(name)
    if config is None:
        config = spec.config_type()
    if not isinstance(config, spec.config_type):
        raise JaxraceError(f"planner {name!r} takes a {spec.config_type.__name__}, got {type(config).__name__}")
    integer("seed", seed, 0)
    return spec.make(feature_config, config, seed)


class JittedPlanner:
    """A planner model behind :class:`~jaxrace.models.planner.Planner` with jitted
    ``plan`` and ``log_prob`` (one compile per batch shape); the model's current
    parameters are captured.

    Args:
      model: an NNX module with ``feature_config``, ``plan`` and ``log_prob``.
    """

    def __init__(self, model):
        for attr in ("feature_config", "plan", "log_prob"):
            if not hasattr(model, attr):
                raise JaxraceError(f"{type(model).__name__} is not a planner model (no {attr})")
        self.feature_config = model.feature_config
        self.has_density = bool(getattr(model, "has_density", True))
        self.graphdef, self.state = nnx.split(model)
        self._plan = jax.jit(lambda state, f: nnx.merge(self.graphdef, state).plan(f))
        self._log_prob = jax.jit(lambda state, f: nnx.merge(self.graphdef, state).log_prob(f))

    @property
    def model(self):
        return nnx.merge(self.graphdef, self.state)

    def plan(self, features) -> jax.Array:
        return self._plan(self.state, features)

    def log_prob(self, features):
        if not self.has_density:
            return None
        return self._log_prob(self.state, features)


def jit_planner(model) -> JittedPlanner:
    """``model`` as a jitted :class:`~jaxrace.models.planner.Planner`."""
    return JittedPlanner(model)


# ---------------------------------------------------------------------------
# Saving and loading.

PLANNER_FILE = "planner.json"
WEIGHTS_DIR = "weights"


def _tuples(x):
    if isinstance(x, list):
        return tuple(_tuples(v) for v in x)
    if isinstance(x, dict):
        return {k: _tuples(v) for k, v in x.items()}
    return x


def config_from_dict(cls: type, raw: dict):
    """Rebuilds a (nested) config dataclass from its ``dataclasses.asdict`` form.

    Lists become tuples; a field whose default is a dataclass is rebuilt as
    that dataclass; unknown keys are an error.

    Raises:
      JaxraceError: ``raw`` does not fit ``cls``.
    """
    if not isinstance(raw, dict):
        raise JaxraceError(f"{cls.__name__}: expected a JSON object, got {type(raw).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(raw) - set(fields))
    if unknown:
        raise JaxraceError(f"{cls.__name__} has no field(s) {unknown}")
    kwargs = {}
    for name, value in raw.items():
        f = fields[name]
        default = f.default if f.default is not dataclasses.MISSING else None
        if isinstance(value, dict) and dataclasses.is_dataclass(default):
            kwargs[name] = config_from_dict(type(default), value)
        else:
            kwargs[name] = _tuples(value)
    try:
        return cls(**kwargs)
    except TypeError as e:
        raise JaxraceError(f"{cls.__name__}: {e}") from e


def save_planner(path: str, name: str, model) -> None:
    """Writes a planner model to the folder ``path``: ``planner.json`` (name,
    feature config, model config) and ``weights/`` (orbax, every variable).

    Args:
      name: its registry name.
      model: the NNX module (with ``config`` and ``feature_config`` or ``features``).
    """
    spec = planner_spec(name)
    if not isinstance(getattr(model, "config", None), spec.config_type):
        raise JaxraceError(f"model has no {spec.config_type.__name__} config; is it a {name!r} planner?")
    features = getattr(model, "feature_config", None) or getattr(model, "features", None)
    if features is None:
        raise JaxraceError(f"model has no feature_config; is it a {name!r} planner?")
    os.makedirs(path, exist_ok=True)
    meta = {"name": name, "features": dataclasses.asdict(features),
            "config": dataclasses.asdict(model.config)}
    save_params(os.path.join(path, WEIGHTS_DIR), nnx.to_pure_dict(nnx.state(model)), config=meta)
    tmp = os.path.join(path, PLANNER_FILE + ".tmp")
    with open(tmp, "w") as f:
        json.dump(meta, f, indent=1)
    os.replace(tmp, os.path.join(path, PLANNER_FILE))


def load_planner(path: str):
    """Reads a planner written by :func:`save_planner`.

    Returns:
      (name, model).

    Raises:
      JaxraceError: ``path`` is not a planner folder, ``planner.json`` is
        malformed or not the one its weights were saved with, or the weights
        are damaged or do not match (each naming the file).
    """
    meta_path = os.path.join(path, PLANNER_FILE)
    if not os.path.isfile(meta_path):
        raise JaxraceError(f"{path}: not a planner folder (no {PLANNER_FILE})")
    meta = read_json_object(meta_path)
    missing = [k for k in ("name", "features", "config") if k not in meta]
    if missing:
        raise JaxraceError(f"{meta_path}: lacks {', '.join(repr(k) for k in missing)}")
    name = meta["name"]
    if not isinstance(name, str):
        raise JaxraceError(f"{meta_path}: 'name' must be a planner name, got {name!r}")

    def build():
        spec = planner_spec(name)
        return make_planner(name, config_from_dict(FeatureConfig, meta["features"]),
                            config_from_dict(spec.config_type, meta["config"]))

    model = built_from(meta_path, build)
    state = nnx.state(model)
    pure = load_params(os.path.join(path, WEIGHTS_DIR), nnx.to_pure_dict(state), config=meta, config_file=meta_path)
    nnx.replace_by_pure_dict(state, pure)
    nnx.update(model, state)
    return name, model
