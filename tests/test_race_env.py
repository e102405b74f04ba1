"""The brax race env: shapes, jit/vmap, reward sign, done on a wall, determinism; a tiny PPO run."""

from __future__ import annotations

import brax.envs
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxrace.envs  # noqa: F401  (registers the env)
from jaxrace.data.history import init_history, push_history
from jaxrace.envs.race_env import RaceEnv, RaceEnvConfig, observation_size, observe, ppo_driver
from jaxrace.errors import JaxraceError
from jaxrace.learn.ppo import PPOConfig, device_put_replicated_shim, train_ppo

NUM_CARS = 3


@pytest.fixture(scope="module")
def env():
    return brax.envs.get_environment("jaxrace_race", num_cars=NUM_CARS)


@pytest.fixture(scope="module")
def fns(env):
    return jax.jit(env.reset), jax.jit(env.step)


def _run(fns, key, actions):
    reset, step = fns
    st = reset(key)
    out = [st]
    for a in actions:
        st = step(st, jnp.asarray(a, jnp.float32))
        out.append(st)
    return out


def test_reset_and_step_shapes(env, fns):
    states = _run(fns, jax.random.PRNGKey(0), [[0.0, 1.0]] * 3)
    size = observation_size(env.config.features)
    assert env.observation_size == size and env.action_size == 2
    for st in states:
        assert st.obs.shape == (size,) and st.obs.dtype == jnp.float32
        assert st.reward.shape == () and st.done.shape == ()
        assert np.isfinite(np.asarray(st.obs)).all()
    assert set(states[-1].metrics) == {"progress_m", "contact", "wall"}


def test_full_throttle_progress_is_rewarded_and_braking_earns_less(fns):
    key = jax.random.PRNGKey(1)
    fast = _run(fns, key, [[0.0, 1.0]] * 5)
    slow = _run(fns, key, [[0.0, -1.0]] * 5)
    r_fast = sum(float(s.reward) for s in fast[1:])
    r_slow = sum(float(s.reward) for s in slow[1:])
    assert r_fast > 0 and r_fast > r_slow
    np.testing.assert_allclose(float(fast[1].reward), 0.1 * float(fast[1].metrics["progress_m"]), rtol=1e-5)


def test_the_same_key_gives_the_same_episode_and_another_key_another(fns):
    a = _run(fns, jax.random.PRNGKey(2), [[0.1, 0.5]] * 2)
    b = _run(fns, jax.random.PRNGKey(2), [[0.1, 0.5]] * 2)
    c = _run(fns, jax.random.PRNGKey(3), [[0.1, 0.5]] * 2)
    np.testing.assert_array_equal(np.asarray(a[-1].obs), np.asarray(b[-1].obs))
    assert not np.allclose(np.asarray(a[0].obs), np.asarray(c[0].obs))


def test_vmap_of_reset_and_step_equals_one_env_at_a_time(env, fns):
    keys = jax.random.split(jax.random.PRNGKey(4), 2)
    batch = jax.jit(jax.vmap(env.reset))(keys)
    batch = jax.jit(jax.vmap(env.step))(batch, jnp.asarray([[0.0, 1.0], [0.2, -0.5]]))
    for i, a in enumerate([[0.0, 1.0], [0.2, -0.5]]):
        one = _run(fns, keys[i], [a])[-1]
        np.testing.assert_allclose(np.asarray(batch.obs[i]), np.asarray(one.obs), rtol=1e-5, atol=1e-4)
        # float32 progress: s is hundreds of metres, so a step's difference carries ~1e-4 m of rounding
        np.testing.assert_allclose(float(batch.reward[i]), float(one.reward), atol=5e-5)


def test_steering_hard_into_the_wall_ends_the_episode_with_a_penalty(fns):
    states = _run(fns, jax.random.PRNGKey(5), [[1.0, 1.0]] * 150)
    done = [float(s.done) for s in states[1:]]
    assert max(done) == 1.0
    first = done.index(1.0) + 1
    assert float(states[first].metrics["wall"]) == 1.0
    assert float(states[first].reward) < float(states[1].reward)


def test_history_keeps_the_last_poses_and_the_observation_sees_the_past(env, fns):
    st = _run(fns, jax.random.PRNGKey(6), [[0.0, 1.0]] * 3)[-1]
    hist = st.pipeline_state.history
    rows = env.config.features.past_steps + 1
    assert hist.pose.shape == (rows, NUM_CARS, 5)
    # the newest row is the race state now
    np.testing.assert_allclose(np.asarray(hist.pose[-1, :, 0]), np.asarray(st.pipeline_state.race.cars.x))
    fresh = init_history(env.config.features, st.pipeline_state.race)
    moved = push_history(fresh, st.pipeline_state.race)
    np.testing.assert_allclose(np.asarray(observe(env.config.features, env.track, moved)),
                               np.asarray(observe(env.config.features, env.track, fresh)))


def test_bad_settings_name_the_problem():
    with pytest.raises(JaxraceError, match="start must be one of"):
        RaceEnvConfig(start="grid")
    with pytest.raises(JaxraceError, match="num_cars must be an integer"):
        RaceEnv(num_cars=0)
    with pytest.raises(JaxraceError, match="must be a multiple of num_envs"):
        PPOConfig(num_envs=3, batch_size=4, num_minibatches=2)


def test_the_shim_provides_device_put_replicated_only_while_needed():
    had = hasattr(jax, "device_put_replicated")
    with device_put_replicated_shim():
        out = jax.device_put_replicated({"a": jnp.ones(3)}, jax.local_devices()[:1])
        assert out["a"].shape == (1, 3)
    assert hasattr(jax, "device_put_replicated") == had


def test_a_tiny_ppo_run_returns_finite_params_and_races_as_a_driver(env):
    config = PPOConfig(num_timesteps=2000, num_envs=4, episode_length=100, unroll_length=10, batch_size=4,
                       num_minibatches=2, num_updates_per_batch=1, policy_hidden=(16,), value_hidden=(16,),
                       num_evals=0, num_eval_envs=2)
    make_policy, params, _ = train_ppo(env, config)
    leaves = jax.tree_util.tree_leaves(params)
    assert leaves and all(np.isfinite(np.asarray(x)).all() for x in leaves)
    driver = ppo_driver(make_policy, params, env.config)
    race = env.reset(jax.random.PRNGKey(7)).pipeline_state.race
    dstate = driver.init(jax.random.PRNGKey(0), env.params, race)
    controls, _ = jax.jit(driver.act)(dstate, env.params, race, jax.random.PRNGKey(1))
    assert controls.steer.shape == (NUM_CARS,)
    assert abs(float(controls.steer[0])) <= float(env.params.vehicle.max_steer[0]) + 1e-6
    assert np.all(np.asarray(controls.steer[1:]) == 0.0)
