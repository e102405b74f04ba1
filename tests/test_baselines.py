"""The trajectory planning baselines: losses and densities by hand, the DIRL grid MDP
against a NumPy reference, the planner interface, tiny training runs."""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from scipy.special import logsumexp
from scipy.stats import multivariate_normal

from jaxrace.data.features import FeatureConfig, TPPFeatures
from jaxrace.errors import JaxraceError
from jaxrace.learn import baselines as LB
from jaxrace.learn import trainer as T
from jaxrace.models import baselines as B
from jaxrace.models.mobilenet import MobileNetConfig
from jaxrace.models.planner import Planner
from jaxrace.models.registry import (config_from_dict, jit_planner, load_planner, make_planner, planner_names,
                                     save_planner)

FC = FeatureConfig(past_interval_s=0.05, ahead_m=20.0, horizons_s=(0.5, 1.0))  # P 10, A 20, K 3, H 10
TINY = MobileNetConfig(width=0.25, num_blocks=1, head_channels=16, out_features=16)
CONFIGS = {
    "bc": B.BCConfig(encoder=TINY, hidden=(32,)),
    "mtp": B.MTPConfig(encoder=TINY, hidden=(32,), num_modes=2),
    "csp": B.CSPConfig(embed=8, encoder_hidden=16, decoder_hidden=16, dyn_embed=8, env_hidden=16,
                       conv_channels=(8, 4)),
    "dirl": B.DIRLConfig(x_range_m=(-8.0, 88.0), y_range_m=(-8.0, 8.0), cell_m=4.0, max_speed_mps=80.0,
                         max_lateral_mps=40.0, context=16, hidden=16),
}


def synth(b: int, seed: int = 0) -> TPPFeatures:
    """Scenes on a curve of lateral acceleration 2 lat: the race line ahead tells ``lat``,
    the future is x = v t, y = lat t^2 (learnable from the inputs)."""
    r = np.random.default_rng(seed)
    p, a, k, h = FC.num_past, FC.num_ahead, FC.num_opponents, FC.num_future
    v = r.uniform(40.0, 75.0, b).astype(np.float32)
    lat = r.uniform(-2.0, 2.0, (b, 1)).astype(np.float32)
    tp = -np.arange(p, 0, -1, dtype=np.float32) * FC.past_interval_s
    ego = np.stack([v[:, None] * tp, lat * tp ** 2, np.zeros((b, p)), np.repeat(v[:, None], p, 1)], -1)
    s = np.broadcast_to(np.arange(1, a + 1, dtype=np.float32), (b, a))
    curve = lat * (s / v[:, None]) ** 2
    env = np.stack([s, curve, s, curve + 6.0, s, curve - 6.0], -1)
    opp = (r.normal(size=(b, k, p, 4)) * [20.0, 3.0, 0.05, 5.0] + [0.0, 0.0, 0.0, 60.0]).astype(np.float32)
    mask = (r.uniform(size=(b, k)) < 0.6).astype(np.float32)
    opp = opp * mask[:, :, None, None]
    t = np.arange(1, h + 1, dtype=np.float32) / FC.future_rate_hz
    fut = np.stack([v[:, None] * t, lat * t ** 2], -1)
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return TPPFeatures(ego_past=f32(ego), past_dropped=jnp.zeros(b), env=f32(env), opponents=f32(opp),
                       opponents_mask=f32(mask), future=f32(fut),
                       future_by_horizon=tuple(f32(fut[:, :n]) for n in FC.horizon_points), speed=f32(v))


@functools.partial(jax.jit, static_argnums=0)
def _outputs(graphdef, state, f):
    m = nnx.merge(graphdef, state)
    return m.plan(f), m.log_prob(f), m.loss(f, None)[0]


# ---------------------------------------------------------------------------
# MTP and CSP densities by hand.


def np_gauss(z, mu, s):
    return np.sum(-0.5 * ((z - mu) / s) ** 2 - np.log(s) - 0.5 * np.log(2 * np.pi), axis=-1)


def test_mixture_of_one_mode_is_the_gaussian_path_density():
    r = np.random.default_rng(1)
    z, mu = r.normal(size=(3, 5, 2)), r.normal(size=(3, 1, 5, 2))
    s = r.uniform(0.3, 2.0, (3, 1, 5, 2))
    got = jax.jit(B.mixture_log_prob)(*(jnp.asarray(x, jnp.float32) for x in (z, mu, s)), jnp.zeros((3, 1)))
    want = np.cumsum(np_gauss(z, mu[:, 0], s[:, 0]), axis=-1)
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-4)


