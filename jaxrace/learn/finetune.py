"""Closed-loop learning through the differentiable simulator.

Two things are learned by back-propagating one closed-loop objective through
batched, jitted rollouts of :func:`jaxrace.race.step.race_step`:

* the residual network's weights, starting from the supervised ones
  (:func:`finetune_residual`);
* the forward controller's LQR weights Q (diagonal, 5 states) and R per
  speed band, through the differentiable DARE of the gain schedule
  (:func:`learn_qr`), with or without a (frozen) residual.

Objective. B cars start at random states around the fixed reference
(:func:`jaxrace.control.laps.start_states`), run ``warmup`` steps of the current policy
without gradient (so the differentiated part starts on-policy), then H steps
(truncated back-propagation) with

    J = mean_b [ w_e mean_t (e_t / 1 m)^2
               + w_u mean_t ((du_steer,t / 0.01 rad)^2 + (du_accel,t / 1 m/s^2)^2)
               - w_p (s_H - s_0) / (H dt v_ref(s_0)) ]

(e = ey - ey_ref(s) the tracking error, du the change of command per step,
the last term the progress relative to the reference speed). Gradients are
clipped by global norm; a non-finite gradient (a contact gone wrong) is
replaced by zero for that step and counted, so nothing NaN reaches the weights.

Q/R parameterisation: per speed band k (bands of ``band_edges_mps``),
``Q_k = diag(exp(a_k))``, ``R(v) = R_0(v) exp(c_k)``, with ``a`` started at
``log(max(q_0, 1e-4))`` and ``c`` at 0, so the start is the hand-tuned
controller (up to the 1e-4 floor on its zero weights). The gains are
rebuilt from (Q, R) by :func:`jaxrace.control.lqr.build_gain_schedule` in
every step, so the gradient goes through the DARE's implicit VJP.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import optax
from flax import nnx, struct

from jaxrace.config import integer, number
from jaxrace.control.forward import ForwardConfig, make_forward_controller
from jaxrace.control.laps import LapConfig, start_states
from jaxrace.errors import JaxraceError
from jaxrace.learn.trainer import MetricsLog
from jaxrace.models.rcp import split_model
from jaxrace.policies.rcp import Policy, make_reference, policy_controls, residual_fn, save_policy
from jaxrace.progress import bar as progress_bar
from jaxrace.race.rollout import params_axes
from jaxrace.race.state import RaceConfig
from jaxrace.race.step import race_step
from jaxrace.track.frenet import interp_periodic
from jaxrace.track.track import Track
from jaxrace.vehicle.dynamics import Controls
from jaxrace.vehicle.params import VehicleParams, av21

STEER_SCALE = 0.01  # rad per step, smoothness normalisation
ACCEL_SCALE = 1.0  # m/s^2 per step
Q_FLOOR = 1e-4


@dataclasses.dataclass(frozen=True)
class ObjectiveConfig:
    """The closed-loop objective (static).

    Attributes:
      reference: ``"raceline"`` or ``"centerline"``.
      num_rollouts: B, cars per gradient step.
      warmup: steps run without gradient before the differentiated part.
      horizon: H, steps back-propagated through (truncation).
      track_weight: w_e, per m^2.
      smooth_weight: w_u.
      progress_weight: w_p.
      start: start-state distribution (its num_laps is ignored; B is used).
      race: race settings (walls on: contacts must not give NaN).
    """

    reference: str = "raceline"
    num_rollouts: int = 8
    warmup: int = 50
    horizon: int = 100
    track_weight: float = 4.0
    smooth_weight: float = 0.01
    progress_weight: float = 0.5
    start: LapConfig = LapConfig()
    race: RaceConfig = RaceConfig()

    def __post_init__(self):
        for name in ("num_rollouts", "horizon"):
            integer(f"ObjectiveConfig.{name}", getattr(self, name))
        integer("ObjectiveConfig.warmup", self.warmup, 0)
        for name in ("track_weight", "smooth_weight", "progress_weight"):
            number(f"ObjectiveConfig.{name}", getattr(self, name), 0)


@dataclasses.dataclass(frozen=True)
class FinetuneConfig:
    """Closed-loop optimisation settings.

    Attributes:
      objective: what is minimised.
      steps: gradient steps.
      lr: Adam learning rate of the residual's weights.
      qr_lr: Adam learning rate of the Q/R log-weights (they need steps of
        several per cent to matter).
      clip_norm: global gradient norm clip.
      seed: start states of step n are drawn from fold_in(PRNGKey(seed), n).
      band_edges_mps: speed band edges for Q/R, m/s.
      log_every: metrics line every this many steps.
    """

    objective: ObjectiveConfig = ObjectiveConfig()
    steps: int = 20
    lr: float = 3e-4
    qr_lr: float = 0.05
    clip_norm: float = 1.0
    seed: int = 0
    band_edges_mps: tuple[float, ...] = (40.0, 70.0)
    log_every: int = 5

    def __post_init__(self):
        integer("FinetuneConfig.steps", self.steps)
        if not self.lr > 0 or not self.qr_lr > 0 or not self.clip_norm > 0:
            raise JaxraceError("FinetuneConfig.lr, qr_lr and clip_norm must be positive")
        edges = tuple(float(e) for e in self.band_edges_mps)
        if any(b <= a for a, b in zip(edges, edges[1:])):
            raise JaxraceError(f"FinetuneConfig.band_edges_mps must be increasing, got {self.band_edges_mps!r}")
        object.__setattr__(self, "band_edges_mps", edges)


# ---------------------------------------------------------------------------
# Q/R per speed band.


@struct.dataclass
class QRParams:
    """Learnable LQR weights per speed band (K bands).

    Attributes:
      log_q: (K, 5) log of the diagonal of Q.
      log_r_scale: (K,) log of the factor on the hand-tuned R schedule.
    """

    log_q: jnp.ndarray
    log_r_scale: jnp.ndarray


def band_index(speeds, edges) -> np.ndarray:
    """(S,) band of each grid speed: 0 below edges[0], ..., K-1 above edges[-1]."""
    return np.searchsorted(np.asarray(edges, np.float64), np.asarray(speeds, np.float64), side="right")


def init_qr(config: ForwardConfig = ForwardConfig(), edges=(40.0, 70.0)) -> QRParams:
    """The hand-tuned weights as band parameters (zero weights floored at 1e-4)."""
    diag = tuple(config.q) + ((config.q_steer,) if config.steer_lag else ())
    log_q = np.log(np.maximum(np.asarray(diag, np.float64), Q_FLOOR))
    k = len(edges) + 1
    return QRParams(log_q=jnp.asarray(np.tile(log_q, (k, 1)), jnp.float32), log_r_scale=jnp.zeros(k, jnp.float32))


def qr_matrices(qr: QRParams, config: ForwardConfig = ForwardConfig(), edges=(40.0, 70.0)):
    """(Q (S, n, n), R (S,)) on the forward controller's speed grid (differentiable)."""
    speeds = np.asarray(config.speeds, np.float64)
    band = band_index(speeds, edges)
    q = jax.vmap(jnp.diag)(jnp.exp(qr.log_q[band]))
    r0 = config.r * np.maximum(speeds / config.r_ref_speed, 1.0) ** config.r_growth
    r = jnp.asarray(r0, jnp.float32) * jnp.exp(qr.log_r_scale[band])
    return q, r


