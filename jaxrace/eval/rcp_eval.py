"""Closed-loop laps on a fixed reference: tracking error and lap time per controller.

B solo laps start from the random states of :func:`jaxrace.control.laps.start_states`
around the reference, and :func:`jaxrace.control.laps.update_lap` measures
each one's lap time and mean tracking error |ey - ey_ref(s)|. A lap that
does not complete within the horizon (a spin, a retirement) counts as not
finished: it has no lap time, and its tracking error is left out of the
averages. The laps are split over the local devices (as the simulator splits
races, :mod:`jaxrace.race.devices`); laps do not interact, so the figures are
those of one device up to float rounding.

:func:`rcp_table` is the study's Table II, extended: the forward controller
alone, with the supervised residual, with the fine-tuned residual, with
learned Q/R (alone and with the residual), on the race line and the centre
line. :func:`prepare_policies` makes what it needs in a work folder (dataset,
supervised run, fine-tuning, Q/R learning), each step cached.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import time

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from flax import struct

from jaxrace.config import number
from jaxrace.control.forward import ForwardConfig, Reference, make_forward_controller
from jaxrace.control.laps import LapConfig, init_lap, start_states, update_lap
from jaxrace.data.generate import GenerateConfig, generate
from jaxrace.errors import JaxraceError
from jaxrace.learn.finetune import ClosedLoop, FinetuneConfig
from jaxrace.learn.rcp import RCPConfig, train_rcp_on_dataset
from jaxrace.models.rcp import split_model
from jaxrace.policies.rcp import REFERENCES, Policy, load_policy, make_reference, policy_driver, residual_fn
from jaxrace.race.devices import over_devices, put_races, split_devices
from jaxrace.race.rollout import Driver, params_axes
from jaxrace.race.state import RaceConfig, RaceParams, RaceState
from jaxrace.race.step import race_step
from jaxrace.race.tracks import race_track
from jaxrace.track.frenet import interp_periodic
from jaxrace.track.track import Track
from jaxrace.vehicle.params import VehicleParams, av21

TABLE_FILE = "rcp_table"


@struct.dataclass
class LapResult:
    """Per-lap results (leading axis B).

    Attributes:
      tracking_error: (B,) mean |ey - ey_ref| over the lap, m.
      lap_time: (B,) s, nan where the lap did not finish.
      finished: (B,) bool.
      s0: (B,) start progress, m.
    """

    tracking_error: jnp.ndarray
    lap_time: jnp.ndarray
    finished: jnp.ndarray
    s0: jnp.ndarray


def horizon_steps(track: Track, ref: Reference, config: LapConfig) -> int:
    """Simulated steps: ``horizon_factor`` times the reference's lap time."""
    v = np.maximum(np.asarray(ref.v, np.float64), 1.0)
    lap = float(np.sum(float(track.ds) / v))
    return int(math.ceil(config.horizon_factor * lap / config.race.dt))


@functools.partial(jax.jit, static_argnames=("driver", "num_steps", "race_config", "devices"))
def _lap_rollouts(params: RaceParams, state: RaceState, ref_ey, driver: Driver, num_steps: int,
                  race_config: RaceConfig, devices: tuple | None = None):
    def one(p: RaceParams, st: RaceState, ref_ey):
        track = p.track
        ds0 = driver.init(jr.PRNGKey(0), p, st)

        def body(carry, i):
            race, dstate, m = carry
            controls, dstate = driver.act(dstate, p, race, jr.fold_in(jr.PRNGKey(0), i))
            err = jnp.abs(race.ey - interp_periodic(track, ref_ey, race.s))
            new, _ = race_step(p, race, controls, race_config)
            m = update_lap(m, track.length, st.s, race.t, race_config.dt, race.s, new.s, err, race.active & new.active)
            return (new, dstate, m), None

        (_, _, m), _ = jax.lax.scan(body, (st, ds0, init_lap(st.active.shape[0])), jnp.arange(num_steps))
        return m

    axes = params_axes(params)
    laps = jax.vmap(one, in_axes=(axes, 0, None))
    if devices is None:
        return laps(params, state, ref_ey)
    return over_devices(laps, (axes, 0, None), 0, devices)(params, state, ref_ey)