def test_mixture_of_two_modes_by_hand():
    r = np.random.default_rng(2)
    z, mu = r.normal(size=(4, 6, 2)), r.normal(size=(4, 2, 6, 2))
    s = r.uniform(0.3, 2.0, (4, 2, 6, 2))
    logits = r.normal(size=(4, 2))
    got = np.asarray(jax.jit(B.mixture_log_prob)(*(jnp.asarray(x, jnp.float32) for x in (z, mu, s, logits))))
    logw = logits - logsumexp(logits, axis=1, keepdims=True)
    for n in range(1, 7):
        per = np.stack([np.sum(np_gauss(z[:, :n], mu[:, m, :n], s[:, m, :n]), -1) for m in range(2)], 1)
        np.testing.assert_allclose(got[:, n - 1], logsumexp(per + logw, axis=1), rtol=1e-5, atol=1e-4)


def test_mtp_loss_picks_the_closest_mode():
    r = np.random.default_rng(3)
    z = r.normal(size=(2, 5, 2)) * 3
    mu = np.stack([z + 5.0, z + 0.1, z - 3.0], axis=1)  # mode 1 is closest
    mu[1] = np.stack([z[1] + 4.0, z[1] - 2.0, z[1] + 0.2], axis=0)  # sample 1: mode 2
    s = r.uniform(0.5, 1.5, mu.shape)
    logits = r.normal(size=(2, 3))
    reg, cls, m = jax.jit(B.mtp_loss_terms)(*(jnp.asarray(x, jnp.float32) for x in (z, mu, s, logits)))
    assert np.asarray(m).tolist() == [1, 2]
    for b, mode in enumerate((1, 2)):
        np.testing.assert_allclose(float(reg[b]), -np.mean(np_gauss(z[b], mu[b, mode], s[b, mode])), rtol=1e-5)
        np.testing.assert_allclose(float(cls[b]), -(logits[b, mode] - logsumexp(logits[b])), rtol=1e-5)


def test_bivariate_gaussian_matches_scipy():
    r = np.random.default_rng(4)
    z, mu = r.normal(size=(20, 2)) * 2, r.normal(size=(20, 2))
    s, rho = r.uniform(0.2, 3.0, (20, 2)), r.uniform(-0.95, 0.95, 20)
    got = np.asarray(jax.jit(B.bivariate_gaussian_log_prob)(*(jnp.asarray(x, jnp.float32) for x in (z, mu, s, rho))))
    for i in range(20):
        cov = [[s[i, 0] ** 2, rho[i] * s[i, 0] * s[i, 1]], [rho[i] * s[i, 0] * s[i, 1], s[i, 1] ** 2]]
        np.testing.assert_allclose(got[i], multivariate_normal(mu[i], cov).logpdf(z[i]), rtol=1e-4, atol=1e-4)


def test_social_grid_cells():
    cfg = B.CSPConfig(social_grid=(6, 3), social_range_m=(30.0, 6.0))  # 10 m x 4 m cells
    xy = jnp.asarray([[[-25.0, -5.0], [12.0, 0.5], [100.0, 50.0]]])
    cells = np.asarray(jax.jit(B.social_cells, static_argnums=0)(cfg, xy, jnp.asarray([[1.0, 1.0, 0.0]])))
    assert cells.shape == (1, 3, 18)
    assert np.argmax(cells[0, 0]) == 0 * 3 + 0 and np.argmax(cells[0, 1]) == 4 * 3 + 1
    assert cells[0, 2].sum() == 0  # absent opponent
    far = np.asarray(jax.jit(B.social_cells, static_argnums=0)(cfg, xy, jnp.ones((1, 3))))
    assert np.argmax(far[0, 2]) == 5 * 3 + 2  # beyond the grid: its edge cell


# ---------------------------------------------------------------------------
# DIRL grid MDP vs NumPy.

GRID = B.GridSpec(x0=-1.0, y0=-1.5, cell_m=1.0, nx=5, ny=3,
                  moves=((0, -1), (0, 0), (0, 1), (1, -1), (1, 0), (1, 1), (2, 0)))
START = np.array([1, 1])


