"""The learned lower level as a driver: the forward controller plus the residual.

Per car and step, on a fixed reference (race line or centre line, no
tactical offset)::

    x = [ey - ey_ref(s), vx, delta, F_steer(4, 10, 15, 24 m), F_accel]   (rcp_inputs)
    u = F(10 m) + residual(x)                                             (policy_controls)

The inputs are computed exactly as the dataset logs them
(:mod:`jaxrace.data.generate` evaluates :func:`~jaxrace.control.forward.forward_commands`
on the state the expert acted on, and :func:`jaxrace.data.features.rcp_features`
stacks them), with the lane offset zero: on samples where the expert's lane
is the race line the two agree (a test checks it).

A *policy folder* bundles what the driver needs: ``policy.json``, the
residual model (:func:`jaxrace.models.rcp.save_rcp`, optional) and learned
LQR weights ``qr/`` (orbax, optional: Q (S, 5, 5) and R (S,) on the
forward controller's speed grid).
"""

from __future__ import annotations

import json
import os
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxrace.control.forward import (
    RCP_LOOKAHEADS_M,
    ForwardConfig,
    ForwardController,
    Reference,
    centerline_reference,
    forward_commands,
    make_forward_controller,
    raceline_reference,
)
from jaxrace.data.features import DEFAULT_LOOKAHEAD_INDEX
from jaxrace.errors import JaxraceError
from jaxrace.models import rcp as M
from jaxrace.models.checkpoint import load_params, read_json_object, save_params
from jaxrace.race.rollout import Driver
from jaxrace.track.frenet import interp_periodic
from jaxrace.track.track import Track
from jaxrace.vehicle.dynamics import CarState, Controls
from jaxrace.vehicle.params import VehicleParams, av21

REFERENCES = ("raceline", "centerline")
POLICY_FILE = "policy.json"
QR_DIR = "qr"
ResidualFn = Callable[[jax.Array], jax.Array]  # (8,) inputs -> (2,) correction


def make_reference(track: Track, reference: str, vehicle: VehicleParams | None = None) -> Reference:
    """The fixed reference ``"raceline"`` or ``"centerline"`` of ``track``."""
    if reference not in REFERENCES:
        raise JaxraceError(f"reference must be one of {REFERENCES}, got {reference!r}")
    if reference == "raceline":
        return raceline_reference(track)
    return centerline_reference(track, vehicle)


def rcp_inputs(ctrl: ForwardController, config: ForwardConfig, vehicle: VehicleParams, track: Track,
               ref: Reference, car: CarState, s, ey, epsi):
    """Residual inputs and forward command of one car (scalar leaves).

    Returns:
      ``(inputs (8,), forward (2,))``: :data:`~jaxrace.data.features.RCP_INPUTS`
      and the forward command at the default look-ahead (steer rad, accel m/s^2).
    """
    steer, accel = forward_commands(ctrl, config, vehicle, track, ref, car, s, ey, epsi, RCP_LOOKAHEADS_M)
    cross = ey - interp_periodic(track, ref.ey, s)
    inputs = jnp.concatenate([jnp.stack([cross, car.vx, car.steer]), steer, accel[None]])
    return inputs, jnp.stack([steer[DEFAULT_LOOKAHEAD_INDEX], accel])


def policy_controls(residual: ResidualFn | None, ctrl: ForwardController, config: ForwardConfig,
                    vehicle: VehicleParams, track: Track, ref: Reference, car: CarState, s, ey, epsi) -> Controls:
    """Forward command plus ``residual(inputs)`` for one car (``residual=None``: forward alone)."""
    inputs, fwd = rcp_inputs(ctrl, config, vehicle, track, ref, car, s, ey, epsi)
    u = fwd if residual is None else fwd + residual(inputs)
    return Controls(steer=u[0], accel=u[1])


def residual_fn(graphdef, params, stats) -> ResidualFn:
    """The residual of split model state (traced parameters allowed)."""
    return lambda x: M.apply_residual(graphdef, params, stats, x)


def policy_driver(track: Track, residual: ResidualFn | None, ctrl: ForwardController,
                  ref: Reference, config: ForwardConfig = ForwardConfig()):
    """A :class:`~jaxrace.race.rollout.Driver` where every car runs :func:`policy_controls`."""
    def init(key, params, state):
        return ()

    def act(dstate, params, state, key):
        one = lambda veh, car, s, ey, epsi: policy_controls(  # noqa: E731
            residual, ctrl, config, veh, params.track, ref, car, s, ey, epsi)
        return jax.vmap(one)(params.vehicle, state.cars, state.s, state.ey, state.epsi), dstate

    return Driver(init, act)