def run_laps(track: Track, driver: Driver, ref: Reference, config: LapConfig = LapConfig(),
             vehicle: VehicleParams | None = None) -> LapResult:
    """Runs B laps of ``driver`` from random starts around ``ref`` and measures them.

    Args:
      track: the track.
      driver: a Driver (it sees one car per race).
      ref: the reference the tracking error is measured to (the one the driver tracks).
      config: the lap settings.
      vehicle: car parameters (AV-21 defaults).

    Returns:
      :class:`LapResult` (host arrays).
    """
    vehicle = av21() if vehicle is None else vehicle
    params, state = start_states(jr.PRNGKey(config.seed), track, ref, vehicle, config)
    devices = split_devices(config.num_laps)
    split = devices if len(devices) > 1 else None
    if split:
        params, state = put_races((params, state), (params_axes(params), 0), devices)
    m = _lap_rollouts(params, state, ref.ey, driver, horizon_steps(track, ref, config), config.race, split)
    m = jax.tree.map(lambda x: np.asarray(x)[:, 0], m)
    err = m.err_sum / np.maximum(m.steps, 1)
    return LapResult(tracking_error=err, lap_time=np.where(m.done, m.lap_time, np.nan), finished=m.done,
                     s0=np.asarray(state.s)[:, 0])


def summarize(result: LapResult) -> dict:
    """Averages over the finished laps: tracking_error_m, lap_time_s, laps, laps_run."""
    fin = np.asarray(result.finished)
    n = int(fin.sum())
    mean = lambda a: float(np.mean(np.asarray(a)[fin])) if n else float("nan")  # noqa: E731
    return {"tracking_error_m": round(mean(result.tracking_error), 4), "lap_time_s": round(mean(result.lap_time), 3),
            "laps": n, "laps_run": int(fin.size)}


# ---------------------------------------------------------------------------
# Controllers and the table.


def controller_driver(track: Track, policy: Policy | None, reference: str,
                      forward_config: ForwardConfig = ForwardConfig(), vehicle: VehicleParams | None = None):
    """The Driver and Reference of a policy (None: the forward controller alone) on ``reference``."""
    vehicle = av21() if vehicle is None else vehicle
    ref = make_reference(track, reference, vehicle)
    q = r = res = None
    if policy is not None:
        q, r = policy.q, policy.r
        if policy.model is not None:
            res = residual_fn(*split_model(policy.model))
    ctrl = make_forward_controller(vehicle, forward_config, q=q, r=r)
    return policy_driver(track, res, ctrl, ref, forward_config), ref


def evaluate_controllers(track: Track, policies: dict[str, Policy | None], references=REFERENCES,
                         config: LapConfig = LapConfig(), log=None) -> list[dict]:
    """Table rows: one per (controller, reference), the same start states for all."""
    rows = []
    for reference in references:
        for name, policy in policies.items():
            t0 = time.perf_counter()
            driver, ref = controller_driver(track, policy, reference)
            row = {"controller": name, "track": track.name, "reference": reference,
                   **summarize(run_laps(track, driver, ref, config))}
            rows.append(row)
            if log:
                log(f"  {name:>15s} {reference:>10s}: {row['tracking_error_m']:.3f} m, {row['lap_time_s']:.3f} s, "
                    f"{row['laps']}/{row['laps_run']} laps ({time.perf_counter() - t0:.0f} s)")
    return rows


def with_changes(rows: list[dict]) -> list[dict]:
    """Adds the change against the forward controller on the same reference (%)."""
    base = {r["reference"]: r for r in rows if r["controller"] == "forward"}
    out = []
    for r in rows:
        b = base.get(r["reference"])
        r = dict(r)
        if b is not None and b["tracking_error_m"] > 0:
            r["tracking_error_change_pct"] = round(100 * (r["tracking_error_m"] / b["tracking_error_m"] - 1), 2)
            r["lap_time_change_pct"] = round(100 * (r["lap_time_s"] / b["lap_time_s"] - 1), 3)
        out.append(r)
    return out