def np_value_iteration(grid, r, ar):
    h, a = ar.shape
    v = np.zeros((h + 1, grid.nx, grid.ny))
    log_pi = np.full((h, a, grid.nx, grid.ny), -np.inf)
    for t in reversed(range(h)):
        for i, j in itertools.product(range(grid.nx), range(grid.ny)):
            q = np.full(a, -np.inf)
            for k, (dx, dy) in enumerate(grid.moves):
                ii, jj = i + dx, j + dy
                if 0 <= ii < grid.nx and 0 <= jj < grid.ny:
                    q[k] = r[ii, jj] + ar[t, k] + v[t + 1, ii, jj]
            v[t, i, j] = logsumexp(q)
            log_pi[t, :, i, j] = q - v[t, i, j]
    return log_pi, v


def np_visitation(grid, log_pi, start):
    h = log_pi.shape[0]
    d = np.zeros((h + 1, grid.nx, grid.ny))
    d[0, start[0], start[1]] = 1.0
    for t in range(h):
        for i, j in itertools.product(range(grid.nx), range(grid.ny)):
            for k, (dx, dy) in enumerate(grid.moves):
                if log_pi[t, k, i, j] > B.NEG / 2:
                    d[t + 1, i + dx, j + dy] += d[t, i, j] * np.exp(log_pi[t, k, i, j])
    return d


@pytest.fixture(scope="module")
def mdp():
    r = np.random.default_rng(5)
    reward = r.normal(size=(GRID.nx, GRID.ny)).astype(np.float32)
    move = r.normal(size=(3, len(GRID.moves))).astype(np.float32)
    log_pi, v = B.soft_value_iteration(GRID, jnp.asarray(reward), jnp.asarray(move))
    return reward, move, np.asarray(log_pi), np.asarray(v)


def test_soft_value_iteration_matches_numpy(mdp):
    reward, move, log_pi, v = mdp
    ref_pi, ref_v = np_value_iteration(GRID, reward.astype(np.float64), move.astype(np.float64))
    np.testing.assert_allclose(v, ref_v, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.exp(log_pi), np.exp(ref_pi), atol=1e-6)
    np.testing.assert_allclose(np.exp(log_pi).sum(axis=1), 1.0, atol=1e-5)


def test_visitation_matches_numpy_and_is_a_distribution(mdp):
    _, _, log_pi, _ = mdp
    d, counts = B.visitation(GRID, jnp.asarray(log_pi), jnp.asarray(START))
    np.testing.assert_allclose(np.asarray(d), np_visitation(GRID, log_pi, START), atol=1e-6)
    np.testing.assert_allclose(np.asarray(d).sum(axis=(1, 2)), 1.0, atol=1e-5)
    np.testing.assert_allclose(np.asarray(counts).sum(axis=1), 1.0, atol=1e-5)


def test_path_probability_is_the_maxent_distribution(mdp):
    reward, move, log_pi, v = mdp
    cells = jnp.asarray([[2, 1], [2, 2], [4, 2]])  # moves (1, 0), (0, 1), (2, 0)
    lp = jax.jit(B.path_log_prob, static_argnums=(0, 4))(GRID, jnp.asarray(log_pi), cells, jnp.asarray(START), 0.0)
    idx = [4, 2, 6]
    want = sum(reward[c[0], c[1]] + move[t, idx[t]] for t, c in enumerate(np.asarray(cells))) - v[0, 1, 1]
    np.testing.assert_allclose(float(jnp.sum(lp)), want, rtol=1e-5)
    # a move outside the set: NEG without the floor, eps / N with it
    bad = jnp.asarray([[4, 1], [4, 1], [4, 1]])
    assert float(B.path_log_prob(GRID, jnp.asarray(log_pi), bad, jnp.asarray(START), 0.0)[0]) <= B.NEG / 2
    floor = B.path_log_prob(GRID, jnp.asarray(log_pi), bad, jnp.asarray(START), 0.01)
    np.testing.assert_allclose(float(floor[0]), math.log(0.01 / GRID.num_cells), rtol=1e-5)


def test_maxent_gradient_equals_the_gradient_of_the_path_nll(mdp):
    reward, move, _, _ = mdp
    cells = jnp.asarray([[2, 1], [2, 2], [4, 2]])
    start = jnp.asarray(START)

    def nll(r, a):
        log_pi, _ = B.soft_value_iteration(GRID, r, a)
        return -jnp.sum(B.path_log_prob(GRID, log_pi, cells, start, 0.0))

    def surrogate(r, a):
        log_pi, _ = B.soft_value_iteration(GRID, jax.lax.stop_gradient(r), jax.lax.stop_gradient(a))
        d, counts = B.visitation(GRID, log_pi, start)
        return B.maxent_surrogate(GRID, r, a, d, counts, cells, start)

    r, a = jnp.asarray(reward), jnp.asarray(move)
    g_auto = jax.jit(jax.grad(nll, argnums=(0, 1)))(r, a)
    g_maxent = jax.jit(jax.grad(surrogate, argnums=(0, 1)))(r, a)
    for x, y in zip(g_auto, g_maxent):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-5)


