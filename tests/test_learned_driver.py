"""The learned closed-loop driver: planned references, the planning rate, batching, registry options."""

import functools

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

from jaxrace.control.forward import forward_driver, raceline_reference
from jaxrace.data.features import FeatureConfig, RaceArrays, tpp_features
from jaxrace.drivers.registry import make_driver
from jaxrace.errors import JaxraceError
from jaxrace.models.baselines import BCConfig
from jaxrace.models.mobilenet import MobileNetConfig
from jaxrace.models.planner import ConstantVelocity
from jaxrace.models.registry import make_planner, save_planner
from jaxrace.policies.learned import (
    FOLLOW_GAIN,
    FOLLOW_GAP_M,
    FOLLOW_GAP_S,
    FOLLOW_SPEED_GAIN,
    following_accel_cap,
    hold_line,
    is_defending,
    learned_from_options,
    load_planner_checkpoint,
    plan_reference,
    planner_driver,
    planner_function,
    reference_from_offsets,
)
from jaxrace.race.grid import init_state, race_batch, race_params, rolling_grid
from jaxrace.race.rollout import batched_rollout, params_axes, rollout
from jaxrace.race.tracks import race_track
from jaxrace.vehicle.params import av21, resistance_accel

FC = FeatureConfig(past_s=0.1, past_interval_s=0.02, ahead_m=60.0, ahead_step_m=2.0, horizons_s=(0.5,),
                   future_rate_hz=10.0)


class RaceLinePlanner:
    """Scripted planner: the race line ahead (from the env features) at the current speed."""

    def __init__(self, feature_config):
        self.feature_config = feature_config

    def plan(self, f):
        cfg = self.feature_config
        t = jnp.arange(1, cfg.num_future + 1, dtype=jnp.float32) / cfg.future_rate_hz
        line = f.env[..., 0:2]  # (B, A, 2) race line ahead, ego frame
        pts = jnp.concatenate([jnp.zeros_like(line[:, :1]), line], axis=1)
        arc = jnp.concatenate([jnp.zeros_like(line[:, :1, 0]),
                               jnp.cumsum(jnp.linalg.norm(jnp.diff(pts, axis=1), axis=-1), axis=1)], axis=1)
        at = lambda d, a, p: jnp.stack([jnp.interp(d, a, p[:, 0]), jnp.interp(d, a, p[:, 1])], -1)  # noqa: E731
        return jax.vmap(at)(f.speed[:, None] * t, arc, pts)  # at the current speed along the line

    def log_prob(self, f):
        return None


@pytest.fixture(scope="module")
def track():
    return race_track("lvms")


def _solo(track):
    params = race_params(track, av21(), 1)
    return params, rolling_grid(params, 1, 1, 60.0)


@pytest.fixture(scope="module")
def laps(track):
    """One lap and a bit of a solo car: forward controller vs the learned driver on a race-line plan."""
    params, state = _solo(track)
    steps = 3400
    rec = lambda r: (r.s, r.ey, r.vx, r.laps)  # noqa: E731
    run = jax.jit(functools.partial(rollout, num_steps=steps, record=rec), static_argnames=("driver",))
    out = {}
    fwd = forward_driver(track)
    out["forward"] = run(params, state, fwd, fwd.init(None, params, state), jr.PRNGKey(0))
    drv = planner_driver(track, RaceLinePlanner(FC), speed="profile", plan_every_steps=10)
    out["learned"] = run(params, state, drv, drv.init(None, params, state), jr.PRNGKey(0))
    return out


def test_race_line_plan_laps_like_the_forward_controller(track, laps):
    (_, (s_f, ey_f, v_f, lap_f)), (carry, (s_l, ey_l, v_l, lap_l)) = laps["forward"], laps["learned"]
    s_f, s_l = np.asarray(s_f[:, 0]), np.asarray(s_l[:, 0])
    assert int(lap_l[-1, 0]) >= 1 and int(lap_f[-1, 0]) >= 1  # a lap completed
    assert abs(s_l[-1] - s_f[-1]) < 0.003 * s_f[-1]  # same distance within 0.3 %
    assert float(np.max(np.abs(np.asarray(ey_l) - np.asarray(ey_f)))) < 0.3  # same line within 30 cm
    lap_time = lambda s: np.searchsorted(s, s[0] + float(track.length)) * 0.01  # noqa: E731
    assert abs(lap_time(s_l) - lap_time(s_f)) < 0.1
    assert int(carry.driver.num_plans[0]) == 340


