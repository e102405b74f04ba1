"""Residual control policy: model, loss, sample selection, training, and gradients.

The closed-loop gradient test differentiates a few steps of the simulator in
x64 on a smooth case (one car in mid-track, walls and collisions off) and
compares with central finite differences.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest
from flax import nnx

from jaxrace.control.forward import (
    RCP_LOOKAHEADS_M,
    ForwardConfig,
    forward_commands,
    forward_control,
    make_forward_controller,
    raceline_reference,
)
from jaxrace.control.lqr import build_gain_schedule
from jaxrace.data import features as Fe
from jaxrace.drivers.registry import make_driver, names
from jaxrace.errors import JaxraceError
from jaxrace.learn import finetune as FT
from jaxrace.learn import rcp as L
from jaxrace.models import rcp as M
from jaxrace.policies import rcp as D
from jaxrace.race.grid import init_state, race_params
from jaxrace.race.state import RaceConfig, WallConfig
from jaxrace.race.step import race_step
from jaxrace.race.tracks import race_track
from jaxrace.track.frenet import from_frenet, interp_periodic
from jaxrace.vehicle.dynamics import CarState
from jaxrace.vehicle.params import av21, cornering_stiffness


@pytest.fixture(scope="module")
def track():
    return race_track("lvms")


@pytest.fixture(scope="module")
def fwd(track):
    cfg = ForwardConfig()
    return make_forward_controller(av21(), cfg), cfg, raceline_reference(track)


def _states(track, ref, n, key):
    """Random car states near the race line: (CarState (n,), s, ey, epsi)."""
    k = jr.split(key, 6)
    s = jr.uniform(k[0], (n,)) * track.length
    ey = interp_periodic(track, ref.ey, s) + jr.uniform(k[1], (n,), minval=-1.0, maxval=1.0)
    epsi = jr.uniform(k[2], (n,), minval=-0.05, maxval=0.05)
    vx = jr.uniform(k[3], (n,), minval=30.0, maxval=85.0)
    vy = jr.uniform(k[4], (n,), minval=-0.3, maxval=0.3)
    steer = jr.uniform(k[5], (n,), minval=-0.02, maxval=0.02)
    xy, head = jax.vmap(from_frenet, in_axes=(None, 0, 0))(track, s, ey)
    car = CarState(x=xy[:, 0], y=xy[:, 1], yaw=head + epsi, vx=vx, vy=vy, r=0.1 * vy, steer=steer,
                   ax=jnp.zeros(n))
    return car, s, ey, epsi


def _random_model(seed=1, scale=0.3):
    """A model with a non-zero output layer and non-trivial statistics."""
    model = M.make_rcp_model(M.RCPModelConfig(hidden=(16, 16)), seed)
    model.out.kernel[...] = scale * jr.normal(jr.PRNGKey(seed), model.out.kernel[...].shape)
    model.out.bias[...] = jnp.asarray([0.1, -0.2])
    model.set_normalization(np.linspace(-1, 1, 8), np.linspace(0.5, 2, 8), np.asarray([0.02, 3.0]))
    return model


# ---------------------------------------------------------------------------
# Model and driver.


def test_zero_residual_is_exactly_the_forward_controller(track, fwd):
    ctrl, cfg, ref = fwd
    car, s, ey, epsi = _states(track, ref, 16, jr.PRNGKey(0))
    model = M.make_rcp_model()  # zero-initialised output layer
    assert float(jnp.max(jnp.abs(model(jnp.ones((3, 8)))))) == 0.0
    res = D.residual_fn(*M.split_model(model))
    veh = av21()
    # Eager (op by op): two separately compiled programs may fuse differently and differ in the last bit.
    with_res = jax.vmap(lambda c, a, b, e: D.policy_controls(res, ctrl, cfg, veh, track, ref, c, a, b, e))
    alone = jax.vmap(lambda c, a, b, e: forward_control(ctrl, cfg, veh, track, ref, c, a, b, e))
    u1, u0 = with_res(car, s, ey, epsi), alone(car, s, ey, epsi)
    np.testing.assert_array_equal(np.asarray(u1.steer), np.asarray(u0.steer))
    np.testing.assert_array_equal(np.asarray(u1.accel), np.asarray(u0.accel))
    # A non-zero residual adds exactly its output.
    model2 = _random_model()
    res2 = D.residual_fn(*M.split_model(model2))
    u2 = jax.vmap(lambda c, a, b, e: D.policy_controls(res2, ctrl, cfg, veh, track, ref, c, a, b, e))(car, s, ey, epsi)
    x, _ = jax.vmap(lambda c, a, b, e: D.rcp_inputs(ctrl, cfg, veh, track, ref, c, a, b, e))(car, s, ey, epsi)
    delta = np.asarray(model2(x))
    np.testing.assert_allclose(np.asarray(u2.steer) - np.asarray(u0.steer), delta[:, 0], atol=1e-6)
    np.testing.assert_allclose(np.asarray(u2.accel) - np.asarray(u0.accel), delta[:, 1], atol=1e-5)


def test_inputs_match_the_dataset_features(track, fwd):
    """rcp_inputs on the race line equals what generate logs (offset 0) passed through rcp_features."""
    ctrl, cfg, ref = fwd
    car, s, ey, epsi = _states(track, ref, 32, jr.PRNGKey(1))
    veh = av21()
    steer, accel = jax.vmap(lambda c, a, b, e: forward_commands(
        ctrl, cfg, veh, track, ref, c, a, b, e, RCP_LOOKAHEADS_M, 0.0))(car, s, ey, epsi)
    rcp = jnp.concatenate([ey[:, None], car.steer[:, None], steer, accel[:, None], jnp.zeros((32, 2))], axis=1)
    pose = jnp.stack([car.x, car.y, car.yaw, car.vx, jnp.ones(32)], axis=-1)
    race = Fe.RaceArrays(pose=pose[None], s=s[None], rcp=rcp[None])
    _, feats = Fe.batch_features(Fe.FeatureConfig(), track, race, np.zeros(32, np.int32), np.arange(32), kind="rcp")
    x, f = jax.vmap(lambda c, a, b, e: D.rcp_inputs(ctrl, cfg, veh, track, ref, c, a, b, e))(car, s, ey, epsi)
    np.testing.assert_allclose(np.asarray(x), np.asarray(feats.inputs), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(f), np.asarray(feats.forward), rtol=1e-6, atol=1e-6)


def test_model_round_trip_and_errors(tmp_path):
    model = _random_model()
    D.save_policy(str(tmp_path / "p"), D.Policy(model=model, q=jnp.eye(5)[None].repeat(19, 0), r=jnp.ones(19)))
    back = D.load_policy(str(tmp_path / "p"))
    x = jr.normal(jr.PRNGKey(3), (5, 8))
    np.testing.assert_array_equal(np.asarray(back.model(x)), np.asarray(model(x)))
    np.testing.assert_array_equal(np.asarray(back.model.in_std[...]), np.asarray(model.in_std[...]))
    assert back.q.shape == (19, 5, 5) and back.r.shape == (19,)
    with pytest.raises(JaxraceError, match="not an RCP policy folder"):
        D.load_policy(str(tmp_path))
    with pytest.raises(JaxraceError, match="hidden"):
        M.RCPModelConfig(hidden=(0,))
    with pytest.raises(JaxraceError, match="steer_weight"):
        L.RCPConfig(steer_weight=1.5)
    assert "rcp" in names()
    with pytest.raises(JaxraceError, match="checkpoint"):
        make_driver("rcp", race_track("lvms"))


# ---------------------------------------------------------------------------
# Loss, samples, training.


def test_loss_equals_its_definition():
    model = _random_model(seed=2)
    k = jr.split(jr.PRNGKey(4), 3)
    x = jr.normal(k[0], (40, 8))
    f = jr.normal(k[1], (40, 2)) * jnp.asarray([0.05, 4.0])
    e = jr.normal(k[2], (40, 2)) * jnp.asarray([0.05, 4.0])
    lam = 0.3
    loss, aux = L.rcp_loss(model, x, f, e, lam)
    res = np.asarray(model(x), np.float64)
    sig = np.asarray(model.out_scale[...], np.float64)
    f, e = np.asarray(f, np.float64), np.asarray(e, np.float64)
    want = (lam * np.mean(((res[:, 0] + f[:, 0] - e[:, 0]) / sig[0]) ** 2)
            + (1 - lam) * np.mean(((res[:, 1] + f[:, 1] - e[:, 1]) / sig[1]) ** 2))
    np.testing.assert_allclose(float(loss), want, rtol=1e-5)
    np.testing.assert_allclose(lam * float(aux["steer_mse"]) + (1 - lam) * float(aux["accel_mse"]), want, rtol=1e-5)


def _synthetic_race(track, ref, fwd, offsets, tactic):
    """Records of one race of 2 far-apart cars on the race line, logged as generate does."""
    ctrl, cfg, _ = fwd
    veh = av21()
    t_len = offsets.shape[0]
    s = jnp.asarray([[100.0 + 0.8 * t, 900.0 + 0.8 * t] for t in range(t_len)], jnp.float32)
    ey = interp_periodic(track, ref.ey, s) + 0.2
    xy, head = jax.vmap(jax.vmap(from_frenet, in_axes=(None, 0, 0)), in_axes=(None, 0, 0))(track, s, ey)
    rec = {"x": xy[..., 0], "y": xy[..., 1], "yaw": head, "vx": jnp.full(s.shape, 70.0), "vy": jnp.zeros(s.shape),
           "r": jnp.zeros(s.shape), "steer": jnp.full(s.shape, 0.01), "ax": jnp.zeros(s.shape), "s": s, "ey": ey,
           "epsi": jnp.zeros(s.shape)}
    car = CarState(*(rec[f] for f in ("x", "y", "yaw", "vx", "vy", "r", "steer", "ax")))
    one = lambda c, a, b, e, o: forward_commands(ctrl, cfg, veh, track, ref, c, a, b, e, RCP_LOOKAHEADS_M, o)  # noqa: E731
    steer, accel = jax.vmap(jax.vmap(one))(car, s, ey, rec["epsi"], jnp.asarray(offsets))
    rec = {k: np.asarray(v) for k, v in rec.items()}
    rec.update(fwd_steer=np.asarray(steer), fwd_accel=np.asarray(accel), steer_cmd=np.asarray(steer[..., 1]) + 0.01,
               accel_cmd=np.asarray(accel) - 1.0, active=np.ones(s.shape, np.uint8), tactic=tactic.astype(np.int8))
    return rec


def test_samples_keep_only_the_race_line_lane(track, fwd):
    ref = fwd[2]
    offsets = np.zeros((12, 2), np.float32)
    offsets[6:, 0] = 1.5  # car 0 moves to a lane 1.5 m off the race line
    tactic = np.zeros((12, 2), np.int8)
    tactic[:3, 1] = 1  # car 1 drafts at first
    rec = _synthetic_race(track, ref, fwd, offsets, tactic)
    smp, counts = L.race_samples(track, rec, L.RCPConfig(max_offset_m=0.3))
    assert counts == {"active": 24, "kept": 6 + 9}
    np.testing.assert_allclose(smp.expert - smp.forward, np.tile([[0.01, -1.0]], (15, 1)), atol=1e-5)
    every, _ = L.race_samples(track, rec, L.RCPConfig(max_offset_m=None, follow_only=False, solo_radius_m=0.0))
    assert len(every) == 24


def test_tiny_training_run_reduces_the_loss(tmp_path):
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2048, 8)).astype(np.float32)
    f = rng.normal(size=(2048, 2)).astype(np.float32)
    target = np.stack([0.03 * np.tanh(x[:, 0] - x[:, 3]), 2.0 * x[:, 1] * x[:, 2] + 1.0], axis=1).astype(np.float32)
    smp = L.RCPSamples(inputs=x, forward=f, expert=f + target)
    cfg = L.RCPConfig(model=M.RCPModelConfig(hidden=(32, 32)), steps=200, batch_size=128, lr=1e-2, eval_every=200,
                      log_every=50, steps_per_call=10, warmup_steps=10, input_noise=0.2)
    model, result = L.train_rcp(smp, str(tmp_path / "run"), cfg, val=smp, progress=False)
    train = [h for h in result.history if h.get("split") != "val"]
    val = [h for h in result.history if h.get("split") == "val"]
    assert train[-1]["loss"] < 0.3 * train[0]["loss"]
    assert val[-1]["loss"] < 0.3  # zero residual has normalised loss 1 (targets normalised by their RMS)
    back = D.load_policy(str(tmp_path / "run" / "policy"))
    np.testing.assert_allclose(np.asarray(back.model(x[:8])), np.asarray(model(x[:8])), rtol=1e-6)


# ---------------------------------------------------------------------------
# Gradients.


def test_gains_are_differentiable_in_the_band_weights():
    fc = ForwardConfig()
    veh = av21()
    cf, cr = cornering_stiffness(veh)
    edges = (40.0, 70.0)
    w = jnp.linspace(0.5, 1.5, 19)

    def gains_of(qr):
        q, r = FT.qr_matrices(qr, fc, edges)
        sched = build_gain_schedule(jnp.asarray(fc.speeds), q, r, 0.01, veh.mass, veh.lf, veh.lr, veh.iz, cf, cr,
                                    steer_tau=veh.steer_tau)
        return jnp.sum(w[:, None] * sched.gains)

    with jax.enable_x64(True):
        qr0 = FT.init_qr(fc, edges)
        qr = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64) + 0.1, qr0)
        g = jax.grad(gains_of)(qr)
        assert all(np.all(np.isfinite(np.asarray(a))) for a in jax.tree_util.tree_leaves(g))
        assert float(jnp.max(jnp.abs(g.log_r_scale))) > 0 and float(jnp.max(jnp.abs(g.log_q[:, 0]))) > 0
        rng = np.random.default_rng(0)
        d = FT.QRParams(log_q=jnp.asarray(rng.normal(size=qr.log_q.shape)),
                        log_r_scale=jnp.asarray(rng.normal(size=qr.log_r_scale.shape)))
        eps = 1e-5
        plus = gains_of(jax.tree.map(lambda a, b: a + eps * b, qr, d))
        minus = gains_of(jax.tree.map(lambda a, b: a - eps * b, qr, d))
        fd = (plus - minus) / (2 * eps)
        ad = sum(jnp.vdot(a, b) for a, b in zip(jax.tree_util.tree_leaves(g), jax.tree_util.tree_leaves(d)))
        np.testing.assert_allclose(float(ad), float(fd), rtol=1e-5)
    # At init the gains are the hand-tuned ones up to the 1e-4 floor on the zero weights.
    q, r = FT.qr_matrices(FT.init_qr(fc, edges), fc, edges)
    k_learn = build_gain_schedule(jnp.asarray(fc.speeds), q, r, 0.01, veh.mass, veh.lf, veh.lr, veh.iz, cf, cr,
                                  steer_tau=veh.steer_tau).gains
    k_hand = make_forward_controller(veh, fc).schedule.gains
    np.testing.assert_allclose(np.asarray(k_learn), np.asarray(k_hand), rtol=2e-2, atol=1e-4)


def test_rollout_gradient_matches_finite_differences(track):
    """d J / d (residual weights) through 20 simulator steps, smooth case (no walls, no contact).

    The race step computes in float32, so J must respond to the weights
    well above float32 rounding: it sums the yaw rate and the lateral offset,
    which answer a steering change within a step, rather than a squared
    tracking error that over 0.2 s moves by less than its own rounding. The
    car starts on the race line of a straight, below every actuator limit
    (a rate-limited steering ramp would put a kink inside the difference).
    """
    config = RaceConfig(walls=WallConfig(enabled=False))
    num_steps = 20
    veh = av21()
    fc = ForwardConfig()
    ctrl = make_forward_controller(veh, fc)
    ref = raceline_reference(track)
    model = _random_model(seed=5, scale=0.05)
    graphdef, params, stats = M.split_model(model)
    p = race_params(track, veh, 1)
    s0 = jnp.asarray([1150.0])  # the back straight: no steering rate limit or grip limit is reached
    st = init_state(p, s0, interp_periodic(track, ref.ey, s0), jnp.asarray([70.0]), jnp.ones(1, bool))

    def objective(theta):
        res = D.residual_fn(graphdef, theta, stats)

        def body(race, _):
            u = jax.vmap(lambda v, c, s, ey, epsi: D.policy_controls(res, ctrl, fc, v, track, ref, c, s, ey, epsi))(
                p.vehicle, race.cars, race.s, race.ey, race.epsi)
            new, _ = race_step(p, race, u, config)
            e = new.ey - interp_periodic(track, ref.ey, new.s)
            return new, 10.0 * jnp.sum(new.cars.r) + jnp.sum(e)

        _, cost = jax.lax.scan(body, st, None, length=num_steps)
        return jnp.sum(cost)

    value_and_grad = jax.jit(jax.value_and_grad(objective))
    j0, g = value_and_grad(params)
    leaves = jax.tree_util.tree_leaves(g)
    assert np.isfinite(float(j0)) and all(np.all(np.isfinite(np.asarray(a))) for a in leaves)
    rng = np.random.default_rng(1)
    d = jax.tree.map(lambda a: jnp.asarray(rng.normal(size=a.shape), jnp.float32), params)
    ad = float(sum(jnp.vdot(a, b) for a, b in zip(leaves, jax.tree_util.tree_leaves(d))))
    assert abs(ad) > 1e-5
    # central differences converge to the gradient as eps falls (3e-2: -8.7, 1e-2: -15.5, 3e-3: -17.4,
    # 1e-3: -17.5 against -17.7); below 1e-3 float32 rounding takes over
    eps = 3e-3  # the same compiled function gives the values (compiling the gradient is the slow part)
    plus = value_and_grad(jax.tree.map(lambda a, b: a + eps * b, params, d))[0]
    minus = value_and_grad(jax.tree.map(lambda a, b: a - eps * b, params, d))[0]
    fd = float((plus - minus) / (2 * eps))
    np.testing.assert_allclose(ad, fd, rtol=3e-2)