def test_most_likely_cells_is_the_best_path_by_enumeration(mdp):
    _, _, log_pi, _ = mdp
    got = np.asarray(B.most_likely_cells(GRID, jnp.asarray(log_pi), jnp.asarray(START)))
    best, best_lp = None, -np.inf
    for seq in itertools.product(range(len(GRID.moves)), repeat=3):
        c, lp, path = START.copy(), 0.0, []
        for t, k in enumerate(seq):
            lp += log_pi[t, k, c[0], c[1]]
            c = c + GRID.moves[k]
            path.append(c.copy())
            if not (0 <= c[0] < GRID.nx and 0 <= c[1] < GRID.ny):
                break
        if len(path) == 3 and lp > best_lp:
            best, best_lp = np.array(path), lp
    np.testing.assert_array_equal(got, best)


def test_grid_area_correction_keeps_a_uniform_density_constant():
    # a uniform density over a 32 m x 16 m area, on grids of 4, 2 and 1 m cells
    nlls, raw = [], []
    for c in (4.0, 2.0, 1.0):
        cfg = B.DIRLConfig(x_range_m=(-8.0, 24.0), y_range_m=(-8.0, 8.0), cell_m=c, eps=0.5)
        grid = cfg.grid(FC)
        z = jnp.asarray([[1.3, 0.2], [5.1, -3.3], [9.9, 7.1], [14.0, -7.5]])
        cells = grid.cell_of(z)
        log_pi = jnp.full((4, len(grid.moves), grid.nx, grid.ny), B.NEG)  # all mass off the move set ...
        lp = B.path_log_prob(grid, log_pi, cells, grid.cell_of(jnp.zeros(2)), 1.0 - 1e-7)  # ... on the floor
        per_point = -float(jnp.sum(lp)) / 4
        raw.append(per_point)
        nlls.append(per_point + grid.log_cell_area)
    np.testing.assert_allclose(nlls, math.log(32.0 * 16.0), rtol=1e-5)
    np.testing.assert_allclose(np.diff(raw), math.log(4.0), rtol=1e-4)  # uncorrected: +log 4 per halving


def test_dirl_planner_log_prob_is_the_corrected_path_probability():
    model = make_planner("dirl", FC, CONFIGS["dirl"], seed=1)
    grid, eps = model.grid, model.config.eps
    start = grid.cell_of(jnp.zeros(2))

    def both(state, f):
        m = nnx.merge(graphdef, state)
        log_pi, _, _ = m.policy(f)
        lp = jax.vmap(lambda l, z: B.path_log_prob(grid, l, grid.cell_of(z), start, eps))(log_pi, f.future)
        return m.log_prob(f), lp

    graphdef, state = nnx.split(model)
    got, lp = jax.jit(both)(state, synth(3, seed=7))
    for i, n in enumerate(FC.horizon_points):
        want = np.asarray(jnp.sum(lp[:, :n], axis=1)) / n - grid.log_cell_area
        np.testing.assert_allclose(np.asarray(got[:, i]), want, rtol=1e-5)


# ---------------------------------------------------------------------------
# The planner interface, training, saving.


@pytest.mark.parametrize("name", B.BASELINES)
def test_planner_interface(name):
    model = make_planner(name, FC, CONFIGS[name], seed=0)
    assert isinstance(model, Planner) and model.feature_config == FC
    f = synth(4)
    graphdef, state = nnx.split(model)
    if name == "bc":  # through the jitted wrapper (no density: log_prob is None)
        p = jit_planner(model)
        assert isinstance(p, Planner) and p.log_prob(f) is None
        path, lp, loss = p.plan(f), None, 0.0
    else:
        path, lp, loss = _outputs(graphdef, state, f)
    assert path.shape == (4, FC.num_future, 2) and np.all(np.isfinite(np.asarray(path)))
    assert np.isfinite(float(loss))
    if name != "bc":
        assert lp.shape == (4, len(FC.horizons_s)) and np.all(np.isfinite(np.asarray(lp)))
    if name == "mtp":  # the most probable mode's mean; NLL from the mixture
        mu, _, logits = jax.jit(lambda st, x: nnx.merge(graphdef, st).modes(x))(state, f)
        best = np.argmax(np.asarray(logits), axis=1)
        np.testing.assert_allclose(np.asarray(path), np.asarray(mu)[np.arange(4), best], rtol=1e-5, atol=1e-4)


