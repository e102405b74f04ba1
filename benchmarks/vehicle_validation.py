"""The car model against the AV-21's identified data and published behaviour.

Prints one JSON line per figure; with ``--save`` appends them to
``benchmarks/results/vehicle_validation.jsonl`` through
:func:`jaxrace.results.save`. Every row has ``quantity`` and its conditions,
the value with its unit in the key, and ``bound_*`` keys where the car is
checked against a published bound (``within_bound`` says whether it holds):

* ``cornering_stiffness``: per axle at static load (`cornering_stiffness`),
  beside the identified single-track model's slope at its zero-force slip
  angle (the target, see :mod:`jaxrace.vehicle.identified`), its slope at
  zero slip and its ``B C D``; bound +-10 % of the target;
* ``tyre_peak_slip``: where each axle's lateral curve peaks, how much of the
  peak it keeps at 30 and 90 deg, beside the identified fit's peak;
* ``understeer_gradient``: steady-state ``d(delta - L r / vx) / d(vx r)`` from
  a slow steering ramp at constant speed (20, 40, 70 m/s), a least-squares
  slope over lateral accelerations 0.5-3 m/s^2, for jaxrace's car and for the
  identified model (from its straight-running trim), with jaxrace's
  linear-bicycle figure with the axle stiffness of steady running at that
  speed (`cornering_stiffness(veh, v)`: downforce, and the load transfer of
  the drive force that holds the speed);
* ``coast_down``: deceleration with the throttle closed in gear on a flat
  road, every 5 m/s from 10 to 80 m/s (the model's derivative), and the
  mean over the 10-15 and 15-20 m/s bands of a simulated coast (speed lost
  over time taken, as a log would give it), bound 1.2-1.8 m/s^2;
* ``step_steer``: yaw rate and lateral velocity for 2 s after a 0.02 rad step
  of the steering command at 20, 40 and 70 m/s (speed held), jaxrace beside
  the identified model driven by the same road-wheel angle (added to its
  trim steer) at the same speed, with the RMSE between them; the same for a
  small step that asks about 2 m/s^2 (the tyres' linear range at every
  speed);
* ``top_speed``: flat out on a flat road from 60 m/s for 60 s, beside the
  same car without the drivetrain drag (power and drag area alone), bound
  +-2 %;
* ``lap_estimate``: the LVMS race line's speed-profile lap time.

Usage: python benchmarks/vehicle_validation.py [--save]
"""

from __future__ import annotations

import argparse
import json
import sys

import jax
import jax.numpy as jnp
import numpy as np

from jaxrace.race.tracks import race_track
from jaxrace.results import save
from jaxrace.vehicle import dynamics as D
from jaxrace.vehicle import identified as I
from jaxrace.vehicle import params as P

DT = D.DEFAULT_DT
SPEEDS_MPS = (20.0, 40.0, 70.0)
STEP_STEER_RAD = 0.02
STEP_DURATION_S = 2.0
STEP_LINEAR_AY_MPS2 = 2.0
RAMP_DURATION_S = 20.0
RAMP_AY_MPS2 = 4.0  # lateral acceleration the ramp ends at (linear-bicycle estimate)
FIT_AY_MPS2 = (0.5, 3.0)
SPEED_GAIN = 2.0  # 1/s, the speed hold's proportional gain
STIFFNESS_BOUND_REL = 0.10
COAST_BOUND_MPS2 = (1.2, 1.8)
# The real car's coast-down: a public log of the car at LVMS and on a road course.
COAST_REAL_MPS2 = {(10.0, 15.0): 1.4, (15.0, 20.0): 1.6}
TOP_SPEED_BOUND_REL = 0.02


def _rollout(veh, steer_cmd, v_hold, v0):
    """Cars (B,) from straight running at ``v0``; steer commands (B, T); speed held at ``v_hold`` (B,).

    accel = SPEED_GAIN (v_hold - vx) + resistance_accel(vx). Returns the
    trajectory as NumPy arrays of shape (B, T) per `CarState` field.
    """

    @jax.jit
    def run(steer_cmd, v_hold, v0):
        def one(steer_seq, v_t, v_0):
            def body(s, steer):
                accel = SPEED_GAIN * (v_t - s.vx) + P.resistance_accel(veh, s.vx)
                s = D.step(veh, s, D.Controls(steer, accel), D.flat_road())
                return s, s

            s0 = D.make_state(vx=v_0, ax=P.resistance_accel(veh, v_0))
            return jax.lax.scan(body, s0, steer_seq)[1]

        return jax.vmap(one)(steer_cmd, v_hold, v0)

    f = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    traj = run(f(steer_cmd), f(v_hold), f(v0))
    return jax.tree.map(lambda a: np.asarray(a, np.float64), traj)