def test_plan_speed_holds_the_planned_speed(track):
    """speed='plan' takes the planner's timing: a plan at the current speed holds it (the
    race line profile would accelerate to 84 m/s)."""
    params, state = _solo(track)
    drv = planner_driver(track, RaceLinePlanner(FC), speed="plan", plan_every_steps=5)
    carry, vx = jax.jit(functools.partial(rollout, num_steps=300, record=lambda r: r.vx),
                        static_argnames=("driver",))(params, state, drv, drv.init(None, params, state),
                                                     jr.PRNGKey(0))
    v = np.asarray(vx[:, 0])
    assert np.all(np.abs(v - 60.0) < 3.0) and v.max() < 65.0, (v.min(), v.max())  # not the 84 m/s profile
    assert int(carry.driver.num_plans[0]) == 60


@pytest.fixture(scope="module")
def batch(track):
    params, state = race_batch(jr.PRNGKey(0), track, 3, 4, 4, "rolling", rolling_speed=60.0)
    return params, state


def test_plan_rate_and_batched_planner_calls(track, batch):
    """The planner runs every N steps; under vmap over races and cars it runs once per
    planning step for the whole batch (the gated update), not every step."""
    params, state = batch
    calls = []

    class Counting(ConstantVelocity):
        def plan(self, f):
            jax.debug.callback(lambda: calls.append(1))
            return super().plan(f)

    n, steps = 7, 50
    drv = planner_driver(track, Counting(FC), plan_every_steps=n, cars=(0, 2))
    ds = jax.vmap(lambda k, p, s: drv.init(k, p, s), in_axes=(0, params_axes(params), 0))(
        jr.split(jr.PRNGKey(1), 3), params, state)
    carry, _ = batched_rollout(params, state, drv, ds, jr.split(jr.PRNGKey(2), 3), steps, record=lambda r: ())
    jax.block_until_ready(carry)
    expected = -(-steps // n)
    np.testing.assert_array_equal(np.asarray(carry.driver.num_plans), np.full((3, 2), expected))
    np.testing.assert_array_equal(np.asarray(carry.driver.step), np.full(3, steps))
    assert len(calls) == expected
    assert carry.driver.plan.shape == (3, 2, FC.num_future, 2)
    # the driven cars moved forward and other slots got zero commands
    assert np.all(np.asarray(carry.race.s[:, [0, 2]] - state.s[:, [0, 2]]) > 20.0)


def test_jit_vmap_match_single(track, batch):
    params, state = batch
    drv = planner_driver(track, RaceLinePlanner(FC), plan_every_steps=2, cars=1)
    one = lambda i: jax.tree.map(lambda x: x[i], (params.vehicle, params.mu_scale, state))  # noqa: E731
    axes = params_axes(params)
    ds = jax.vmap(lambda p, s: drv.init(None, p, s), in_axes=(axes, 0))(params, state)
    act_b = jax.jit(jax.vmap(drv.act, in_axes=(0, axes, 0, None)))
    act_1 = jax.jit(drv.act)
    u_b, ds_b = act_b(ds, params, state, jr.PRNGKey(0))
    for i in range(3):
        veh, mu, st = one(i)
        p_i = params.replace(vehicle=veh, mu_scale=mu)
        d_i = drv.init(None, p_i, st)
        u_1, ds_1 = act_1(d_i, p_i, st, jr.PRNGKey(0))
        np.testing.assert_allclose(np.asarray(u_1.steer), np.asarray(u_b.steer[i]), atol=1e-6)
        np.testing.assert_allclose(np.asarray(u_1.accel), np.asarray(u_b.accel[i]), atol=1e-4)
        np.testing.assert_allclose(np.asarray(ds_1.plan), np.asarray(ds_b.plan[i]), atol=1e-5)
        assert float(u_1.steer[0]) == 0.0 and float(u_1.accel[0]) == 0.0  # only slot 1 is driven


def test_race_line_plan_gives_the_race_line_reference(track):
    """A plan along the race line maps back onto the race line (offset, slope, curvature)."""
    from jaxrace.track.frenet import from_frenet

    s0 = 500.0
    ey_rl = lambda s: jnp.interp(jnp.mod(s, track.length), jnp.arange(track.num_points) * track.ds,  # noqa: E731
                                 track.raceline_ey)
    pts = jax.vmap(lambda s: from_frenet(track, s, ey_rl(s))[0])(s0 + 8.0 * jnp.arange(6.0))
    (x0, y0), (x1, y1) = pts[0], pts[1]
    yaw = jnp.arctan2(y1 - y0, x1 - x0)
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    d = pts[1:] - pts[0]
    path = jnp.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], -1)
    ref = jax.jit(plan_reference, static_argnames=("speed",))(track, path, jnp.stack([x0, y0, yaw]), s0,
                                                               speed="plan")
    rl = raceline_reference(track)
    i = np.arange(int(s0 / float(track.ds)) - 20, int((s0 + 40.0) / float(track.ds)))
    np.testing.assert_allclose(np.asarray(ref.ey)[i], np.asarray(rl.ey)[i], atol=0.02)
    np.testing.assert_allclose(np.asarray(ref.kappa)[i], np.asarray(rl.kappa)[i], atol=2e-4)
    v = np.linalg.norm(np.diff(np.asarray(pts), axis=0), axis=-1) * 10.0  # world spacing per 0.1 s
    np.testing.assert_allclose(np.asarray(ref.v)[i], v.mean(), rtol=0.01)


