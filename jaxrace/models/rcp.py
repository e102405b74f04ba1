"""Residual control policy (RCP): a small fully connected net on the forward controller.

The network sees what the forward controller sees plus what it commands
(:data:`jaxrace.data.features.RCP_INPUTS`, 8 values)::

    x = [e, vx, delta, F_steer(4 m), F_steer(10 m), F_steer(15 m), F_steer(24 m), F_accel]

(cross-track error to the reference m, longitudinal speed m/s, actual
road-wheel angle rad, the forward controller's steering at look-ahead 4, 10,
15 and 24 m rad and its acceleration m/s^2), and outputs a correction that
is added to the forward command at the default look-ahead (10 m)::

    u = F(10 m) + sigma_out * g((x - mu_in) / sigma_in),    u = (steer rad, accel m/s^2)

with g an MLP. The normalisation statistics ``mu_in``, ``sigma_in`` (8,) and
``sigma_out`` (2,) are :class:`Normalization` variables: stored with the
weights, not trained. There is no output mean: g = 0 gives u = F exactly,
and the output layer starts at zero, so an untrained RCP is the forward
controller.

Saved as a folder: ``model.json`` (the :class:`RCPModelConfig`) and
``weights/`` (an orbax checkpoint of every variable as a pure dict).
"""

from __future__ import annotations

import dataclasses
import json
import os

import jax
import jax.numpy as jnp
from flax import nnx

from jaxrace.config import int_tuple, one_of
from jaxrace.errors import JaxraceError
from jaxrace.models.checkpoint import built_from, load_params, read_json_object, save_params

NUM_INPUTS = 8  # RCP_INPUTS
NUM_OUTPUTS = 2  # steer rad, accel m/s^2
ACTIVATIONS = ("tanh", "gelu", "silu", "relu")
MODEL_FILE = "model.json"
WEIGHTS_DIR = "weights"


@dataclasses.dataclass(frozen=True)
class RCPModelConfig:
    """Shape of the residual network (static).

    Attributes:
      hidden: widths of the hidden layers.
      activation: one of :data:`ACTIVATIONS`; smooth (tanh) by default so the
        closed-loop gradients through the simulator are smooth.
      zero_init_output: start the output layer at zero (residual = 0).
    """

    hidden: tuple[int, ...] = (64, 64)
    activation: str = "tanh"
    zero_init_output: bool = True

    def __post_init__(self):
        object.__setattr__(self, "hidden", int_tuple("RCPModelConfig.hidden", self.hidden,
                                                     what="a non-empty tuple of positive ints"))
        one_of("RCPModelConfig.activation", self.activation, ACTIVATIONS, what=f"one of {ACTIVATIONS}")


class Normalization(nnx.Variable):
    """Input/output statistics saved with the weights but never trained."""


_ACT = {"tanh": jnp.tanh, "gelu": jax.nn.gelu, "silu": jax.nn.silu, "relu": jax.nn.relu}