def stiffness_rows(veh):
    ident = I.axle_stiffness()
    cf, cr = (float(c) for c in P.cornering_stiffness(veh))
    rows = []
    for axle, value in (("front", cf), ("rear", cr)):
        k = ident[axle]
        target = k["at_zero_force"]
        rel = value / target - 1.0
        rows.append({
            "quantity": "cornering_stiffness", "axle": axle, "load": "static",
            "value_n_per_rad": round(value, 1),
            "identified_at_zero_force_n_per_rad": round(target, 1),
            "identified_at_zero_slip_n_per_rad": round(k["at_zero_slip"], 1),
            "identified_bcd_n_per_rad": round(k["bcd"], 1),
            "rel_diff": round(rel, 4), "bound_rel": STIFFNESS_BOUND_REL,
            "within_bound": bool(abs(rel) <= STIFFNESS_BOUND_REL),
        })
    return rows


def tyre_rows(veh):
    """Peak slip angle and force retention of the default lateral curves, beside the identified fit's."""
    alpha = np.linspace(0.0, 0.5 * np.pi, 157081)  # 1e-5 rad apart
    rows = []
    for axle, (b, c, e) in (("front", (veh.b_f, veh.c_f, veh.e_f)), ("rear", (veh.b_r, veh.c_r, veh.e_r))):
        f = np.asarray(D.magic_formula(jnp.asarray(alpha, jnp.float32), b, c, e), np.float64)
        i = int(np.argmax(f))
        ident = I.IdentifiedParams().axle(axle)
        f_id = I.lateral_force(alpha, *ident)
        rows.append({
            "quantity": "tyre_peak_slip", "axle": axle,
            "peak_slip_deg": round(float(np.degrees(alpha[i])), 3),
            "slip_at_90pct_of_peak_deg": round(float(np.degrees(alpha[int(np.argmax(f >= 0.9))])), 3),
            "force_at_30deg_of_peak": round(float(np.interp(np.radians(30.0), alpha, f)), 4),
            "force_at_90deg_of_peak": round(float(f[-1]), 4),
            "peak_over_load": round(float(veh.mu * (veh.d_f if axle == "front" else veh.d_r)), 4),
            "identified_peak_slip_deg": round(float(np.degrees(alpha[int(np.argmax(f_id))])), 3),
        })
    return rows


def _slope(x, y, lo, hi):
    keep = (x >= lo) & (x <= hi)
    if keep.sum() < 10:
        return float("nan")
    return float(np.polyfit(x[keep], y[keep], 1)[0])


def understeer_rows(veh):
    speeds = np.asarray(SPEEDS_MPS)
    steps = int(round(RAMP_DURATION_S / DT))
    t = (np.arange(steps) + 1) * DT
    wheelbase = float(veh.wheelbase)
    k_guess = 0.002  # rad per m/s^2: generous, so the ramp reaches the fit range at every speed
    peak = (wheelbase / speeds**2 + k_guess) * RAMP_AY_MPS2
    cmd = peak[:, None] * (t / RAMP_DURATION_S)[None, :]
    traj = _rollout(veh, cmd, speeds, speeds)
    ident = I.IdentifiedParams()
    m, lf, lr = float(veh.mass), float(veh.lf), float(veh.lr)
    rows = []
    for i, v in enumerate(speeds):
        delta, r, vx = traj.steer[i], traj.r[i], traj.vx[i]
        ay = vx * r
        k_jax = _slope(ay, delta - wheelbase * r / vx, *FIT_AY_MPS2)
        cf, cr = (float(c) for c in P.cornering_stiffness(veh, float(v)))  # the loads of steady running at v
        k_lin = m / wheelbase * (lr / cf - lf / cr)
        # The identified model on the same ramp of road-wheel angle, from its trim.
        delta0, vy0 = I.trim(ident, v)
        _, r_id = I.simulate(ident, delta0 + delta, v, DT, vy0=vy0)
        k_id = _slope(v * r_id, delta - ident.wheelbase * r_id / v, *FIT_AY_MPS2)
        rows.append({
            "quantity": "understeer_gradient", "speed_mps": float(v),
            "method": (f"steer ramp over {RAMP_DURATION_S:g} s, "
                       f"slope over ay {FIT_AY_MPS2[0]:g}-{FIT_AY_MPS2[1]:g} m/s^2"),
            "value_rad_per_mps2": round(k_jax, 6),
            "linear_bicycle_rad_per_mps2": round(k_lin, 6),
            "identified_rad_per_mps2": round(k_id, 6),
            "identified_linear_rad_per_mps2": round(I.linear_understeer_gradient(ident), 6),
            "ramp_end_ay_mps2": round(float(ay[-1]), 3),
        })
    return rows