def test_jitted_planner_and_registry():
    assert {"bc", "mtp", "csp", "dirl", "tpp"} <= set(planner_names())
    with pytest.raises(JaxraceError, match="is not a planner model"):
        jit_planner(object())
    with pytest.raises(JaxraceError, match="unknown planner 'nope'"):
        make_planner("nope", FC)
    with pytest.raises(JaxraceError, match="takes a MTPConfig"):
        make_planner("mtp", FC, CONFIGS["bc"])
    with pytest.raises(JaxraceError, match=r"features.env has shape \(2, 20, 4\)"):
        make_planner("mtp", FC, CONFIGS["mtp"]).plan(dataclasses.replace(synth(2), env=jnp.zeros((2, 20, 4))))


def test_config_errors_name_the_value():
    with pytest.raises(JaxraceError, match="DIRLConfig.x_range_m must contain the ego"):
        B.DIRLConfig(x_range_m=(5.0, 100.0))
    with pytest.raises(JaxraceError, match="not a whole number of 3.0 m cells"):
        B.DIRLConfig(cell_m=3.0, x_range_m=(-10.0, 150.0))
    with pytest.raises(JaxraceError, match="DIRLConfig.eps"):
        B.DIRLConfig(eps=1.0)
    with pytest.raises(JaxraceError, match="MTPConfig.num_modes"):
        B.MTPConfig(num_modes=0)
    with pytest.raises(JaxraceError, match="CSPConfig.social_grid"):
        B.CSPConfig(social_grid=(2, 3))
    with pytest.raises(JaxraceError, match="MTPTrainConfig.model must be a MTPConfig"):
        LB.MTPTrainConfig(model=B.BCConfig())
    with pytest.raises(JaxraceError, match="unknown baseline 'tpp'"):
        LB.train_baseline("tpp", "/nonexistent", "/tmp/x")
    with pytest.raises(JaxraceError, match="takes a CSPTrainConfig"):
        LB.train_baseline("csp", "/nonexistent", "/tmp/x", LB.BCTrainConfig())


@dataclasses.dataclass
class _Batch:  # what fit's loss_fn sees from the loader: .tpp and .weight
    tpp: TPPFeatures
    weight: jnp.ndarray


jax.tree_util.register_dataclass(_Batch, data_fields=["tpp", "weight"], meta_fields=[])

DATA = [synth(32, seed=s) for s in range(4)]
DROP = {"bc": 0.85, "mtp": 1.0, "csp": 0.5, "dirl": 0.3}  # how far the loss must fall: BC ratio, others nats


@pytest.mark.parametrize("name", B.BASELINES)
def test_tiny_training_lowers_the_loss(name, tmp_path):
    model = make_planner(name, FC, CONFIGS[name], seed=0)
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)

    def batches(start):
        for n in itertools.count(start):
            yield _Batch(DATA[n % len(DATA)], jnp.ones(32))

    cfg = T.FitConfig(steps=60, seed=0, optim=T.OptimConfig(lr=3e-3, warmup_steps=5), log_every=10,
                      progress=False)
    res = T.fit(str(tmp_path / name), params, LB.make_loss_fn(graphdef, rest), batches, config=cfg)
    losses = [r["loss"] for r in res.history if r["split"] == "train"]
    assert all(np.isfinite(losses))
    if name == "bc":
        assert losses[-1] < DROP[name] * losses[0], losses
    else:
        assert losses[-1] < losses[0] - DROP[name], losses
    if name == "mtp":  # round trip through the planner folder
        trained = nnx.merge(graphdef, res.params, rest)
        save_planner(str(tmp_path / "saved"), name, trained)
        loaded_name, loaded = load_planner(str(tmp_path / "saved"))
        assert loaded_name == "mtp" and loaded.config == trained.config and loaded.feature_config == FC
        a = _outputs(*nnx.split(trained), DATA[0])
        b = _outputs(*nnx.split(loaded), DATA[0])
        np.testing.assert_array_equal(np.asarray(a[0]), np.asarray(b[0]))
        np.testing.assert_array_equal(np.asarray(a[1]), np.asarray(b[1]))


def test_config_round_trip():
    for cfg in (*CONFIGS.values(), LB.small_config("mtp")):
        assert config_from_dict(type(cfg), dataclasses.asdict(cfg)) == cfg
    with pytest.raises(JaxraceError, match="has no field"):
        config_from_dict(B.CSPConfig, {"bogus": 1})