class ResidualMLP(nnx.Module):
    """The residual network: (..., 8) inputs -> (..., 2) correction (steer rad, accel m/s^2)."""

    def __init__(self, config: RCPModelConfig = RCPModelConfig(), *, rngs: nnx.Rngs):
        self.config = config
        sizes = (NUM_INPUTS,) + config.hidden
        self.hidden = nnx.List([nnx.Linear(a, b, rngs=rngs) for a, b in zip(sizes[:-1], sizes[1:])])
        init = nnx.initializers.zeros_init() if config.zero_init_output else nnx.initializers.lecun_normal()
        self.out = nnx.Linear(sizes[-1], NUM_OUTPUTS, kernel_init=init, rngs=rngs)
        self.in_mean = Normalization(jnp.zeros(NUM_INPUTS, jnp.float32))
        self.in_std = Normalization(jnp.ones(NUM_INPUTS, jnp.float32))
        self.out_scale = Normalization(jnp.ones(NUM_OUTPUTS, jnp.float32))

    def normalized(self, inputs):
        """g(x_normalised): the output in units of ``out_scale`` (..., 2)."""
        act = _ACT[self.config.activation]
        h = (inputs - self.in_mean[...]) / self.in_std[...]
        for layer in self.hidden:
            h = act(layer(h))
        return self.out(h)

    def __call__(self, inputs):
        """Residual command (..., 2): steer rad, accel m/s^2."""
        return self.normalized(inputs) * self.out_scale[...]

    def set_normalization(self, in_mean, in_std, out_scale) -> None:
        """Sets the statistics (host arrays (8,), (8,), (2,); stds floored at 1e-6)."""
        shapes = ((in_mean, (NUM_INPUTS,)), (in_std, (NUM_INPUTS,)), (out_scale, (NUM_OUTPUTS,)))
        for name, (a, shape) in zip(("in_mean", "in_std", "out_scale"), shapes):
            if jnp.shape(a) != shape:
                raise JaxraceError(f"{name} must have shape {shape}, got {jnp.shape(a)}")
        self.in_mean[...] = jnp.asarray(in_mean, jnp.float32)
        self.in_std[...] = jnp.maximum(jnp.asarray(in_std, jnp.float32), 1e-6)
        self.out_scale[...] = jnp.maximum(jnp.asarray(out_scale, jnp.float32), 1e-6)


def make_rcp_model(config: RCPModelConfig = RCPModelConfig(), seed: int = 0) -> ResidualMLP:
    """A fresh residual network (zero output by default)."""
    return ResidualMLP(config, rngs=nnx.Rngs(int(seed)))


def split_model(model: ResidualMLP):
    """``(graphdef, params, stats)``: trainable ``nnx.Param`` state and the rest.

    ``nnx.merge(graphdef, params, stats)`` rebuilds the model (inside jit too).
    """
    return nnx.split(model, nnx.Param, ...)


def apply_residual(graphdef, params, stats, inputs):
    """Functional form of ``model(inputs)`` for traced parameters."""
    return nnx.merge(graphdef, params, stats)(inputs)


def save_rcp(path: str, model: ResidualMLP) -> None:
    """Writes ``model`` (config, weights and statistics) to the folder ``path``."""
    os.makedirs(path, exist_ok=True)
    pure = nnx.to_pure_dict(nnx.state(model))
    cfg = dataclasses.asdict(model.config)
    save_params(os.path.join(path, WEIGHTS_DIR), pure, config=cfg)
    with open(os.path.join(path, MODEL_FILE), "w") as f:
        json.dump(cfg, f, indent=1)


def load_rcp(path: str) -> ResidualMLP:
    """Reads a model written by :func:`save_rcp`.

    Raises:
      JaxraceError: ``path`` is not an RCP model folder, its config file is
        malformed or not the one its weights were saved with, or the weights
        are damaged or do not match (each naming the file).
    """
    cfg_path = os.path.join(path, MODEL_FILE)
    if not os.path.isfile(cfg_path):
        raise JaxraceError(f"{path}: not an RCP model folder (no {MODEL_FILE})")
    raw = read_json_object(cfg_path)

    def build():
        if not isinstance(raw.get("hidden"), list):
            raise JaxraceError(f"'hidden' must be a list of layer widths, got {raw.get('hidden')!r}")
        zero_init = raw.get("zero_init_output", True)
        if not isinstance(zero_init, bool):
            raise JaxraceError(f"'zero_init_output' must be true or false, got {zero_init!r}")
        config = RCPModelConfig(hidden=tuple(raw["hidden"]), activation=raw["activation"], zero_init_output=zero_init)
        return make_rcp_model(config)

    model = built_from(cfg_path, build)
    state = nnx.state(model)
    pure = load_params(os.path.join(path, WEIGHTS_DIR), nnx.to_pure_dict(state), config=raw, config_file=cfg_path)
    nnx.replace_by_pure_dict(state, pure)
    nnx.update(model, state)
    return model