def _coast_band_means(veh, bands):
    """Coast from above the top band with a closed throttle; mean deceleration per band (m/s^2)."""
    v_start = max(hi for _, hi in bands) + 0.5
    steps = int(round(120.0 / DT))  # long enough for a car with no engine braking (0.3 m/s^2)

    @jax.jit
    def coast(v0):
        def body(s, _):
            s = D.step(veh, s, D.Controls(jnp.float32(0.0), jnp.float32(0.0)), D.flat_road())
            return s, s.vx

        return jax.lax.scan(body, D.make_state(vx=v0), None, length=steps)[1]

    v = np.concatenate([[v_start], np.asarray(coast(jnp.float32(v_start)), np.float64)])
    t = np.arange(len(v)) * DT
    out = {}
    for lo, hi in bands:
        if v[-1] > lo:
            out[(lo, hi)] = float("nan")  # never got that slow
            continue
        # v falls monotonically: time of crossing each band edge by interpolation.
        t_hi = np.interp(-hi, -v, t)
        t_lo = np.interp(-lo, -v, t)
        out[(lo, hi)] = (hi - lo) / (t_lo - t_hi)
    return out


def coast_rows(veh):
    rows = []
    speeds = np.arange(10.0, 80.0 + 1e-9, 5.0)
    for v in speeds:
        s = D.make_state(vx=float(v))
        d = D.derivatives(veh, s, D.Controls(jnp.float32(0.0), jnp.float32(0.0)), D.flat_road())
        decel = -float(d.vx)
        row = {"quantity": "coast_down", "speed_mps": float(v), "decel_mps2": round(decel, 4),
               "drivetrain_mps2": round(float(P.drivetrain_drag_force(veh, float(v)) / veh.mass), 4),
               "resistance_accel_mps2": round(float(P.resistance_accel(veh, float(v))), 4)}
        if COAST_BOUND_MPS2 and 10.0 <= v <= 20.0:
            row.update(bound_mps2=list(COAST_BOUND_MPS2),
                       within_bound=bool(COAST_BOUND_MPS2[0] <= decel <= COAST_BOUND_MPS2[1]))
        rows.append(row)
    for (lo, hi), mean in _coast_band_means(veh, list(COAST_REAL_MPS2)).items():
        rows.append({"quantity": "coast_down_band", "speed_band_mps": [lo, hi],
                     "method": "simulated coast, band width over time taken",
                     "mean_decel_mps2": round(mean, 4), "real_car_mps2": COAST_REAL_MPS2[(lo, hi)],
                     "bound_mps2": list(COAST_BOUND_MPS2),
                     "within_bound": bool(COAST_BOUND_MPS2[0] <= mean <= COAST_BOUND_MPS2[1])})
    return rows