# bc drives in the checkpoint test below; mtp shares its encoders and head layout
@pytest.mark.parametrize("name", ["csp", "dirl"])
def test_registry_planners_drive(track, name):
    fc = FeatureConfig(past_s=0.1, past_interval_s=0.02, ahead_m=20.0, ahead_step_m=2.0, horizons_s=(0.3,))
    model = make_planner(name, fc, seed=0)
    params, state = _solo(track)
    drv = planner_driver(track, model)
    u, ds = jax.jit(drv.act)(drv.init(None, params, state), params, state, jr.PRNGKey(0))
    assert ds.plan.shape == (1, fc.num_future, 2) and np.all(np.isfinite(np.asarray(ds.plan)))
    assert np.isfinite(float(u.steer[0])) and np.isfinite(float(u.accel[0]))
    assert int(ds.num_plans[0]) == 1


def test_checkpoint_round_trip_and_registry(track, tmp_path):
    fc = FeatureConfig(past_s=0.1, past_interval_s=0.02, ahead_m=20.0, ahead_step_m=2.0, horizons_s=(0.3,))
    # a small non-default config, so that the round trip must restore it to load the weights
    config = BCConfig(encoder=MobileNetConfig(width=0.25, num_blocks=1, head_channels=16, out_features=16),
                      hidden=(32,))
    model = make_planner("bc", fc, config, seed=3)
    save_planner(str(tmp_path / "bc"), "bc", model)
    name, loaded = load_planner_checkpoint(str(tmp_path / "bc"))
    assert name == "bc"
    plan, _ = planner_function(loaded)
    params, state = _solo(track)
    drv = make_driver("learned", track, planner=str(tmp_path / "bc"), plan_hz=20)
    ds = drv.init(None, params, state)
    _, ds = jax.jit(drv.act)(ds, params, state, jr.PRNGKey(0))
    ref_plan = jax.jit(planner_function(model)[0])
    # the plan the driver made equals the original model's on the same features
    h = ds.history
    pad = fc.future_steps
    pose = jnp.concatenate([h.pose, jnp.broadcast_to(h.pose[-1], (pad,) + h.pose.shape[1:])])
    s = jnp.concatenate([h.s, jnp.broadcast_to(h.s[-1], (pad,) + h.s.shape[1:])])
    f = jax.tree.map(lambda x: x[None], tpp_features(fc, track, RaceArrays(pose=pose, s=s), fc.past_steps, 0))
    np.testing.assert_allclose(np.asarray(ds.plan[0]), np.asarray(ref_plan(f)[0]), atol=1e-4)
    np.testing.assert_allclose(np.asarray(jax.jit(plan)(f)), np.asarray(ref_plan(f)), atol=1e-6)
    with pytest.raises(JaxraceError, match="apply to a TPP"):
        make_driver("learned", track, planner=str(tmp_path / "bc"), plan_method="ascent")
    cv = make_driver("learned", track, planner="constant_velocity", features=fc, plan_every_steps=5)
    assert cv.init(None, params, state).plan.shape == (1, fc.num_future, 2)