def to_markdown(rows: list[dict]) -> str:
    """The table as GitHub markdown."""
    head = "| controller | track | reference | tracking error (m) | lap time (s) | laps | error vs forward | lap vs forward |"
    lines = [head, "|---|---|---|---:|---:|---:|---:|---:|"]
    for r in rows:
        de = r.get("tracking_error_change_pct")
        dl = r.get("lap_time_change_pct")
        lines.append(f"| {r['controller']} | {r['track']} | {r['reference']} | {r['tracking_error_m']:.3f} | "
                     f"{r['lap_time_s']:.3f} | {r['laps']}/{r['laps_run']} | "
                     f"{'' if de is None else f'{de:+.1f} %'} | {'' if dl is None else f'{dl:+.2f} %'} |")
    return "\n".join(lines)


def save_table(rows: list[dict], out_dir: str) -> tuple[str, str]:
    """Writes ``rcp_table.json`` and ``rcp_table.md`` under ``out_dir``; returns their paths."""
    os.makedirs(out_dir, exist_ok=True)
    js, md = os.path.join(out_dir, TABLE_FILE + ".json"), os.path.join(out_dir, TABLE_FILE + ".md")
    with open(js, "w") as f:
        json.dump(rows, f, indent=1)
    with open(md, "w") as f:
        f.write(to_markdown(rows) + "\n")
    return js, md


def load_checkpoints(paths: dict[str, str]) -> dict[str, Policy | None]:
    """Controllers from policy folders by name (plus the forward controller)."""
    out: dict[str, Policy | None] = {"forward": None}
    for name, path in paths.items():
        out[name] = load_policy(path)
    return out


# ---------------------------------------------------------------------------
# From nothing: data, supervised residual, fine-tuning, Q/R, the table.


@dataclasses.dataclass(frozen=True)
class TableConfig:
    """The reduced-scale pipeline of ``jaxrace evaluate rcp`` (static).

    Attributes:
      hours: car-hours of demonstrations generated.
      max_cars, solo_fraction, episode_steps, races_per_shard: dataset shape
        (solo-heavy, long episodes: most samples are then on the race line,
        the ones the residual is trained on; see :mod:`jaxrace.learn.rcp`).
      seed: data, training and start states.
      rcp: supervised training settings (None: the defaults with ``seed``).
      finetune: closed-loop settings (fine-tuning and Q/R learning, on the race
        line; None: the defaults with ``seed``).
      laps: evaluation laps.
      references: the fixed references evaluated.
      closed_loop: run the fine-tuning and Q/R learning (False: table of
        forward and rcp only).
    """

    hours: float = 0.3
    max_cars: int = 3
    solo_fraction: float = 0.6
    episode_steps: int = 3000
    races_per_shard: int = 64
    seed: int = 0
    rcp: RCPConfig | None = None
    finetune: FinetuneConfig | None = None
    laps: LapConfig = LapConfig()
    references: tuple[str, ...] = REFERENCES
    closed_loop: bool = True

    def __post_init__(self):
        if self.rcp is None:
            object.__setattr__(self, "rcp", RCPConfig(seed=self.seed))
        if self.finetune is None:
            object.__setattr__(self, "finetune", FinetuneConfig(seed=self.seed))
        bad = [r for r in self.references if r not in REFERENCES]
        if bad or not self.references:
            raise JaxraceError(f"references must be a non-empty subset of {REFERENCES}, got {self.references!r}")
        number("hours", self.hours, 0, low_open=True, what="positive")


def _cached_policy(folder: str) -> Policy | None:
    path = os.path.join(folder, "policy")
    if os.path.isfile(os.path.join(path, "policy.json")):
        return load_policy(path)
    return None


CLOSED_LOOP_STAGES = ("rcp_finetuned", "learned_qr", "rcp_learned_qr")


