"""Integrator convergence and cost of the vehicle model.

For each candidate (scheme, substeps) at dt = 0.01 s, runs a set of
aggressive manoeuvres from 80 m/s with the JAX model (float32, jit, scan over
time, vmap over manoeuvres) and compares it with a fine-step RK4 solution of
the same equations (NumPy float64 reference, `REF_SUBSTEPS` = 64 substeps per 0.01 s). The
same candidate in float64 NumPy is also compared, which separates the
discretisation error from float32 rounding. Then times one jitted, vmapped
step over a large batch of cars, candidates in turn (round robin) so that
load from other processes on a shared machine hits them alike; compare the
candidates within one run, not absolute numbers across runs.

Prints a JSON line describing the reference (with its own error against
half as many substeps), then one per candidate:
    {"scheme", "substeps", "dt", "max_pos_err_m", "max_speed_err_mps",
     "max_yaw_err_rad", "max_pos_err_f64_m", "beyond_limit_pos_err_m",
     "beyond_limit_speed_err_mps", "per_manoeuvre_pos_err_m",
     "ns_per_car_step" (best of 30 rounds, per-car parameters),
     "ns_per_car_step_median", "ns_per_car_step_shared_params", "batch",
     "compile_s", "cpu_count", "device"}
(the max_* errors over the manoeuvres within the grip limit), and a final
{"chosen": ...} line with `dynamics.DEFAULT_SCHEME/SUBSTEPS`.

Usage: python benchmarks/integrator_convergence.py [--batch 45056] [--quick]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxrace.results import Rows, add_save_option, run_program
from jaxrace.vehicle import dynamics as D
from jaxrace.vehicle import params as P
from jaxrace.vehicle import reference as R

DT = 0.01
DURATION_S = 4.0
V0 = 80.0
REF_SUBSTEPS = 64
NUM_WITHIN_LIMIT = 6
CANDIDATES = (
    ("euler", 1),
    ("euler", 2),
    ("euler", 4),
    ("midpoint", 1),
    ("heun", 1),
    ("midpoint", 2),
    ("heun", 2),
    ("rk4", 1),
)


def manoeuvres(num_steps: int):
    """Control and road sequences (num_man, T, 2) and (num_man, 5), names.

    The first `NUM_WITHIN_LIMIT` stay within the tyres' grip (the car does not
    spin), the rest go beyond it; there the motion is chaotic, errors grow
    with the sensitivity of the spin, and they are reported but not used to
    choose the scheme.
    """
    t = np.arange(num_steps) * DT
    on = lambda t0: (t >= t0).astype(float)  # noqa: E731
    zero = 0.0 * t
    specs = {
        # step steer to about 2 g, coasting
        "step_steer": (0.02 * on(0.2), zero, 0.0),
        # 1 Hz slalom under throttle
        "sine_steer": (0.025 * np.sin(2 * math.pi * 1.0 * t), 5.0 + zero, 0.0),
        # turn in, then brake hard mid-corner
        "brake_in_turn": (0.01 * on(0.2), -10.0 * on(1.0), 0.0),
        # double lane change with a throttle lift
        "lane_change": (
            0.02 * (on(0.3) - 2 * on(0.8) + on(1.3)),
            3.0 - 8.0 * on(0.8) + 8.0 * on(1.6),
            0.0,
        ),
        # slow weave, trail braking then full throttle
        "trail_brake_weave": (0.03 * np.sin(2 * math.pi * 0.5 * t), -6.0 + 16.0 * on(2.0), 0.0),
        # 20 deg banked left turn at full throttle
        "banked_throttle": (0.02 * on(0.2), 10.0 + zero, math.radians(20.0)),
        # beyond the limit: full brake mid-corner (spins)
        "brake_spin": (0.015 * on(0.2), -13.0 * on(1.0), 0.0),
        # beyond the limit: slalom at the grip limit, throttle and brake
        "limit_slalom": (
            0.04 * np.sin(2 * math.pi * 0.7 * t),
            10.0 * np.sign(np.sin(2 * math.pi * 0.35 * t)),
            0.0,
        ),
    }
    names = list(specs)
    controls = np.stack([np.stack([s, a], -1) for s, a, _ in specs.values()])
    road = np.array([[bank, 0.0, 1.0, 1.0, 1.0] for _, _, bank in specs.values()])
    return names, controls, road


def initial_state(num: int) -> np.ndarray:
    s = np.zeros((num, 8))
    s[:, 3] = V0
    return s


def run_reference(params, controls, road, substeps, scheme):
    num, steps, _ = controls.shape
    s = initial_state(num)
    out = np.empty((steps + 1, num, 8))
    out[0] = s
    for k in range(steps):
        s = R.reference_step_batch(params, s, controls[:, k], road, DT, substeps, scheme)
        out[k + 1] = s
    return out


def make_jax_rollout(scheme, substeps):
    def rollout(params, s0, controls, road):
        def body(s, u):
            s = D.step(params, s, D.Controls(u[0], u[1]), road, DT, substeps, scheme)
            return s, s

        _, traj = jax.lax.scan(body, s0, controls)
        return traj

    def batched(params, s0, controls, road):
        return jax.vmap(rollout, in_axes=(None, 0, 0, 0))(params, s0, controls, road)

    return jax.jit(batched)


def run_jax(params, controls, road, scheme, substeps):
    num = controls.shape[0]
    s0 = initial_state(num)
    f = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    s0 = D.CarState(*[f(s0[:, i]) for i in range(8)])
    rd = D.Road(*[f(road[:, i]) for i in range(5)])
    traj = make_jax_rollout(scheme, substeps)(params, s0, f(controls), rd)
    traj = R.state_to_array(traj)  # (num, T, 8)
    return np.concatenate([R.state_to_array(s0)[:, None], traj], 1).transpose(1, 0, 2)


def errors(a, b):
    pos = np.hypot(a[..., 0] - b[..., 0], a[..., 1] - b[..., 1]).max(0)
    spd = np.abs(np.hypot(a[..., 3], a[..., 4]) - np.hypot(b[..., 3], b[..., 4])).max(0)
    dyaw = a[..., 2] - b[..., 2]
    yaw = np.abs((dyaw + math.pi) % (2 * math.pi) - math.pi).max(0)
    return pos, spd, yaw


def make_timed_step(params, scheme, substeps, batch, shared=False):
    """A jitted, vmapped step over ``batch`` cars and its arguments.

    ``shared``: one parameter set for all cars (vmap in_axes=None) instead of
    a leading car axis; it saves reading ~35 parameter arrays per fused loop.
    """
    rng = np.random.default_rng(0)
    f = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    pb = params if shared else P.broadcast(params, batch)
    s = D.CarState(
        x=f(rng.normal(size=batch) * 100),
        y=f(rng.normal(size=batch) * 100),
        yaw=f(rng.uniform(-3, 3, batch)),
        vx=f(rng.uniform(0, 85, batch)),
        vy=f(rng.normal(size=batch)),
        r=f(rng.normal(size=batch) * 0.2),
        steer=f(rng.normal(size=batch) * 0.05),
        ax=f(rng.normal(size=batch) * 3),
    )
    u = D.Controls(f(rng.normal(size=batch) * 0.1), f(rng.normal(size=batch) * 5))
    road = jax.tree.map(lambda v: jnp.broadcast_to(v, (batch,)), D.flat_road())
    g = jax.jit(
        jax.vmap(
            lambda p_, s_, u_, r_: D.step(p_, s_, u_, r_, DT, substeps, scheme),
            in_axes=(None if shared else 0, 0, 0, 0),
        )
    )
    args = (pb, s, u, road)
    t0 = time.perf_counter()
    jax.block_until_ready(g(*args))
    return g, args, time.perf_counter() - t0


def time_round_robin(timed, rounds=30, iters=10):
    """Per-call seconds of each (g, args): min and median over rounds.

    Candidates are timed in turn within each round, so load from other
    processes on a shared machine hits them alike.
    """
    samples = [[] for _ in timed]
    for _ in range(rounds):
        for i, (g, args) in enumerate(timed):
            t0 = time.perf_counter()
            for _ in range(iters):
                out = g(*args)
            jax.block_until_ready(out)
            samples[i].append((time.perf_counter() - t0) / iters)
    return [(min(x), float(np.median(x))) for x in samples]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=45056)
    ap.add_argument("--quick", action="store_true", help="fewer candidates, no timing")
    add_save_option(ap, "integrator_convergence")
    args = ap.parse_args()
    results = Rows("integrator_convergence", args.save)  # (saved together at the end)

    params = P.av21()
    steps = int(round(DURATION_S / DT))
    names, controls, road = manoeuvres(steps)
    truth = run_reference(params, controls, road, REF_SUBSTEPS, "rk4")
    half = run_reference(params, controls, road, REF_SUBSTEPS // 2, "rk4")
    ref_pos, ref_spd, _ = errors(half, truth)
    results.print({
        "reference": f"numpy float64 rk4 x{REF_SUBSTEPS}",
        "self_check_vs_half_substeps_pos_err_m": float(ref_pos[:NUM_WITHIN_LIMIT].max()),
        "self_check_beyond_limit_pos_err_m": float(ref_pos[NUM_WITHIN_LIMIT:].max()),
        "manoeuvres": names,
        "within_limit": names[:NUM_WITHIN_LIMIT],
    })
    device = jax.devices()[0].device_kind
    cands = CANDIDATES[:4] if args.quick else CANDIDATES
    records = []
    for scheme, substeps in cands:
        jx = run_jax(params, controls, road, scheme, substeps)
        f64 = run_reference(params, controls, road, substeps, scheme)
        pos, spd, yaw = errors(jx, truth)
        pos64, _, _ = errors(f64, truth)
        k = NUM_WITHIN_LIMIT
        records.append({
            "scheme": scheme,
            "substeps": substeps,
            "dt": DT,
            "duration_s": DURATION_S,
            "v0_mps": V0,
            "max_pos_err_m": float(pos[:k].max()),
            "max_speed_err_mps": float(spd[:k].max()),
            "max_yaw_err_rad": float(yaw[:k].max()),
            "max_pos_err_f64_m": float(pos64[:k].max()),
            "beyond_limit_pos_err_m": float(pos[k:].max()),
            "beyond_limit_speed_err_mps": float(spd[k:].max()),
            "per_manoeuvre_pos_err_m": {n: round(float(e), 5) for n, e in zip(names, pos)},
        })
    if not args.quick:
        timed, compile_s = [], []
        for scheme, substeps in cands:
            for shared in (False, True):
                g, a, c = make_timed_step(params, scheme, substeps, args.batch, shared)
                timed.append((g, a))
                compile_s.append(c)
        times = time_round_robin(timed)
        for i, rec in enumerate(records):
            (t_min, t_med), (s_min, s_med) = times[2 * i], times[2 * i + 1]
            ns = lambda t: round(t / args.batch * 1e9, 2)  # noqa: E731
            rec.update(
                ns_per_car_step=ns(t_min),
                ns_per_car_step_median=ns(t_med),
                ns_per_car_step_shared_params=ns(s_min),
                batch=args.batch,
                compile_s=round(compile_s[2 * i], 2),
                cpu_count=os.cpu_count(),
            )
    for rec in records:
        rec["device"] = device
    results.print(*records)
    results.emit({"chosen": {"scheme": D.DEFAULT_SCHEME, "substeps": D.DEFAULT_SUBSTEPS}})


if __name__ == "__main__":
    from jaxrace._runtime import use_huge_pages

    use_huge_pages()  # (starts the program again once; jaxrace._runtime)
    sys.exit(run_program(main))