@pytest.mark.parametrize("kwargs, match", [
    (dict(plan_every_steps=0), "plan_every_steps"),
    (dict(plan_every_steps=2.5), "plan_every_steps"),
    (dict(plan_every_steps=True), "plan_every_steps"),
    (dict(speed="fast"), "speed"),
    (dict(cars=-1), "cars"),
    (dict(cars=(0, 0)), "cars"),
    (dict(cars="ego"), "cars"),
    (dict(edge_margin_m=-1.0), "edge_margin_m"),
    (dict(keep_distance="yes"), "keep_distance"),
    (dict(one_move=1), "one_move"),
    (dict(features=FeatureConfig()), "feature_config"),
    (dict(rcp_policy=3), "rcp_policy"),
])
def test_bad_options(track, kwargs, match):
    with pytest.raises(JaxraceError, match=match):
        planner_driver(track, ConstantVelocity(FC), **kwargs)


def test_bad_planner_and_registry_options(track, tmp_path):
    with pytest.raises(JaxraceError, match="feature_config"):
        planner_driver(track, object())
    with pytest.raises(JaxraceError, match="no shipped TPP checkpoint for track 'nowhere' \\(shipped: lvms\\)"):
        learned_from_options(track.replace(name="nowhere"))  # (lvms has one: test_pretrained.py)
    with pytest.raises(JaxraceError, match="no shipped RCP checkpoint for track 'nowhere'"):
        learned_from_options(track.replace(name="nowhere"), planner="constant_velocity", rcp="pretrained")
    with pytest.raises(JaxraceError, match="not a folder"):
        learned_from_options(track, planner=str(tmp_path / "missing"))
    with pytest.raises(JaxraceError, match="not a planner folder"):
        learned_from_options(track, planner=str(tmp_path))
    with pytest.raises(JaxraceError, match="plan_hz"):
        learned_from_options(track, planner="constant_velocity", plan_hz=30)
    with pytest.raises(JaxraceError, match="plan_steps"):
        learned_from_options(track, planner="constant_velocity", plan_steps=-1)
    with pytest.raises(JaxraceError, match="RCP policy folder"):
        learned_from_options(track, planner="constant_velocity", rcp=str(tmp_path))
    params, state = _solo(track)
    drv = planner_driver(track, ConstantVelocity(FC), cars=3)
    with pytest.raises(JaxraceError, match="car slot 3"):
        drv.init(None, params, state)


def test_following_cap_is_the_experts_traffic_rule_behind_the_car_in_my_lane(track):
    veh = av21()
    params = race_params(track, veh, 4)
    # car 0 at 80 m/s; car 1 20 m ahead in its lane at 75 m/s; car 2 10 m ahead but 4 m aside;
    # car 3 behind. Only car 1 caps car 0.
    state = init_state(params, [100.0, 120.0, 110.0, 80.0], [0.0, 0.3, 4.0, 0.0], [80.0, 75.0, 80.0, 90.0],
                       [True, True, True, True])
    v_cap = 75.0 + FOLLOW_GAIN * (20.0 - float(veh.length) - (FOLLOW_GAP_M + FOLLOW_GAP_S * 80.0))
    want = FOLLOW_SPEED_GAIN * (v_cap - 80.0) + float(resistance_accel(veh, 80.0))
    got = following_accel_cap(params, state, 0)
    assert float(got) == pytest.approx(want, rel=1e-3, abs=1e-3)
    assert want < 0  # too close at this closing speed: it brakes
    # the car in the other lane caps nobody once car 1 is gone; the leader is never capped
    alone = state.replace(active=jnp.asarray([True, False, True, True]))
    assert np.isinf(float(following_accel_cap(params, alone, 0)))
    assert np.isinf(float(following_accel_cap(params, state, 1)))
    # across the start/finish seam: car 3 (behind car 0 by 20 m) sees car 0 ahead
    seam = init_state(params, [5.0, 600.0, 1200.0, track.length - 15.0], [0.0, 0.0, 0.0, 0.0],
                      [80.0, 80.0, 80.0, 85.0], [True, True, True, True])
    v_cap = 80.0 + FOLLOW_GAIN * (20.0 - float(veh.length) - (FOLLOW_GAP_M + FOLLOW_GAP_S * 85.0))
    want = FOLLOW_SPEED_GAIN * (v_cap - 85.0) + float(resistance_accel(veh, 85.0))
    assert float(following_accel_cap(params, seam, 3)) == pytest.approx(want, rel=1e-3, abs=1e-3)