def prepare_policies(track_name: str, work_dir: str, config: TableConfig | None = None, *, progress: bool = True,
                     log=print, stages: tuple[str, ...] = CLOSED_LOOP_STAGES) -> dict[str, Policy | None]:
    """Makes (or reuses) every controller of the table in ``work_dir``.

    Layout: ``data/`` (dataset), ``rcp/`` (supervised run), ``rcp_finetuned/``,
    ``learned_qr/``, ``rcp_learned_qr/`` (closed-loop runs), each with a
    ``policy/`` folder; a step whose policy exists is skipped. ``stages``:
    the closed-loop runs made (a subset of :data:`CLOSED_LOOP_STAGES`;
    ``rcp_learned_qr`` needs ``rcp_finetuned``).
    """
    unknown = set(stages) - set(CLOSED_LOOP_STAGES)
    if unknown or ("rcp_learned_qr" in stages and "rcp_finetuned" not in stages):
        raise JaxraceError(f"stages must be among {CLOSED_LOOP_STAGES} (rcp_learned_qr with rcp_finetuned), "
                           f"got {stages}")
    config = TableConfig() if config is None else config
    os.makedirs(work_dir, exist_ok=True)
    track = race_track(track_name)
    policies: dict[str, Policy | None] = {"forward": None}
    t0 = time.perf_counter()
    sup_dir = os.path.join(work_dir, "rcp")
    sup = _cached_policy(sup_dir)
    if sup is None:
        data_dir = os.path.join(work_dir, "data")
        gen = GenerateConfig(hours=config.hours, track=track_name, max_cars=config.max_cars,
                             solo_fraction=config.solo_fraction, episode_steps=config.episode_steps,
                             races_per_shard=config.races_per_shard, seed=config.seed,
                             episodes_per_start=1)  # (solo-heavy long episodes: every race a start of its own)
        generate(data_dir, gen, progress=progress, log=log)
        log(f"data ready ({time.perf_counter() - t0:.0f} s)")
        model, _ = train_rcp_on_dataset(data_dir, sup_dir, config.rcp, progress=progress, log=log)
        sup = Policy(model=model)
        log(f"supervised residual trained ({time.perf_counter() - t0:.0f} s)")
    policies["rcp"] = sup
    if not config.closed_loop:
        return policies
    cached = {n: _cached_policy(os.path.join(work_dir, n)) for n in CLOSED_LOOP_STAGES if n in stages}
    missing = [n for n, p in cached.items() if p is None]
    if missing:
        learner = ClosedLoop(track, sup.model, config.finetune)
        if "rcp_finetuned" in missing:
            cached["rcp_finetuned"], _ = learner.finetune_residual(
                sup, run_dir=os.path.join(work_dir, "rcp_finetuned"), progress=progress)
            log(f"residual fine-tuned through the simulator ({time.perf_counter() - t0:.0f} s)")
        if "learned_qr" in missing:
            cached["learned_qr"], _, _ = learner.learn_qr(None, run_dir=os.path.join(work_dir, "learned_qr"),
                                                          progress=progress)
            log(f"Q/R learned through the DARE ({time.perf_counter() - t0:.0f} s)")
        if "rcp_learned_qr" in missing:
            cached["rcp_learned_qr"], _, _ = learner.learn_qr(
                cached["rcp_finetuned"], run_dir=os.path.join(work_dir, "rcp_learned_qr"), progress=progress)
            log(f"Q/R learned with the fine-tuned residual ({time.perf_counter() - t0:.0f} s)")
    policies.update(cached)
    return policies


def rcp_table(track_name: str, work_dir: str, config: TableConfig | None = None, *,
              checkpoints: dict[str, str] | None = None, progress: bool = True, log=print) -> list[dict]:
    """The table rows (with changes against the forward controller), saved under ``work_dir``.

    Args:
      track_name: ``lvms``, ``procedural:<seed>`` or a track file.
      work_dir: cache folder (data, runs, the table).
      config: the pipeline's scale.
      checkpoints: name -> policy folder: evaluate these (plus the forward
        controller) instead of making the controllers.
    """
    config = TableConfig() if config is None else config
    track = race_track(track_name)
    if checkpoints:
        policies = load_checkpoints(checkpoints)
    else:
        policies = prepare_policies(track_name, work_dir, config, progress=progress, log=log)
    log(f"evaluating {len(policies)} controllers x {len(config.references)} references, "
        f"{config.laps.num_laps} laps each")
    rows = with_changes(evaluate_controllers(track, policies, config.references, config.laps, log=log))
    save_table(rows, work_dir)
    return rows