def step_steer_rows(veh):
    speeds = np.asarray(SPEEDS_MPS)
    steps = int(round(STEP_DURATION_S / DT))
    wheelbase = float(veh.wheelbase)
    small = STEP_LINEAR_AY_MPS2 * wheelbase / speeds**2
    amplitudes = np.concatenate([np.full(len(speeds), STEP_STEER_RAD), small])
    both = np.concatenate([speeds, speeds])
    cmd = np.broadcast_to(amplitudes[:, None], (len(both), steps))
    traj = _rollout(veh, cmd, both, both)
    ident = I.IdentifiedParams()
    rows = []
    for i, (v, amp) in enumerate(zip(both, amplitudes)):
        delta = traj.steer[i]
        held = 0.5 * (delta + np.concatenate([[0.0], delta[:-1]]))  # the angle over each step
        vx = 0.5 * (traj.vx[i] + np.concatenate([[v], traj.vx[i, :-1]]))
        delta0, vy0_per_v = I.trim(ident, 1.0)
        vy_id, r_id = I.simulate(ident, delta0 + held, vx, DT, vy0=vy0_per_v * v)
        vy_id = vy_id - vy0_per_v * vx  # deviation from the trim's crab at the current speed
        finite = bool(np.all(np.isfinite(vy_id)) and np.all(np.isfinite(r_id)))
        # Body side-slip from straight running (the identified car's from its
        # trim's crab): far past a few degrees a car is sliding, and the
        # RMSE then measures a spin, not a difference in response.
        sideslip_id = np.arctan((vy_id + vy0_per_v * vx) / vx) - np.arctan(vy0_per_v)
        sideslip = np.arctan(traj.vy[i] / traj.vx[i])
        rmse = lambda a, b: float(np.sqrt(np.mean((a - b) ** 2)))  # noqa: E731
        rows.append({
            "quantity": "step_steer", "speed_mps": float(v), "steer_rad": round(float(amp), 6),
            "duration_s": STEP_DURATION_S,
            "kind": "0.02 rad" if i < len(speeds) else f"about {STEP_LINEAR_AY_MPS2:g} m/s^2",
            "yaw_rate_end_rad_s": round(float(traj.r[i, -1]), 5),
            "yaw_rate_peak_rad_s": round(float(np.max(np.abs(traj.r[i]))), 5),
            "lateral_velocity_end_mps": round(float(traj.vy[i, -1]), 5),
            "lateral_accel_end_mps2": round(float(traj.vx[i, -1] * traj.r[i, -1]), 4),
            "identified_yaw_rate_end_rad_s": round(float(r_id[-1]), 5) if finite else None,
            "identified_lateral_velocity_end_mps": round(float(vy_id[-1]), 5) if finite else None,
            "yaw_rate_rmse_rad_s": round(rmse(traj.r[i], r_id), 5) if finite else None,
            "lateral_velocity_rmse_mps": round(rmse(traj.vy[i], vy_id), 5) if finite else None,
            "peak_sideslip_rad": round(float(np.max(np.abs(sideslip))), 5),
            "identified_peak_sideslip_rad": round(float(np.max(np.abs(sideslip_id))), 5) if finite else None,
            "identified_finite": finite,
        })
    return rows


def _top_speed(veh):
    steps = int(round(60.0 / DT))

    @jax.jit
    def flat_out(v0):
        def body(s, _):
            s = D.step(veh, s, D.Controls(jnp.float32(0.0), jnp.float32(D.ACCEL_CMD_LIMIT)), D.flat_road())
            return s, s.vx

        return jax.lax.scan(body, D.make_state(vx=v0, ax=D.ACCEL_CMD_LIMIT), None, length=steps)[1]

    v = np.asarray(flat_out(jnp.float32(60.0)), np.float64)
    return float(v[-1]), float(v[-1] - v[-101])


def top_speed_rows(veh):
    v_top, last_second = _top_speed(veh)
    bare = veh.replace(engine_friction_nm=jnp.zeros_like(veh.engine_friction_nm),
                       engine_friction_slope=jnp.zeros_like(veh.engine_friction_slope),
                       driveline_drag=jnp.zeros_like(veh.driveline_drag))
    v_bare, _ = _top_speed(bare)
    rel = v_top / v_bare - 1.0
    return [{"quantity": "top_speed", "condition": "flat out, flat road, 60 s from 60 m/s",
             "value_mps": round(v_top, 3), "change_in_last_second_mps": round(last_second, 4),
             "without_drivetrain_drag_mps": round(v_bare, 3), "rel_diff": round(rel, 4),
             "bound_rel": TOP_SPEED_BOUND_REL, "within_bound": bool(abs(rel) <= TOP_SPEED_BOUND_REL)}]


def lap_rows(veh):
    track = race_track("lvms", vehicle=veh)
    return [{"quantity": "lap_estimate", "track": "lvms", "line": "race line speed profile",
             "value_s": round(track.lap_time_estimate(), 3),
             "max_speed_mps": round(float(np.max(np.asarray(track.raceline_v))), 3),
             "min_speed_mps": round(float(np.min(np.asarray(track.raceline_v))), 3)}]


def all_rows(veh=None):
    """Every row, for one car's parameters (AV-21 defaults when None)."""
    veh = P.av21() if veh is None else veh
    P.check_params(veh)
    rows = []
    for part in (stiffness_rows, tyre_rows, understeer_rows, coast_rows, step_steer_rows, top_speed_rows, lap_rows):
        rows.extend(part(veh))
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--save", action="store_true",
                    help="append the rows to benchmarks/results/vehicle_validation.jsonl")
    args = ap.parse_args(argv)
    rows = all_rows()
    for row in rows:
        print(json.dumps(row, sort_keys=True))
    if args.save:
        path = save("vehicle_validation", rows)
        print(f"appended {len(rows)} rows to {path}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