def test_keep_distance_brakes_behind_a_slow_car(track):
    veh = av21()
    params = race_params(track, veh, 2)
    state = init_state(params, [100.0, 125.0], [0.0, 0.0], [80.0, 60.0], [True, True])
    plain = planner_driver(track, RaceLinePlanner(FC), speed="profile", keep_distance=False)
    kept = planner_driver(track, RaceLinePlanner(FC), speed="profile")  # the layer is on by default
    u0, _ = plain.act(plain.init(None, params, state), params, state, jr.PRNGKey(0))
    u1, _ = kept.act(kept.init(None, params, state), params, state, jr.PRNGKey(0))
    assert float(u1.accel[0]) < 0.0 < float(u0.accel[0])  # the plan alone would not brake
    assert float(u1.accel[0]) == pytest.approx(float(following_accel_cap(params, state, 0)), rel=1e-4)
    np.testing.assert_allclose(np.asarray(u1.steer), np.asarray(u0.steer))
    # the registry's option (``--ego-option keep_distance=false``) turns it off
    off = make_driver("learned", track, planner="constant_velocity", features=FC, keep_distance=False)
    on = make_driver("learned", track, planner="constant_velocity", features=FC)
    u_off, _ = off.act(off.init(None, params, state), params, state, jr.PRNGKey(0))
    u_on, _ = on.act(on.init(None, params, state), params, state, jr.PRNGKey(0))
    assert float(u_on.accel[0]) < 0.0 < float(u_off.accel[0])


def test_the_one_move_layer_lets_a_defender_only_return_toward_the_race_line(track):
    base = raceline_reference(track)
    ref = reference_from_offsets(track, track.raceline_ey + 2.0, base.v, base.ax)  # a plan 2 m left of the line
    off = lambda r: np.asarray(r.ey - track.raceline_ey)  # noqa: E731
    np.testing.assert_allclose(off(hold_line(track, ref, 1.0, True)), 1.0, atol=1e-5)  # holds its own line
    np.testing.assert_allclose(off(hold_line(track, ref, 3.0, True)), 2.0, atol=1e-5)  # may return toward it
    np.testing.assert_allclose(off(hold_line(track, ref, -1.0, True)), 0.0, atol=1e-5)  # no crossing over
    np.testing.assert_allclose(off(hold_line(track, ref, -1.0, False)), 2.0, atol=1e-5)  # free when not defending
    held = hold_line(track, ref, 1.0, True)
    np.testing.assert_allclose(np.asarray(held.v), np.asarray(ref.v))  # the speed is the plan's


@pytest.mark.parametrize("others, defending", [
    ((80.0,), True),            # a car 20 m behind
    ((50.0,), False),           # 50 m behind: too far to attack
    ((80.0, 130.0), False),     # a car 30 m ahead too: racing it, not defending
    ((80.0, 160.0), True),      # the car ahead is 60 m away
    ((99.0,), False),           # alongside (within half a car length) is not behind
])
def test_defending_needs_an_attacker_behind_and_no_car_close_ahead(track, others, defending):
    n = 1 + len(others)
    params = race_params(track, av21(), n)
    state = rolling_grid(params, n, n, 60.0)
    state = state.replace(s=jnp.asarray((100.0,) + others, jnp.float32))
    assert bool(is_defending(params, state, 0)) is defending