# ---------------------------------------------------------------------------
# The objective.


@struct.dataclass
class _Carry:
    race: object
    prev: Controls
    cost: jnp.ndarray


def closed_loop_objective(track: Track, ref, vehicle: VehicleParams, make_policy, objective: ObjectiveConfig,
                          fconfig: ForwardConfig = ForwardConfig()):
    """``J(theta, key) -> (loss, aux)``: the objective of the module docstring.

    Args:
      make_policy: ``theta[, switches] -> (residual_fn or None, ForwardController)``
        (traced: it may build the gains from theta through the DARE).

    Returns:
      ``objective_fn(theta, key, switches=None)``; aux holds the RMS
      tracking error (m) and the progress ratio of the differentiated part.
    """
    cfg = objective
    start_cfg = dataclasses.replace(cfg.start, num_laps=cfg.num_rollouts)
    dt = cfg.race.dt

    def act(residual, ctrl, p, race):
        one = lambda veh, car, s, ey, epsi: policy_controls(  # noqa: E731
            residual, ctrl, fconfig, veh, p.track, ref, car, s, ey, epsi)
        return jax.vmap(one)(p.vehicle, race.cars, race.s, race.ey, race.epsi)

    def one_car(residual, ctrl, p, st):
        def warm(race, _):
            return race_step(p, race, act(residual, ctrl, p, race), cfg.race)[0], None

        if cfg.warmup:
            st, _ = jax.lax.scan(warm, st, None, length=cfg.warmup)
            st = jax.lax.stop_gradient(st)
        s0 = st.s
        v0 = interp_periodic(p.track, ref.v, s0)
        first = act(residual, ctrl, p, st)

        def body(carry: _Carry, _):
            race = carry.race
            u = act(residual, ctrl, p, race)
            e = race.ey - interp_periodic(p.track, ref.ey, race.s)
            du_s = (u.steer - carry.prev.steer) / STEER_SCALE
            du_a = (u.accel - carry.prev.accel) / ACCEL_SCALE
            c = cfg.track_weight * e * e + cfg.smooth_weight * (du_s * du_s + du_a * du_a)
            new, _ = race_step(p, race, u, cfg.race)
            return _Carry(race=new, prev=u, cost=carry.cost + c), e * e

        carry, e2 = jax.lax.scan(body, _Carry(race=st, prev=first, cost=jnp.zeros_like(s0)), None,
                                 length=cfg.horizon)
        progress = (carry.race.s - s0) / (cfg.horizon * dt * jnp.maximum(v0, 1.0))
        loss = carry.cost / cfg.horizon - cfg.progress_weight * progress
        return loss[0], (jnp.sqrt(jnp.mean(e2)), progress[0])

    def objective_fn(theta, key, switches=None):
        params, state = start_states(key, track, ref, vehicle, start_cfg)
        residual, ctrl = make_policy(theta) if switches is None else make_policy(theta, switches)
        loss, (rms, progress) = jax.vmap(lambda p, s: one_car(residual, ctrl, p, s),
                                         in_axes=(params_axes(params), 0))(params, state)
        return jnp.mean(loss), {"rms_error_m": jnp.mean(rms), "progress": jnp.mean(progress)}

    return objective_fn