class Policy(NamedTuple):
    """What a policy folder holds: a residual model and/or learned LQR weights."""

    model: M.ResidualMLP | None = None
    q: jax.Array | None = None  # (S, 5, 5) on ForwardConfig.speeds
    r: jax.Array | None = None  # (S,)


def save_policy(path: str, policy: Policy, info: dict | None = None) -> None:
    """Writes a policy folder (replacing what is there)."""
    if policy.model is None and policy.q is None:
        raise JaxraceError("a policy needs a residual model, learned Q/R, or both")
    if (policy.q is None) != (policy.r is None):
        raise JaxraceError("learned Q and R come together")
    os.makedirs(path, exist_ok=True)
    meta = {"model": policy.model is not None, "qr": policy.q is not None,
            "qr_shape": None if policy.q is None else list(np.shape(policy.q)), **(info or {})}
    if policy.model is not None:
        M.save_rcp(path, policy.model)
    if policy.q is not None:
        save_params(os.path.join(path, QR_DIR), {"q": jnp.asarray(policy.q, jnp.float32),
                                                  "r": jnp.asarray(policy.r, jnp.float32)}, config=meta)
    with open(os.path.join(path, POLICY_FILE), "w") as f:
        json.dump(meta, f, indent=1)


def load_policy(path: str) -> Policy:
    """Reads a policy folder, or a bare model folder of :func:`jaxrace.models.rcp.save_rcp`.

    Raises:
      JaxraceError: the folder holds neither, ``policy.json`` is malformed
        (or not the one its Q/R weights were saved with), or a model or
        weights folder is damaged (each naming the file).
    """
    meta_path = os.path.join(path, POLICY_FILE)
    if not os.path.isfile(meta_path):
        if os.path.isfile(os.path.join(path, M.MODEL_FILE)):
            return Policy(model=M.load_rcp(path))
        raise JaxraceError(f"{path}: not an RCP policy folder (no {POLICY_FILE} or {M.MODEL_FILE})")
    meta = read_json_object(meta_path)
    for key in ("model", "qr"):
        if not isinstance(meta.get(key), bool):
            raise JaxraceError(f"{meta_path}: {key!r} must be true or false, got {meta.get(key)!r}")
    if not (meta["model"] or meta["qr"]):
        raise JaxraceError(f"{meta_path}: the policy holds neither a residual model nor learned Q/R")
    model = M.load_rcp(path) if meta["model"] else None
    q = r = None
    if meta["qr"]:
        shape = meta.get("qr_shape")
        if not (isinstance(shape, list) and len(shape) == 3 and all(type(n) is int and n > 0 for n in shape)):
            raise JaxraceError(f"{meta_path}: 'qr_shape' must be three positive integers [S, 5, 5], got {shape!r}")
        like = {"q": jnp.zeros(tuple(shape), jnp.float32), "r": jnp.zeros(tuple(shape[:1]), jnp.float32)}
        qr = load_params(os.path.join(path, QR_DIR), like, config=meta, config_file=meta_path)
        q, r = qr["q"], qr["r"]
    return Policy(model=model, q=q, r=r)


def rcp_driver(track: Track, vehicle: VehicleParams | None = None, *, checkpoint: str | None = None,
               policy: Policy | None = None, reference: str = "raceline",
               forward_config: ForwardConfig = ForwardConfig()):
    """The forward controller plus a learned residual (and/or learned Q/R) as a Driver.

    Args:
      track: the track the reference lives on.
      vehicle: parameters the LQR gains are designed for (AV-21 defaults).
      checkpoint: a policy folder (or bare model folder); or give ``policy``.
      policy: an in-memory :class:`Policy`.
      reference: ``"raceline"`` or ``"centerline"``.
      forward_config: the forward controller's tuning (as in the dataset).
    """
    if (checkpoint is None) == (policy is None):
        raise JaxraceError("the rcp driver needs exactly one of checkpoint=<policy folder> or policy=")
    policy = load_policy(checkpoint) if checkpoint is not None else policy
    vehicle = av21() if vehicle is None else vehicle
    ctrl = make_forward_controller(vehicle, forward_config, q=policy.q, r=policy.r)
    ref = make_reference(track, reference, vehicle)
    res = None
    if policy.model is not None:
        res = residual_fn(*M.split_model(policy.model))
    return policy_driver(track, res, ctrl, ref, forward_config)
