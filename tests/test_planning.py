"""Most-likely-path planning on the lattice: hand-made densities with known modes, feasibility,
the consistency prior, the method option, and the driver handing its previous plan on."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest
from flax import nnx

from jaxrace.data.features import FeatureConfig, TPPFeatures
from jaxrace.errors import JaxraceError
from jaxrace.models import lattice as L
from jaxrace.models.mobilenet import MobileNetConfig
from jaxrace.models.naf import NAFConfig
from jaxrace.models.planner import ConstantVelocity, constant_velocity_path
from jaxrace.models.tpp import TPP, PlanConfig, TPPModelConfig, TPPPlanner
from jaxrace.policies.learned import advance_plan, planner_driver, with_plan_settings
from jaxrace.race.grid import race_params, rolling_grid
from jaxrace.race.tracks import race_track
from jaxrace.vehicle.params import av21

FC = FeatureConfig(past_s=0.1, past_interval_s=0.02, ahead_m=40.0, ahead_step_m=2.0, horizons_s=(0.5, 1.0))
H = FC.num_future
HALF_WIDTH = 7.5
SPEED = 40.0
T = np.arange(1, H + 1) / FC.future_rate_hz
# few candidates: 5 offsets x 3 speeds (+ 2 special offsets, the race line, constant velocity, extras)
SMALL = PlanConfig(num_offsets=5, num_speeds=3, blend_s=0.8, refine_steps=0)
REFINE = PlanConfig(num_offsets=5, num_speeds=3, blend_s=0.8, refine_steps=100, refine_lr=0.05,
                    consistency_weight=0.5)


def straight(b: int = 1, y0: float = 0.0, speed: float = SPEED) -> TPPFeatures:
    """A straight track along +x, edges at +-HALF_WIDTH, race line in the middle; the car at lateral
    position ``y0`` with heading +x at constant ``speed``."""
    a, p = FC.num_ahead, FC.num_past
    x = FC.ahead_step_m * np.arange(1, a + 1)
    env = np.stack([x, np.full(a, -y0), x, np.full(a, HALF_WIDTH - y0), x, np.full(a, -HALF_WIDTH - y0)], -1)
    past_x = -speed * FC.past_interval_s * np.arange(p, 0, -1)
    past = np.stack([past_x, np.zeros(p), np.zeros(p), np.full(p, speed)], -1)
    fut = np.zeros((H, 2))
    tile = lambda v: jnp.asarray(np.broadcast_to(v, (b,) + np.shape(v)), jnp.float32)  # noqa: E731
    return TPPFeatures(ego_past=tile(past), past_dropped=jnp.zeros(b), env=tile(env),
                       opponents=jnp.zeros((b, FC.num_opponents, p, 4)), opponents_mask=jnp.zeros((b, 3)),
                       future=tile(fut), future_by_horizon=tuple(tile(fut[:n]) for n in FC.horizon_points),
                       speed=jnp.full((b,), speed, jnp.float32))


def lane_change(y_end: float, accel: float = 0.0, speed: float = SPEED) -> np.ndarray:
    """(H, 2) a smooth move to lateral offset ``y_end`` (reached at the horizon) at constant ``accel``."""
    u = T / T[-1]
    return np.stack([speed * T + 0.5 * accel * T * T, y_end * (3 * u ** 2 - 2 * u ** 3)], -1).astype(np.float32)


def mixture(modes, bonus=None):
    """Two modes (H, 2) (a single one is doubled) and their log-weights, nats."""
    modes = np.stack(list(modes) * (2 // len(modes)))
    return jnp.asarray(modes), jnp.zeros(2) if bonus is None else jnp.asarray(bonus, jnp.float32)


def mixture_log_q(z, modes, bonus, sigma):
    """log q of paths z (B, N, 2H) in metres (the identity is the density's map): a mixture of
    isotropic Gaussians of standard deviation ``sigma`` m at ``modes`` (M, H, 2), raised by ``bonus`` (M,)."""
    d2 = jnp.sum((z[..., None, :] - modes.reshape(modes.shape[0], -1)) ** 2, axis=-1)
    return jax.nn.logsumexp(-0.5 * d2 / sigma ** 2 + bonus, axis=-1)


def to_z(p):
    return p.reshape(p.shape[:-2] + (2 * H,))


def from_z(z):
    return z.reshape(z.shape[:-1] + (H, 2))


@functools.partial(jax.jit, static_argnames=("config",))
def _plan(config, f, modes, bonus, sigma, extra, previous, previous_valid):
    log_q = functools.partial(mixture_log_q, modes=modes, bonus=bonus, sigma=sigma)
    return L.plan_lattice(log_q, to_z, from_z, f, FC, config, extra=extra, previous=previous,
                          previous_valid=previous_valid)


def plan(density, f, config, extra=None, previous=None, previous_valid=None, sigma=0.5):
    """The lattice plan of one scene under a :func:`mixture` density (one compile per config: the
    optional candidates are always passed, a duplicate of the constant-velocity path and an unset
    previous plan when not given)."""
    extra = constant_velocity_path(f, FC)[:, None] if extra is None else extra
    if previous is None:
        previous, previous_valid = jnp.zeros((1, H, 2)), jnp.zeros(1, bool)
    return _plan(config, f, *density, jnp.float32(sigma), extra, previous, previous_valid)


def candidates(f, config):
    frame = L.track_frame(f, FC, L.num_stations(FC, config.max_speed_mps))
    return L.lattice_candidates(frame, f, FC, config, av21())


def test_lattice_paths_start_at_the_car_and_span_the_track():
    f = straight(y0=1.0)
    paths, edge = map(np.asarray, candidates(f, SMALL))
    n_lat = SMALL.num_offsets + 2
    assert paths.shape == (1, n_lat * SMALL.num_speeds + 1, H, 2)
    # every lattice path leaves along the car's heading (no lateral slope): a move blended over
    # v_0 blend_s has covered h(u) = 3 u^2 - 2 u^3 of it at u = t / blend_s
    h = lambda t: 3 * min(t / SMALL.blend_s, 1) ** 2 - 2 * min(t / SMALL.blend_s, 1) ** 3  # noqa: E731
    moved = np.abs(paths[0, :-1, 0, 1]) / np.maximum(np.abs(paths[0, :-1, -1, 1]), 1e-3)
    assert np.all(moved <= h(T[0]) / h(T[-1]) + 1e-3)
    np.testing.assert_allclose(paths[0, -1, :, 1], -1.0, atol=1e-4)  # the race line, from where it is
    ends = paths[0, :-1, -1, 1].reshape(n_lat, SMALL.num_speeds) + 1.0  # track-frame offset at the horizon
    assert SPEED * T[-1] > 1.1 * SPEED * SMALL.blend_s  # (reached by then)
    np.testing.assert_allclose(ends[:SMALL.num_offsets, 0],
                               np.linspace(-1, 1, SMALL.num_offsets) * (HALF_WIDTH - SMALL.edge_margin_m), atol=1e-3)
    np.testing.assert_allclose(ends[SMALL.num_offsets], 0.0, atol=1e-3)  # onto the race line
    np.testing.assert_allclose(ends[SMALL.num_offsets + 1], 1.0, atol=1e-3)  # keeping the offset from it
    # speed profiles: a_0 = 0 here, +-accel_step_mps2 around it
    x_end = paths[0, :-1, -1, 0].reshape(n_lat, SMALL.num_speeds)[SMALL.num_offsets + 1]  # the straight one
    want = SPEED * T[-1] + 0.5 * SMALL.accel_step_mps2 * np.array([-1, 0, 1]) * T[-1] ** 2
    np.testing.assert_allclose(x_end, want, rtol=1e-3)
    assert np.all(edge <= 0.0)  # all inside the margin on a straight track


def test_a_known_mode_is_found():
    """Off the lattice (an end offset and an acceleration between its nodes): the best candidate is the
    nearest, and the refinement walks to the mode."""
    f = straight()
    mode = lane_change(2.2, accel=0.8)
    log_q = mixture([mode])
    paths, score, ok = plan(log_q, f, SMALL)
    cands = np.asarray(candidates(f, SMALL)[0])[0]
    nearest = np.argmin(np.sum((cands - mode) ** 2, axis=(1, 2)))
    np.testing.assert_allclose(np.asarray(paths[0]), cands[nearest], atol=1e-5)
    assert bool(ok[0])
    refined, score_r, ok_r = plan(log_q, f, REFINE)
    assert bool(ok_r[0]) and float(score_r[0]) > float(score[0])
    assert float(np.max(np.abs(np.asarray(refined[0]) - mode))) < 0.05


def best_feasible_log_q(f, config, density, sigma=0.5):
    """The highest log q among the feasible lattice candidates."""
    frame = L.track_frame(f, FC, L.num_stations(FC, config.max_speed_mps))
    cands, edge = L.lattice_candidates(frame, f, FC, config, av21())
    ok, _ = L.feasible(frame, cands, f.speed, FC, config, av21(), edge=edge)
    logq = mixture_log_q(to_z(cands), *density, sigma)
    return float(jnp.max(jnp.where(ok, logq, -jnp.inf)))


def test_an_infeasible_candidate_is_never_chosen_even_at_the_highest_density():
    f = straight()
    cfg = REFINE
    # beyond the left edge: the mode itself is a candidate, with the highest density
    outside = lane_change(HALF_WIDTH + 1.0)
    density = mixture([outside])
    paths, score, ok = plan(density, f, cfg, extra=jnp.asarray(outside)[None, None])
    y = np.asarray(paths[0, :, 1])
    assert bool(ok[0]) and np.all(np.abs(y) <= HALF_WIDTH - cfg.edge_margin_m + L.EDGE_TOL_M)
    assert float(np.max(y)) > 1.0  # the density pulls it left
    assert float(score[0]) >= best_feasible_log_q(f, cfg, density) - 1e-4  # as far as feasible paths go
    # inside the track but beyond the g-g envelope: a 1.5 m side step in 0.1 s
    jump = np.stack([SPEED * T, np.full(H, 1.5)], -1).astype(np.float32)
    assert float(L.gg_ratio(jnp.asarray(jump)[None, None], f.speed, FC.future_rate_hz, av21(), cfg.gg_margin)[0, 0]) > 1
    density = mixture([jump])
    paths, score, ok = plan(density, f, cfg, extra=jnp.asarray(jump)[None, None], sigma=0.3)
    assert bool(ok[0])
    assert float(L.gg_ratio(paths[:, None], f.speed, FC.future_rate_hz, av21(), cfg.gg_margin)[0, 0]) <= 1.0
    assert float(np.max(np.abs(np.asarray(paths[0]) - jump))) > 0.1
    assert float(score[0]) >= best_feasible_log_q(f, cfg, density, sigma=0.3) - 1e-4


def test_with_no_feasible_candidate_the_least_infeasible_is_chosen():
    f = straight(y0=HALF_WIDTH + 2.0)  # the car is off the track: every path starts outside
    paths, _, ok = plan(mixture([lane_change(0.0)]), f, SMALL)
    assert not bool(ok[0]) and np.all(np.isfinite(np.asarray(paths)))


def test_the_consistency_prior_keeps_the_plan_until_the_density_says_otherwise():
    """Two ways past (left and right), the right one a little more likely."""
    f = straight()
    left, right = lane_change(3.0), lane_change(-3.0)
    cfg = REFINE
    slightly = mixture([left, right], bonus=[0.0, 2.0])
    y_end = lambda p: float(p[0, -1, 1])  # noqa: E731
    fresh, _, _ = plan(slightly, f, cfg)
    assert y_end(fresh) < -2.5  # no previous plan: the more likely way
    prev = jnp.asarray(left)[None]
    kept, _, _ = plan(slightly, f, cfg, previous=prev, previous_valid=jnp.ones(1, bool))
    assert y_end(kept) > 2.5  # 2 nats do not pay for the move
    unset, _, _ = plan(slightly, f, cfg, previous=prev, previous_valid=jnp.zeros(1, bool))
    np.testing.assert_allclose(np.asarray(unset), np.asarray(fresh), atol=1e-6)  # an unset previous plan is none
    # the move costs lambda sum |left - right|^2; a density clearly higher than that (beyond what the lattice's
    # spacing costs a candidate near either mode) wins
    cost = cfg.consistency_weight * float(np.sum((left - right) ** 2))
    clearly = mixture([left, right], bonus=[0.0, cost + 20.0])
    moved, _, _ = plan(clearly, f, cfg, previous=prev, previous_valid=jnp.ones(1, bool))
    assert y_end(moved) < -2.5


def test_an_unchanged_scene_gives_an_unchanged_plan():
    f = straight()
    cfg = REFINE
    log_q = mixture([lane_change(2.2, 0.8), lane_change(-3.0)], bonus=[0.0, -0.5])
    first, score, _ = plan(log_q, f, cfg)
    again, score2, _ = plan(log_q, f, cfg, previous=first, previous_valid=jnp.ones(1, bool))
    np.testing.assert_array_equal(np.asarray(again), np.asarray(first))
    assert float(score2[0]) == float(score[0])


@pytest.fixture(scope="module")
def tiny_tpp():
    cfg = TPPModelConfig(encoder=MobileNetConfig(width=0.25, num_blocks=2, head_channels=16, out_features=8,
                                                 divisor=4),
                         flow=NAFConfig(num_layers=1, hidden=16, num_units=3, init_scale=0.3),
                         plan=PlanConfig(num_offsets=5, num_speeds=3, refine_steps=5))
    m = TPP(FC, cfg, rngs=nnx.Rngs(0))
    f = straight(8)
    fut = jnp.asarray(lane_change(1.0)) + 0.2 * jr.normal(jr.PRNGKey(0), (8, H, 2))
    res = np.asarray(fut - m.base_path(f))
    m.set_standardization(res.mean(0), res.std(0) + 0.3)
    return m


@pytest.mark.parametrize("method", ["lattice", "ascent"])
def test_the_tpp_plans_with_either_method(tiny_tpp, method):
    cfg = PlanConfig(method=method, num_starts=2, steps=10, num_offsets=5, num_speeds=3, refine_steps=5)
    planner = TPPPlanner(tiny_tpp, cfg)
    f = straight(2)
    paths, score = planner.plan_with_score(f)
    assert paths.shape == (2, H, 2) and np.all(np.isfinite(np.asarray(paths)))

    @jax.jit
    def log_q(f, p):  # the score is the flow's log q of the returned path, standardised units
        m = tiny_tpp
        cond = m.flow.condition(m.context(f))
        return jnp.sum(m.step_log_prob_std(m.standardize(p, m.base_path(f)), cond), -1)

    np.testing.assert_allclose(np.asarray(score), np.asarray(log_q(f, paths)), rtol=1e-4, atol=1e-3)
    cv = log_q(f, constant_velocity_path(f, FC))
    assert np.all(np.asarray(score) >= np.asarray(cv) - 1e-3)  # the constant-velocity path is a candidate/start
    if method == "lattice":
        again = planner.plan(f, previous=paths, previous_valid=jnp.ones(2, bool))
        np.testing.assert_allclose(np.asarray(again), np.asarray(paths), atol=1e-3)


def test_the_driver_options_set_the_search_of_a_tpp(tiny_tpp):
    base = tiny_tpp.config.plan
    lat = with_plan_settings(tiny_tpp, steps=3, consistency_weight=0.0).plan_config
    assert (lat.method, lat.refine_steps, lat.steps, lat.consistency_weight) == ("lattice", 3, base.steps, 0.0)
    asc = with_plan_settings(TPPPlanner(tiny_tpp), method="ascent", steps=7).plan_config
    assert (asc.method, asc.steps, asc.refine_steps) == ("ascent", 7, base.refine_steps)
    assert with_plan_settings(tiny_tpp).plan_config == base
    with pytest.raises(JaxraceError, match="apply to a TPP, got a ConstantVelocity"):
        with_plan_settings(ConstantVelocity(FC), method="ascent")
    with pytest.raises(JaxraceError, match="PlanConfig.method"):
        with_plan_settings(tiny_tpp, method="beam")


def test_bad_plan_settings_raise():
    with pytest.raises(JaxraceError, match="method"):
        PlanConfig(method="beam")
    with pytest.raises(JaxraceError, match="refine_steps"):
        PlanConfig(refine_steps=-1)
    with pytest.raises(JaxraceError, match="consistency_weight"):
        PlanConfig(consistency_weight=float("nan"))
    with pytest.raises(JaxraceError, match="gg_margin"):
        PlanConfig(gg_margin=0.0)


def test_advance_plan_moves_the_old_path_into_the_new_frame():
    path = jnp.asarray(lane_change(2.0, 1.0))
    pose = jnp.asarray([10.0, -3.0, 0.7])
    np.testing.assert_allclose(np.asarray(advance_plan(path, pose, pose, 0.0, 10.0)), np.asarray(path), atol=1e-5)
    # a straight path at constant speed, the car having driven it for 0.1 s: the same path again
    line = jnp.stack([SPEED * jnp.asarray(T), jnp.zeros(H)], -1)
    moved = pose + jnp.asarray([SPEED * 0.1 * np.cos(0.7), SPEED * 0.1 * np.sin(0.7), 0.0])
    np.testing.assert_allclose(np.asarray(advance_plan(line, pose, moved, 0.1, 10.0)), np.asarray(line), atol=1e-4)
    # a turned car sees the same world points turned the other way
    turned = pose.at[2].add(0.3)
    out = np.asarray(advance_plan(path, pose, turned, 0.05, 10.0))
    c, s = np.cos(0.3), np.sin(0.3)
    back = np.stack([c * out[:, 0] - s * out[:, 1], s * out[:, 0] + c * out[:, 1]], -1)
    half = 0.5 * (np.concatenate([[[0.0, 0.0]], np.asarray(path[:-1])]) + np.asarray(path))
    np.testing.assert_allclose(back[:-1], half[1:], atol=1e-4)


class Recorder(ConstantVelocity):
    """Returns the previous plan when it has one, else the constant-velocity path 1 m to the left."""

    def plan(self, f, previous=None, previous_valid=None):
        first = super().plan(f) + jnp.asarray([0.0, 1.0])
        return jnp.where(previous_valid[:, None, None], previous, first)


def test_the_driver_hands_the_previous_plan_advanced_to_the_planner():
    track = race_track("lvms")
    params = race_params(track, av21(), 1)
    state = rolling_grid(params, 1, 1, 60.0)
    fc = FeatureConfig(past_s=0.1, past_interval_s=0.02, ahead_m=20.0, ahead_step_m=2.0, horizons_s=(0.5,))
    drv = planner_driver(track, Recorder(fc), plan_every_steps=1)
    act = jax.jit(drv.act)
    ds0 = drv.init(None, params, state)
    _, ds1 = act(ds0, params, state, jr.PRNGKey(0))
    pose = jnp.stack([state.cars.x[0], state.cars.y[0], state.cars.yaw[0]])
    np.testing.assert_allclose(np.asarray(ds1.plan_origin[0]), np.asarray(pose), atol=1e-5)
    assert float(ds1.plan[0, 0, 1]) == pytest.approx(1.0)  # no previous plan at first
    _, ds2 = act(ds1, params, state, jr.PRNGKey(0))  # the car has not moved; 0.01 s later
    want = advance_plan(ds1.plan[0], ds1.plan_origin[0], pose, 0.01, fc.future_rate_hz)
    np.testing.assert_allclose(np.asarray(ds2.plan[0]), np.asarray(want), atol=1e-4)
    assert int(ds2.num_plans[0]) == 2