class ClosedLoop:
    """The closed-loop learners, sharing one compiled gradient step.

    ``theta = {"res": residual Param state, "qr": QRParams}``; traced
    switches choose what a run uses and learns (``use_res``: the residual is
    applied; ``res_grad`` / ``qr_grad``: the group is updated), so fine-tuning
    the residual, learning Q/R alone and learning Q/R with the residual all
    run the same compiled step (compiling the simulator's gradient is the
    slow part on a CPU). The gains are always rebuilt from ``theta["qr"]``
    through the DARE; at ``init_qr`` they are the hand-tuned ones up to the
    1e-4 floor on the zero weights.

    Args:
      track: the track.
      model: a residual model (its graph and normalisation statistics are
        shared by every run; only its Param state is learned).
      config: optimisation settings.
      vehicle: car parameters (AV-21 defaults).
      fconfig: the forward controller's tuning.
    """

    def __init__(self, track: Track, model, config: FinetuneConfig = FinetuneConfig(), *,
                 vehicle: VehicleParams | None = None, fconfig: ForwardConfig = ForwardConfig()):
        if not fconfig.steer_lag:
            raise JaxraceError("closed-loop learning expects the steering-lag (5-state) forward controller")
        self.track, self.config, self.fconfig = track, config, fconfig
        self.vehicle = av21() if vehicle is None else vehicle
        self.ref = make_reference(track, config.objective.reference, self.vehicle)
        self.graphdef, self.params0, self.stats = split_model(model)
        edges = config.band_edges_mps
        veh, graphdef, stats = self.vehicle, self.graphdef, self.stats

        def make_policy(theta, switches):
            q, r = qr_matrices(theta["qr"], fconfig, edges)
            ctrl = make_forward_controller(veh, fconfig, q=q, r=r)
            base = residual_fn(graphdef, theta["res"], stats)
            return (lambda x: switches["use_res"] * base(x)), ctrl

        self.objective = closed_loop_objective(track, self.ref, veh, make_policy, config.objective, fconfig)
        labels = lambda t: {"res": jax.tree.map(lambda _: "res", t["res"]),  # noqa: E731
                            "qr": jax.tree.map(lambda _: "qr", t["qr"])}
        self.opt = optax.chain(optax.clip_by_global_norm(config.clip_norm),
                               optax.multi_transform({"res": optax.adam(config.lr), "qr": optax.adam(config.qr_lr)},
                                                     labels))
        opt = self.opt

        def step(theta, opt_state, key, switches):
            (loss, aux), grads = jax.value_and_grad(self.objective, has_aux=True)(theta, key, switches)
            grads = {"res": jax.tree.map(lambda g: g * switches["res_grad"], grads["res"]),
                     "qr": jax.tree.map(lambda g: g * switches["qr_grad"], grads["qr"])}
            finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(g)) for g in jax.tree_util.tree_leaves(grads)]))
            # A non-finite gradient (a contact gone wrong) is dropped, never applied.
            grads = jax.tree.map(lambda g: jnp.where(finite, g, 0.0), grads)
            gnorm = optax.tree.norm(grads)
            updates, opt_state = opt.update(grads, opt_state, theta)
            return optax.apply_updates(theta, updates), opt_state, loss, aux, gnorm, finite

        self._step = jax.jit(step)

    def theta(self, policy: Policy | None = None, qr: QRParams | None = None) -> dict:
        """Initial theta: the policy's residual (zeros if none) and Q/R bands (hand-tuned if None)."""
        if policy is not None and policy.model is not None:
            res = split_model(policy.model)[1]
        else:
            res = jax.tree.map(jnp.zeros_like, self.params0)
        qr = init_qr(self.fconfig, self.config.band_edges_mps) if qr is None else qr
        # A pure-array pytree with fixed dtypes, so every run hits the one compiled step.
        return {"res": jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), res), "qr": qr}

    def run(self, theta: dict, *, use_res: bool, res_grad: bool, qr_grad: bool, run_dir: str | None = None,
            desc: str = "closed loop", progress: bool = True):
        """Adam on the objective; returns (theta, history)."""
        cfg = self.config
        f = lambda b: jnp.asarray(1.0 if b else 0.0, jnp.float32)  # noqa: E731
        switches = {"use_res": f(use_res), "res_grad": f(res_grad), "qr_grad": f(qr_grad)}
        opt_state = self.opt.init(theta)
        log = None
        if run_dir:
            os.makedirs(run_dir, exist_ok=True)
            log = MetricsLog(os.path.join(run_dir, "metrics.jsonl"))
            log.truncate(-1)
        bar = progress_bar(cfg.steps, desc, enabled=progress)
        base = jr.PRNGKey(cfg.seed)
        history, t0 = [], time.perf_counter()
        for n in range(cfg.steps):
            theta, opt_state, loss, aux, gnorm, finite = self._step(theta, opt_state, jr.fold_in(base, n), switches)
            bar.update(1)
            if (n + 1) % cfg.log_every == 0 or n + 1 == cfg.steps or n == 0:
                rec = {"step": n + 1, "loss": float(loss), "grad_norm": float(gnorm), "finite": bool(finite),
                       **{k: float(v) for k, v in aux.items()}, "elapsed_s": round(time.perf_counter() - t0, 2)}
                history.append(rec)
                if log:
                    log.write(rec)
                bar.set_postfix(loss=f"{rec['loss']:.4g}")
        bar.close()
        if log:
            log.close()
        return theta, history

    def evaluate(self, theta: dict, key, *, use_res: bool) -> tuple[float, dict]:
        """The objective (no update) at theta for one batch of starts."""
        f = jnp.asarray(1.0 if use_res else 0.0, jnp.float32)
        loss, aux = jax.jit(self.objective)(theta, key, {"use_res": f, "res_grad": f, "qr_grad": f})
        return float(loss), {k: float(v) for k, v in aux.items()}

    def _policy(self, theta, use_res: bool) -> Policy:
        q, r = qr_matrices(theta["qr"], self.fconfig, self.config.band_edges_mps)
        model = nnx.merge(self.graphdef, theta["res"], self.stats) if use_res else None
        return Policy(model=model, q=q, r=r)

    def finetune_residual(self, policy: Policy, *, run_dir: str | None = None, progress: bool = True):
        """Fine-tunes ``policy.model`` (Q/R held at the hand-tuned bands).

        Returns:
          (policy with the fine-tuned model and the Q/R it was tuned with, history);
          saved to ``run_dir/policy`` when given.
        """
        if policy.model is None:
            raise JaxraceError("fine-tuning needs a policy with a residual model")
        theta, hist = self.run(self.theta(policy), use_res=True, res_grad=True, qr_grad=False, run_dir=run_dir,
                               desc="finetune rcp", progress=progress)
        out = self._policy(theta, True)
        if run_dir:
            save_policy(os.path.join(run_dir, "policy"), out, {"trained": "closed-loop fine-tuned residual"})
        return out, hist

    def learn_qr(self, policy: Policy | None = None, *, run_dir: str | None = None, progress: bool = True):
        """Learns Q/R per speed band through the DARE; ``policy.model`` (if any) is applied, frozen.

        Returns:
          (policy with the learned Q (S, 5, 5) and R (S,), history, the band parameters).
        """
        use_res = policy is not None and policy.model is not None
        theta, hist = self.run(self.theta(policy), use_res=use_res, res_grad=False, qr_grad=True, run_dir=run_dir,
                               desc="learn Q/R" + (" + rcp" if use_res else ""), progress=progress)
        out = self._policy(theta, use_res)
        qr = theta["qr"]
        if run_dir:
            info = {"band_edges_mps": list(self.config.band_edges_mps),
                    "q_diag": np.exp(np.asarray(qr.log_q)).round(6).tolist(),
                    "r_scale": np.exp(np.asarray(qr.log_r_scale)).round(6).tolist()}
            save_policy(os.path.join(run_dir, "policy"), out, {"trained": "learned Q/R", **info})
            with open(os.path.join(run_dir, "qr.json"), "w") as f:
                json.dump(info, f, indent=1)
        return out, hist, qr
