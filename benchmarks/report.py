"""Turns the results files into ``docs/results.md`` and the README's headline table.

    python benchmarks/report.py            # write docs/results.md, its figures and the README block
    python benchmarks/report.py --check    # exit 1, naming the file, if one is not what it would write

Reads every ``benchmarks/results/<name>.jsonl`` (the lines the benchmarks and
evaluation commands append with ``--save``, :mod:`jaxrace.results`) and
writes one section per results file, its anchor the file's name
(``docs/results.md#sim_throughput``):

* one table per row kind with the latest result of each configuration, on
  each machine (device kind, CPU model, cores, backend) the file has results
  from, and the spread (min-max, n) of the repeated runs of that
  configuration on that machine where there are several;
* the conditions once per machine, and the commands that made the rows;
* the figures of :data:`FIGURES` (matplotlib, ``docs/figures/*.png``),
  drawn by :mod:`jaxrace.viz.results_plots` from the same rows. Each PNG
  carries the hash of the data it shows, and ``--check`` compares that hash
  with the data the results files hold now (pixels differ between
  matplotlib versions; the hash does not), so a stale picture fails the
  check like a stale table.

What is a configuration and what is a figure, with units and formatting, is
:data:`SPECS`; a results file without a spec gets a generic table (text and
yes/no fields as the configuration, numbers as figures), so a new benchmark
never breaks the report. The targets and bars the project has set are
:data:`TARGETS`, checked here against the latest results, and only here.
The README's block between ``<!-- results:begin -->`` and
``<!-- results:end -->`` is :data:`HEADLINES`, each figure with the command
that made it. Dates, commit ids and host names stay in the results files;
the Markdown carries none.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import pathlib
import sys
from typing import Any, Callable, Iterable, Mapping, Sequence

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # (run as a script from anywhere: the checkout's package)
    sys.path.insert(0, str(ROOT))

from jaxrace.errors import JaxraceError  # noqa: E402
from jaxrace.results import load  # noqa: E402

BEGIN = "<!-- results:begin -->"
END = "<!-- results:end -->"
REPORT_COMMAND = "python benchmarks/report.py"
MACHINE = ("device_kind", "cpu", "cores", "backend")
PRESENT = object()  # a `where` value: the field is there and not null


# ---------------------------------------------------------------------------
# What the tables hold.


@dataclasses.dataclass(frozen=True)
class Col:
    """One column: the row's field (``a.b`` reads a nested field), its header with the unit, its format.

    ``fmt`` is a format spec for numbers after multiplying by ``scale``;
    text is shown as it is, yes/no for booleans, ``-`` for a missing value.
    """

    key: str
    label: str
    fmt: str = ".4g"
    scale: float = 1.0

    def value(self, row: Mapping[str, Any]) -> Any:
        return field(row, self.key)

    def text(self, value: Any) -> str:
        if value is None:
            return "-"
        if isinstance(value, bool):
            return "yes" if value else "no"
        if isinstance(value, (int, float)):
            if isinstance(value, float) and not math.isfinite(value):
                return "-"
            value = value * self.scale if self.scale != 1.0 else value
            if self.fmt.endswith("d"):  # (a count: whole numbers only)
                return format(int(value), self.fmt) if float(value).is_integer() else format(value, "g")
            return format(value, self.fmt)
        if isinstance(value, (list, dict)):
            return json.dumps(value, sort_keys=True)
        return str(value)

    def render(self, row: Mapping[str, Any]) -> str:
        return cell(self.text(self.value(row)))


@dataclasses.dataclass(frozen=True)
class Table:
    """One table of a section: the rows ``where`` selects, their configuration and figures.

    ``spread``: the figure whose min-max over repeated runs is shown.
    """

    config: tuple[Col, ...]
    figures: tuple[Col, ...]
    where: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    spread: str | None = None
    title: str | None = None


@dataclasses.dataclass(frozen=True)
class Spec:
    """A results file's section: what it measures, the command that makes it, its tables."""

    what: str
    command: str
    tables: tuple[Table, ...]


def c(key: str, label: str | None = None, fmt: str = "", scale: float = 1.0) -> Col:
    """A configuration column (shown as it is unless ``fmt`` says otherwise)."""
    return Col(key, label or key, fmt, scale)


M = 1e-6  # (scale: millions)
# The host's load beside a timing: taken by the program when the timing started, or when the rows were saved.
LOAD_AT_START = Col("loadavg_1min", "load average", ".1f")
LOAD_AT_SAVE = Col("conditions.loadavg_1min", "load average", ".1f")
DRIVING = (Col("mean_lap_s", "mean lap (s)", ".3f"), Col("best_lap_s", "best lap (s)", ".3f"),
           Col("tracking_error_m", "tracking error (m)", ".3f"),
           Col("overtakes_per_car_per_10_laps", "overtakes per car per 10 laps", ".2f"),
           Col("contacts_caused_per_car_hour", "contacts caused per car-hour", ".2f"),
           Col("drafts", "drafts", ",d"), Col("defends", "defends", ",d"), Col("yields", "yields", ",d"),
           Col("spins", "spins", ",d"), Col("off_track_s", "off track (s)", ".1f"),
           Col("non_finite", "non-finite states", "d"))
CLOSED_LOOP = (Col("finish_rate", "finished", ".0%"), Col("clean_finish_rate", "finished clean", ".1%"),
               Col("lap_mean_s", "mean lap (s)", ".3f"), Col("position_change", "places gained", "+.2f"),
               Col("overtakes_made", "overtakes made", ".2f"), Col("overtakes_suffered", "overtakes suffered", ".2f"),
               Col("contacts_caused", "contacts caused", ".3f"), Col("off_track_s", "off track (s)", ".2f"),
               Col("courtesy", "courtesy", ".1f"), Col("courtesy_weaves", "weaves", ".2f"),
               Col("latency_ms", "driver step (ms)", ".1f"))
CLOSED_LOOP_NOTE = ("Per car per race; the opponents pooled; a clean finish is one with no contact the car caused; "
                    "the courtesy score and what it charges: `jaxrace.eval.courtesy`.")
RCP = (Col("tracking_error_m", "tracking error (m)", ".3f"), Col("lap_time_s", "lap (s)", ".3f"),
       Col("laps", "laps", "d"), Col("tracking_error_change_pct", "error vs forward (%)", "+.1f"),
       Col("lap_time_change_pct", "lap vs forward (%)", "+.2f"))

SPECS: dict[str, Spec] = {
    "sim_throughput": Spec(
        "Car-steps per second of the whole race step (road, slipstream, vehicle model, collisions, walls, laps) "
        "on random packs on the LVMS oval, against the float64 NumPy reference on the same start.",
        "python benchmarks/sim_throughput.py --races 4096 --cars 11 --save",
        (Table((c("races"), c("cars"), c("steps"), c("devices"), c("block")),
               (Col("car_steps_per_s", "M car-steps/s", ".2f", M),
                Col("median_car_steps_per_s", "median (M/s)", ".2f", M),
                Col("ratio", "x NumPy", ".1f"),
                Col("cpu_ns_per_car_step", "CPU ns per car-step", ".0f"),
                Col("devices_speedup_median", "x one device", ".2f"),
                Col("blocks_speedup_median", "x unblocked", ".2f"),
                Col("compile_s", "compile (s)", ".1f"), LOAD_AT_START),
               spread="car_steps_per_s"),)),
    "generate": Spec(
        "`jaxrace generate` end to end from a cold start in a fresh process (imports, race line, compile, "
        "simulation, compression, writing).",
        "python benchmarks/generate.py --hours 60 --save",
        (Table((c("hours_requested", "car-hours asked"), c("devices"), c("races_per_shard", "races per shard"),
                c("episode_steps", "steps per race"), c("episodes_per_start", "races per start"),
                c("cold_cache", "cold cache")),
               (Col("seconds", "wall (s)", ".1f"), Col("bytes", "size (GB)", ".3f", 1e-9),
                Col("car_hours", "car-hours", ".1f"), Col("samples", "samples", ",d"),
                Col("races", "races", ",d"), Col("shards", "shards", "d"),
                Col("car_hours_per_s", "car-hours per s", ".2f"), LOAD_AT_SAVE),
               spread="seconds"),
         Table((c("hours_requested", "car-hours asked"), c("episode_steps", "steps per race"),
                c("episodes_per_start", "races per start")),
               (Col("overtakes", "overtakes", ",d"), Col("overtakes_per_car_hour", "per car-hour", ".1f"),
                Col("overtakes_per_car_per_10_laps", "per car per 10 laps", ".2f"),
                Col("overtakes_per_car_per_10_laps_vs_race", "x the race command", ".2f"),
                Col("drafts", "drafts", ",d"), Col("overtake_attempts", "attempts", ",d"),
                Col("defends", "defends", ",d"), Col("yields", "yields", ",d"), Col("contacts", "contacts", ",d"),
                Col("side_by_side_share", "side by side", ".3f"), Col("multi_car_share", "car within 60 m", ".3f")),
               title="The racing in the dataset, as `jaxrace inspect` counts it from the records "
                     "(`--race-races N` adds the rate of `jaxrace race` with the same experts)"),)),
    "generate_mixed": Spec(
        "`jaxrace generate` of a mixed-track dataset end to end from a cold start, with (``--reference``) the "
        "LVMS-only dataset of the same hours timed in the same process.",
        "python benchmarks/generate.py --hours 60 --track lvms --track $JAXRACE_TRACKS/Monza.csv --reference --save",
        (Table((c("hours_requested", "car-hours asked"), c("track", "tracks")),
               (Col("seconds", "wall (s)", ".1f"), Col("reference_seconds", "LVMS only (s)", ".1f"),
                Col("time_ratio", "x LVMS only", ".2f"), Col("bytes", "size (GB)", ".3f", 1e-9),
                Col("car_hours", "car-hours", ".1f"), Col("races", "races", ",d"), LOAD_AT_SAVE),
               spread="seconds"),)),
    "pretrained": Spec(
        "The checkpoints shipped in the package, made from nothing by one command: stage wall times, the "
        "export's size and the TPP's validation NLL (nats per 2-D point).",
        "python train/pretrained.py --work WORK --save",
        (Table((c("track"), c("tpp_hours", "TPP car-hours"), c("tpp_steps", "TPP steps")),
               (Col("tpp_data_s", "TPP data (s)", ".0f"), Col("tpp_train_s", "TPP training (s)", ".0f"),
                Col("rcp_s", "RCP (s)", ".0f"), Col("total_s", "total (s)", ".0f"),
                Col("size_mb", "size (MB)", ".2f"), Col("nll_1s", "val NLL 1 s", ".2f"),
                Col("nll_1.5s", "val NLL 1.5 s", ".2f"), LOAD_AT_SAVE)),)),
    "train_throughput": Spec(
        "Training steps per second (samples = batch x steps / s) of the TPP, its flow alone and flowjax's "
        "nearest flows, and the TPP's most-likely-path search, on synthetic features.",
        "python benchmarks/train_throughput.py --models tpp --save",
        (Table((c("model"), c("preset"), c("batch")),
               (Col("samples_per_s", "samples/s", ",.0f"), Col("median_samples_per_s", "median samples/s", ",.0f"),
                Col("params", "parameters", ",d"), Col("cpu_s_per_step", "CPU s per step", ".2f"),
                Col("latency_s", "one plan (s)", ".3f"), Col("compile_s", "compile (s)", ".1f"), LOAD_AT_START),
               spread="samples_per_s"),)),
    "loader_throughput": Spec(
        "Training batches from a dataset: TPP (and TPP + RCP) feature samples per second after the first batch.",
        "python benchmarks/loader_throughput.py --save",
        (Table((c("kind"), c("batch"), c("past_interval_s", "past interval (s)"), c("motion_dropout", "dropout")),
               (Col("samples_per_s", "samples/s", ",.0f"), Col("ms_per_batch", "ms per batch", ".2f"),
                Col("samples", "samples per epoch", ",d"), Col("device_MB", "race arrays (MB)", ".1f"),
                Col("compile_s", "first batch (s)", ".2f"), LOAD_AT_SAVE),
               where={"row": "loader"}, spread="samples_per_s"),)),
    "store_throughput": Spec(
        "Dataset shards on synthetic racing records: size per sample, write and read rates, zstd levels side by "
        "side, the NumPy wire codec against protobuf's own, and the writer in a thread beside JAX work.",
        "python benchmarks/store_throughput.py --save",
        (Table((c("races"), c("steps"), c("cars"), c("zstd_level", "zstd level")),
               (Col("bytes_per_sample", "bytes per sample", ".1f"),
                Col("write_samples_per_s", "write (M samples/s)", ".2f", M),
                Col("write_file_MBps", "write (file MB/s)", ".0f"),
                Col("projected_60h_GB", "60 h projected (GB)", ".2f"),
                Col("projected_60h_write_s", "60 h write projected (s)", ".1f"), LOAD_AT_SAVE),
               where={"row": "store_write"}, spread="write_samples_per_s", title="write"),
         Table((c("samples"),),
               (Col("read_samples_per_s", "read (M samples/s)", ".2f", M), Col("read_file_MBps", "read (file MB/s)", ".0f"),
                Col("race_first_s", "first race (s)", ".3f"), Col("race_cached_s", "cached race (s)", ".4f")),
               where={"row": "store_read"}, spread="read_samples_per_s", title="read"),
         Table((c("level", "zstd level"),),
               (Col("ratio", "compression ratio", ".2f"), Col("bytes_per_sample", "bytes per sample", ".1f"),
                Col("MBps", "MB/s", ".0f"), Col("used_by_writer", "used")),
               where={"row": "zstd_level"}, spread="MBps", title="zstd levels"),
         Table((c("codec"),),
               (Col("encode_MBps", "encode (MB/s)", ",.0f"), Col("decode_MBps", "decode (MB/s)", ",.0f"),
                Col("same_bytes", "same bytes"), Col("used_by_store", "used")),
               where={"row": "codec"}, spread="encode_MBps", title="wire codec: NumPy against google.protobuf"),
         Table((c("samples"),),
               (Col("write_s_alone", "write alone (s)", ".2f"), Col("write_s_with_jax", "write beside JAX (s)", ".2f"),
                Col("jax_iters_per_s_alone", "JAX it/s alone", ".1f"),
                Col("jax_iters_per_s_with_writer", "JAX it/s beside the writer", ".1f")),
               where={"row": "write_in_thread"}, title="writer in a thread"))),
    "integrator_convergence": Spec(
        "Each integration scheme at dt = 0.01 s on aggressive manoeuvres from 80 m/s against a fine-step float64 "
        "RK4 solution (errors within the grip limit; beyond it the motion is chaotic), and its cost per car-step.",
        "python benchmarks/integrator_convergence.py --save",
        (Table((c("scheme"), c("substeps"), c("batch", "timed cars")),
               (Col("max_pos_err_m", "position error (m)", ".3g"), Col("max_speed_err_mps", "speed error (m/s)", ".3g"),
                Col("max_yaw_err_rad", "yaw error (rad)", ".3g"),
                Col("max_pos_err_f64_m", "position error, float64 (m)", ".3g"),
                Col("beyond_limit_pos_err_m", "beyond the limit (m)", ".3g"),
                Col("ns_per_car_step", "ns per car-step", ".1f"),
                Col("ns_per_car_step_shared_params", "ns, shared parameters", ".1f"), LOAD_AT_SAVE),
               where={"scheme": PRESENT}, spread="ns_per_car_step"),
         Table((), (Col("chosen.scheme", "scheme"), Col("chosen.substeps", "substeps", "d")),
               where={"chosen": PRESENT}, title="The simulator's default"))),
    "vehicle_validation": Spec(
        "The vehicle model against the AV-21's published identification and logs: cornering stiffness at static "
        "load per axle (BrianN92's identified fit), the tyre curve's peak, the understeer gradient from a slow "
        "steering ramp, the coast-down deceleration, step-steer responses beside the identified single-track model "
        "(`jaxrace.vehicle.identified`), and the top speed with and without the drivetrain drag.",
        "python benchmarks/vehicle_validation.py --save",
        (Table((c("axle"),), (Col("value_n_per_rad", "model (N/rad)", ",.0f"),
                              Col("identified_at_zero_force_n_per_rad", "identified (N/rad)", ",.0f"),
                              Col("rel_diff", "difference", "+.1%"), Col("bound_rel", "bound", ".0%"),
                              Col("within_bound", "within")),
               where={"quantity": "cornering_stiffness"}, title="Cornering stiffness at static load"),
         Table((c("axle"),), (Col("peak_slip_deg", "peak slip (deg)", ".1f"),
                              Col("slip_at_90pct_of_peak_deg", "90 % of peak at (deg)", ".1f"),
                              Col("force_at_90deg_of_peak", "force at 90 deg / peak", ".2f"),
                              Col("identified_peak_slip_deg", "identified fit's peak slip (deg)", ".1f")),
               where={"quantity": "tyre_peak_slip"}, title="Lateral tyre curve"),
         Table((c("speed_mps", "speed (m/s)"),), (Col("value_rad_per_mps2", "model (rad per m/s^2)", ".2e"),
                                                  Col("linear_bicycle_rad_per_mps2", "linear bicycle", ".2e"),
                                                  Col("identified_rad_per_mps2", "identified model", ".2e")),
               where={"quantity": "understeer_gradient"}, title="Understeer gradient"),
         Table((c("speed_band_mps", "speed band (m/s)"),), (Col("mean_decel_mps2", "model (m/s^2)", ".2f"),
                                                             Col("real_car_mps2", "real car (m/s^2)", ".1f"),
                                                             Col("bound_mps2", "bound (m/s^2)"),
                                                             Col("within_bound", "within")),
               where={"quantity": "coast_down_band"}, title="Coast-down"),
         Table((c("speed_mps", "speed (m/s)"), c("kind", "step")),
               (Col("yaw_rate_end_rad_s", "yaw rate (rad/s)", ".4f"),
                Col("identified_yaw_rate_end_rad_s", "identified (rad/s)", ".4f"),
                Col("lateral_velocity_end_mps", "lateral velocity (m/s)", ".3f"),
                Col("identified_lateral_velocity_end_mps", "identified (m/s)", ".3f")),
               where={"quantity": "step_steer"}, title="Step steer, after 2 s"),
         Table((), (Col("value_mps", "top speed (m/s)", ".2f"),
                    Col("without_drivetrain_drag_mps", "without drivetrain drag (m/s)", ".2f"),
                    Col("rel_diff", "change", "+.1%"), Col("within_bound", "within 2 %")),
               where={"quantity": "top_speed"}, title="Top speed"))),
    "tracks": Spec(
        "Solo laps on every road course (`benchmarks/tracks.py`): the expert and the forward controller alone, "
        "4 races of 2 laps from random points of the race line; the bars are every lap, no spin and, for the "
        "expert, no time off track, at most 0.3 m from the race line and a mean lap within 3 % of the race line's "
        "estimate.",
        "python benchmarks/tracks.py --save",
        (Table((c("track"), c("driver")),
               (Col("laps_completed", "laps", ".0f"), Col("laps_asked", "of", "d"), Col("spins", "spins", "d"),
                Col("off_track_s", "off track (s)", ".2f"), Col("tracking_error_m", "tracking error (m)", ".3f"),
                Col("mean_lap_s", "mean lap (s)", ".2f"), Col("lap_vs_estimate_pct", "vs estimate (%)", "+.1f"),
                Col("meets_bars", "meets the bars"), Col("error", "error"))),)),
    "race": Spec(
        "`jaxrace race`: batches of races on one track, every car the same driver.",
        "jaxrace race --track lvms --cars 11 --laps 5 --races 256 --json --save",
        (Table((c("track"), c("driver"), c("start"), c("cars"), c("laps"), c("races"), c("seed")),
               DRIVING + (Col("car_steps_per_s", "car-steps/s", ",.0f"),),
               spread="car_steps_per_s"),)),
    "race_soak": Spec(
        "Many 11-car races of experts with freshly drawn personalities: what must never happen (non-finite "
        "states, a car beyond the track edge) and the race metrics of all of them.",
        "python benchmarks/race_soak.py --save",
        (Table((c("track"), c("driver"), c("cars"), c("laps"), c("races")),
               (Col("car_hours", "car-hours", ".1f"),
                Col("overtakes_per_car_per_10_laps", "overtakes per car per 10 laps", ".2f"),
                Col("contacts_caused_per_car_hour", "contacts caused per car-hour", ".2f"),
                Col("drafts", "drafts", ",d"), Col("defends", "defends", ",d"), Col("yields", "yields", ",d"),
                Col("spins", "spins", "d"), Col("max_edge_excess_m", "past the edge (m; < 0: inside)", ".3f"),
                Col("non_finite", "non-finite states", "d"), Col("wall_s", "wall (s)", ".0f"), LOAD_AT_SAVE),
               spread="wall_s"),)),
    "closed_loop": Spec(
        "An ego driver in the middle of the grid against expert opponents (`jaxrace evaluate closed-loop`, "
        "`benchmarks/closed_loop.py`). " + CLOSED_LOOP_NOTE,
        "jaxrace evaluate closed-loop --ego expert --races 16 --laps 5 --json --save",
        (Table((c("ego"), c("ego_options", "ego options"), c("driver"), c("track"), c("races"), c("laps"),
                c("cars", "cars in the row")), CLOSED_LOOP),)),
    "closed_loop_learned": Spec(
        "The learned driver (a planner with the forward controller or the residual policy) and reference planners "
        "against expert opponents. " + CLOSED_LOOP_NOTE,
        "python benchmarks/closed_loop_learned.py --races 16 --laps 3 --save",
        (Table((c("ego"), c("driver"), c("planner"), c("rcp"), c("keep_distance", "keep distance"), c("races"),
                c("laps")), CLOSED_LOOP),)),
    "planning": Spec(
        "The TPP's most likely path: the lattice search (candidates scored in one batched pass of the flow, the "
        "best feasible one refined) against the multi-start Adam ascent, on the same model and the same "
        "validation scenes (`benchmarks/planning.py`). Latency is one planning call on `batch` scenes; the RMSE "
        "and log q are over the first `scenes` scenes; `x ascent` is the lattice's RMSE at 1 s over the ascent's.",
        "python benchmarks/planning.py --save",
        (Table((c("method"), c("batch"), c("scenes"), c("bench_model.model_source", "model")),
               (Col("latency_ms", "latency (ms)", ".1f"), Col("scenes_per_s", "scenes/s", ",.1f"),
                Col("cpu_ms", "CPU ms per call", ".1f"), Col("rmse_1s_m", "RMSE 1 s (m)", ".3f"),
                Col("rmse_1p5s_m", "RMSE 1.5 s (m)", ".3f"), Col("rmse_1s_vs_ascent", "x ascent", ".3f"),
                Col("mean_log_q", "mean log q (nats per point)", ".2f"),
                Col("feasible_frac", "feasible", ".1%"), Col("compile_s", "compile (s)", ".1f"), LOAD_AT_START),
               spread="latency_ms"),)),
    "rcp_table": Spec(
        "Table II: tracking error and lap time of the forward controller and the residual policies, "
        "on the race line and the centre line (`jaxrace evaluate rcp`).",
        "jaxrace evaluate rcp --track lvms --json --save",
        (Table((c("controller"), c("track"), c("reference")), RCP),)),
    "tables": Spec(
        "The original study's Tables I-III from one dataset (`jaxrace evaluate tables`).",
        "jaxrace evaluate tables --json --save",
        (Table((c("scene"), c("model"), c("preset")),
               (Col("rmse_1s", "RMSE 1 s (m)", ".3f"), Col("rmse_1.5s", "RMSE 1.5 s (m)", ".3f"),
                Col("nll_1s", "NLL 1 s", ".3f"), Col("nll_1.5s", "NLL 1.5 s", ".3f"),
                Col("samples", "samples", ",d")),
               where={"table": "table1"}, title="Table I: open-loop planning"),
         Table((c("controller"), c("reference"), c("preset")), RCP,
               where={"table": "table2"}, title="Table II: residual control"),
         Table((c("variant"), c("preset")),
               (Col("rmse_1s", "RMSE 1 s (m)", ".3f"), Col("rmse_1.5s", "RMSE 1.5 s (m)", ".3f"),
                Col("nll_1s", "NLL 1 s", ".3f"), Col("nll_1.5s", "NLL 1.5 s", ".3f")),
               where={"table": "table3"}, title="Table III: input ablation"))),
    "training_curves": Spec(
        "The training runs of Table I (the TPP and the baselines): each run's train loss and validation metrics "
        "by step, saved beside the tables (`jaxrace evaluate tables --save`).",
        "jaxrace evaluate tables --json --save",
        (Table((c("model"), c("preset")),
               (Col("final_step", "steps", ",d"), Col("final_loss", "final train loss", ".4g"))),)),
}


@dataclasses.dataclass(frozen=True)
class Figure:
    """A picture of a results file: ``docs/figures/<name>.png``, drawn by ``jaxrace.viz.results_plots``.

    ``bench``: the results file it is drawn from and whose section shows it.
    """

    name: str
    bench: str
    caption: str


FIGURES: tuple[Figure, ...] = (
    Figure("sim_throughput", "sim_throughput", "Race step throughput against the races per batch, per car count"),
    Figure("generate_phases", "generate", "Wall time of `jaxrace generate` by phase"),
    Figure("training_curves", "training_curves", "Training curves of the TPP and the baselines"),
    Figure("table1", "tables", "Table I: RMSE and NLL per model, scene and horizon"),
    Figure("closed_loop", "closed_loop", "Closed-loop results per driver"),
)
FIGURE_DIR = "figures"  # beside the results page


@dataclasses.dataclass(frozen=True)
class Other:
    """A bar that is another row's figure: the latest row of the same file and machine that ``where`` selects.

    ``label`` names it in the targets table ("the forward controller's").
    """

    where: Mapping[str, Any]
    key: str
    label: str


@dataclasses.dataclass(frozen=True)
class Target:
    """A bar a figure must meet: ``figure op bar`` on every latest configuration ``where`` selects.

    ``backend``: the bar holds on this JAX backend only (None: all).
    ``also``: figures shown beside the one checked.
    """

    bench: str
    what: str
    where: Mapping[str, Any]
    figure: Col
    op: str
    bar: float | Other
    source: str
    backend: str | None = None
    also: tuple[Col, ...] = ()


OPS: dict[str, Callable[[float, float], bool]] = {
    ">=": lambda v, b: v >= b, "<=": lambda v, b: v <= b, ">": lambda v, b: v > b, "<": lambda v, b: v < b,
    "==": lambda v, b: v == b}
EXPERT_RACE = {"track": "lvms", "driver": "expert", "cars": 11, "laps": 5, "races": 256, "start": "rolling"}
SOLO = {"track": "lvms", "cars": 1, "start": "solo"}
RACELINE_RCP = {"reference": "raceline"}
LEARNED_1000 = {"ego": "learned", "driver": "learned", "races": 1000, "laps": 5}
SOAK = {"track": "lvms", "driver": "expert", "races": 1000, "cars": 11, "laps": 5}

TARGETS: tuple[Target, ...] = (
    Target("sim_throughput", "simulator at 4096 races x 11 cars", {"races": 4096, "cars": 11},
           Col("car_steps_per_s", "M car-steps/s", ".2f", M), ">=", 5e6, "issue 3", backend="cpu",
           also=(Col("ratio", "x NumPy", ".1f"),)),
    Target("generate", "60 car-hours generated, cold start", {"hours_requested": 60.0},
           Col("seconds", "s", ".1f"), "<=", 60.0, "issue 5", backend="cpu"),
    Target("generate", "60 car-hours dataset size", {"hours_requested": 60.0},
           Col("bytes", "GB", ".3f", 1e-9), "<=", 1.5e9, "issues 5, 36"),
    Target("generate", "60 car-hours dataset: overtakes", {"hours_requested": 60.0},
           Col("overtakes", "", ",d"), ">=", 900, "issue 36"),
    Target("generate", "60 car-hours dataset: overtake rate over the race command's", {"hours_requested": 60.0},
           Col("overtakes_per_car_per_10_laps_vs_race", "x", ".2f"), ">=", 0.8, "issue 36"),
    Target("train_throughput", "TPP training, paper-size model, batch 512", {"model": "tpp", "preset": "full",
                                                                             "batch": 512},
           Col("samples_per_s", "samples/s", ",.0f"), ">=", 1000.0, "issue 6", backend="cpu"),
    Target("loader_throughput", "TPP feature loader, every past interval", {"kind": "tpp", "row": "loader"},
           Col("samples_per_s", "samples/s", ",.0f"), ">=", 50_000.0, "issue 5", backend="cpu"),
    Target("race", "expert races: non-finite states", EXPERT_RACE, Col("non_finite", "", "d"), "==", 0,
           "issue 30"),
    Target("race", "expert races: overtakes", EXPERT_RACE,
           Col("overtakes_per_car_per_10_laps", "per car per 10 laps", ".2f"), ">=", 1.0, "issue 30"),
    Target("race", "expert races: contacts caused", EXPERT_RACE,
           Col("contacts_caused_per_car_hour", "per car-hour", ".2f"), "<", 1.0, "issue 30"),
    Target("race", "expert races: drafting observed", EXPERT_RACE, Col("drafts", "", ",d"), ">", 0, "issue 30"),
    Target("race", "expert races: defending observed", EXPERT_RACE, Col("defends", "", ",d"), ">", 0, "issue 30"),
    Target("race", "expert solo laps faster than the forward controller", {**SOLO, "driver": "expert"},
           Col("mean_lap_s", "s", ".3f"), "<", Other({**SOLO, "driver": "forward"}, "mean_lap_s", "the forward controller's mean lap"),
           "issue 30"),
    Target("race", "lapping start: yields to the leader observed", {"track": "lvms", "driver": "expert",
                                                                   "start": "lapping"},
           Col("yields", "", ",d"), ">", 0, "issue 30"),
    Target("race_soak", "soak: non-finite states", SOAK, Col("non_finite", "", "d"), "==", 0, "issue 4"),
    Target("race_soak", "soak: beyond the track edge", SOAK, Col("max_edge_excess_m", "m", ".4f"), "<=", 1e-3,
           "issue 4"),
    Target("race_soak", "soak: overtakes", SOAK,
           Col("overtakes_per_car_per_10_laps", "per car per 10 laps", ".2f"), ">=", 1.0, "issue 4"),
    Target("race_soak", "soak: contacts caused", SOAK,
           Col("contacts_caused_per_car_hour", "per car-hour", ".2f"), "<", 1.0, "issue 4"),
    Target("rcp_table", "supervised residual: tracking error vs forward, race line", {**RACELINE_RCP,
                                                                                      "controller": "rcp"},
           Col("tracking_error_change_pct", "%", "+.1f"), "<=", -30.0, "issue 30"),
    Target("rcp_table", "supervised residual: lap time vs forward, race line", {**RACELINE_RCP, "controller": "rcp"},
           Col("lap_time_change_pct", "%", "+.2f"), "<=", -0.5, "issue 30"),
    Target("rcp_table", "fine-tuned residual tracks better than the supervised one",
           {**RACELINE_RCP, "controller": "rcp_finetuned"}, Col("tracking_error_m", "m", ".3f"), "<",
           Other({**RACELINE_RCP, "controller": "rcp"}, "tracking_error_m", "the supervised residual's error"), "issue 30"),
    Target("closed_loop", "learned driver: races finished clean", LEARNED_1000,
           Col("clean_finish_rate", "", ".1%"), ">=", 0.99, "issue 31"),
    Target("closed_loop", "learned driver: places gained", LEARNED_1000,
           Col("position_change", "per race", "+.2f"), ">", 0.0, "issue 31"),
    Target("closed_loop", "learned driver: courtesy at least the experts'",
           LEARNED_1000, Col("courtesy", "", ".1f"), ">=",
           Other({**LEARNED_1000, "driver": "builtin_ai (opponents)"}, "courtesy", "the opponents' score"),
           "issue 31"),
    Target("closed_loop", "learned driver: weaves at most the experts'",
           LEARNED_1000, Col("courtesy_weaves", "per race", ".2f"), "<=",
           Other({**LEARNED_1000, "driver": "builtin_ai (opponents)"}, "courtesy_weaves", "the opponents' weaves"),
           "issue 31"),
    Target("planning", "lattice planner, one scene", {"method": "lattice", "batch": 1},
           Col("latency_ms", "ms", ".1f"), "<=", 20.0, "issue 31", backend="cpu"),
    Target("planning", "lattice planner, batch 1,000", {"method": "lattice", "batch": 1000},
           Col("scenes_per_s", "scenes/s", ",.0f"), ">=", 300.0, "issue 31", backend="cpu"),
    Target("planning", "lattice planner: RMSE at 1 s over the 400-step ascent's", {"method": "lattice"},
           Col("rmse_1s_vs_ascent", "x", ".3f"), "<=", 1.05, "issue 31",
           also=(Col("rmse_1s_m", "lattice (m)", ".3f"),)),
)

@dataclasses.dataclass(frozen=True)
class Headline:
    """A line of the README's table: the latest row of ``bench`` that ``where`` selects, and its figures.

    ``command``: what to run while there is no such row (default: the spec's).
    """

    what: str
    bench: str
    where: Mapping[str, Any]
    figures: tuple[Col, ...]
    command: str | None = None


HEADLINES: tuple[Headline, ...] = (
    Headline("simulator, 4096 races x 11 cars", "sim_throughput", {"races": 4096, "cars": 11},
             (Col("car_steps_per_s", "M car-steps/s", ".2f", M), Col("ratio", "x the NumPy reference", ".1f"))),
    Headline("60 car-hours of demonstrations, cold start", "generate", {"hours_requested": 60.0},
             (Col("seconds", "s", ".1f"), Col("bytes", "GB", ".2f", 1e-9))),
    Headline("TPP training, paper-size model, batch 512", "train_throughput",
             {"model": "tpp", "preset": "full", "batch": 512}, (Col("samples_per_s", "samples/s", ",.0f"),)),
    Headline("11-car expert races on lvms", "race", EXPERT_RACE,
             (Col("overtakes_per_car_per_10_laps", "overtakes per car per 10 laps", ".2f"),
              Col("contacts_caused_per_car_hour", "contacts caused per car-hour", ".2f"))),
    Headline("RCP (supervised) vs the forward controller, race line", "rcp_table",
             {**RACELINE_RCP, "controller": "rcp"},
             (Col("tracking_error_change_pct", "% tracking error", "+.1f"),
              Col("lap_time_change_pct", "% lap time", "+.2f"))),
    Headline("closed loop, learned driver vs ten experts", "closed_loop", {"driver": "learned"},
             (Col("clean_finish_rate", "finished clean", ".1%"), Col("position_change", "places gained", "+.2f")),
             command="jaxrace evaluate closed-loop --ego learned --races 1000 --laps 5 --json --save"),
)


# ---------------------------------------------------------------------------
# Reading the rows.


def field(row: Mapping[str, Any], key: str) -> Any:
    """``row[key]``, where ``a.b`` reads ``row["a"]["b"]`` (a key with a dot of its own is read whole first)."""
    if key in row:
        return row[key]
    head, dot, rest = key.partition(".")
    inner = row.get(head) if dot else None
    return field(inner, rest) if isinstance(inner, Mapping) else None


def matches(row: Mapping[str, Any], where: Mapping[str, Any]) -> bool:
    for key, want in where.items():
        value = field(row, key)
        if want is PRESENT:
            if value is None:
                return False
        elif value != want or isinstance(value, bool) != isinstance(want, bool):
            return False
    return True


def machine(row: Mapping[str, Any]) -> tuple:
    cond = row.get("conditions") or {}
    return tuple(cond.get(k) for k in MACHINE)


def _key(row: Mapping[str, Any], cols: Sequence[Col]) -> str:
    return json.dumps([c.value(row) for c in cols], sort_keys=True, default=str)


def latest(rows: Sequence[Mapping[str, Any]], cols: Sequence[Col]) -> list[tuple[Mapping[str, Any], list]]:
    """The last row of each (machine, configuration), in order of first appearance, with all its rows."""
    groups: dict[tuple, list] = {}
    for row in rows:
        groups.setdefault((machine(row), _key(row, cols)), []).append(row)
    return [(group[-1], group) for group in groups.values()]


def generic_table(rows: Sequence[Mapping[str, Any]]) -> Table:
    """The table of a results file without a spec: text and yes/no fields configure, numbers are figures."""
    config, figures = {}, {}
    for row in rows:
        for key, value in row.items():
            if key in ("bench", "conditions") or key in config or key in figures:
                continue
            if isinstance(value, (str, bool)):
                config[key] = c(key)
            elif isinstance(value, (int, float)):
                figures[key] = Col(key, key)
    return Table(tuple(config.values()), tuple(figures.values()))


# ---------------------------------------------------------------------------
# Markdown.


def cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def markdown_table(header: Sequence[str], body: Iterable[Sequence[str]], right: Sequence[bool]) -> list[str]:
    lines = ["| " + " | ".join(cell(h) for h in header) + " |",
             "|" + "|".join("---:" if r else "---" for r in right) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in body]
    return lines


def describe_machine(rows: Sequence[Mapping[str, Any]]) -> str:
    """The conditions of the rows (one machine): device kind, CPU, cores, backend, JAX versions."""
    cond = rows[0].get("conditions") or {}
    jax_versions = sorted({(r.get("conditions") or {}).get("jax") or "?" for r in rows})
    return (f"{cond.get('device_kind')} (JAX backend {cond.get('backend')}, JAX {', '.join(jax_versions)}); "
            f"CPU {cond.get('cpu')}, {cond.get('cores')} cores")


def commands(rows: Iterable[Mapping[str, Any]]) -> list[str]:
    seen = dict.fromkeys((r.get("conditions") or {}).get("command") for r in rows)
    return [cmd for cmd in seen if cmd]


def render_table(table: Table, rows: Sequence[Mapping[str, Any]]) -> list[str]:
    """The table of one machine's rows: latest per configuration, and the spread where there are repeats."""
    shown = latest(rows, table.config)
    figures = [f for f in table.figures if any(f.value(r) is not None for r, _ in shown)]
    spread_col = next((f for f in table.figures if f.key == table.spread), None)
    spreads = {}
    if spread_col is not None:
        for i, (_, group) in enumerate(shown):
            values = [v for v in (spread_col.value(r) for r in group) if isinstance(v, (int, float))
                      and not isinstance(v, bool) and math.isfinite(v)]
            if len(values) > 1:
                spreads[i] = (f"{spread_col.text(min(values))}-{spread_col.text(max(values))} "
                              f"(n = {len(values)})")
    header = [col.label for col in table.config] + [col.label for col in figures]
    right = [False] * len(table.config) + [True] * len(figures)
    body = [[col.render(r) for col in table.config] + [col.render(r) for col in figures] for r, _ in shown]
    if spreads:
        header.append(f"{spread_col.label}: spread (min-max, n)")
        right.append(True)
        for i, line in enumerate(body):
            line.append(spreads.get(i, ""))
    return markdown_table(header, body, right)


def render_section(name: str, spec: Spec | None, rows: Sequence[Mapping[str, Any]],
                   figures: Sequence[Figure] = ()) -> list[str]:
    lines = [f"## {name}", ""]
    if spec is not None:
        lines += [spec.what, ""]
    if not rows:
        return lines + [f"No results yet: `{spec.command if spec else name}`, then `{REPORT_COMMAND}`.", ""]
    for fig in figures:
        lines += [f"![{fig.caption}]({FIGURE_DIR}/{fig.name}.png)", ""]
    tables = spec.tables if spec is not None else (generic_table(rows),)
    machines = list(dict.fromkeys(machine(r) for r in rows))
    for m in machines:
        on = [r for r in rows if machine(r) == m]
        lines += [f"On {describe_machine(on)}.", ""]
        for table in tables:
            selected = [r for r in on if matches(r, table.where)]
            if not selected:
                continue
            if table.title:
                lines += [f"**{table.title}**", ""]
            lines += render_table(table, selected) + [""]
        made = commands(r for table in tables for r, _ in latest([r for r in on if matches(r, table.where)],
                                                                    table.config))
        if made:
            lines += ["Made by:", ""] + [f"- `{cmd}`" for cmd in made] + [""]
    return lines


def latest_rows_for(rows: Sequence[Mapping[str, Any]], where: Mapping[str, Any], backend: str | None = None):
    """The latest row of each (machine, configuration) that ``where`` selects, configurations as the spec's."""
    name = rows[0]["bench"] if rows else None
    spec = SPECS.get(name)
    config = next((t.config for t in spec.tables if any(matches(r, t.where) and matches(r, where) for r in rows)),
                  ()) if spec else generic_table(rows).config
    picked = [r for r in rows if matches(r, where) and (backend is None or machine(r)[3] == backend)]
    return [r for r, _ in latest(picked, config)]


def bar_value(target: Target, row: Mapping[str, Any], rows: Sequence[Mapping[str, Any]]) -> Any:
    """The bar ``row`` is held to: a number, or the other row's figure on the same machine (None if absent)."""
    if not isinstance(target.bar, Other):
        return target.bar
    others = [r for r in latest_rows_for(rows, target.bar.where) if machine(r) == machine(row)]
    return others[-1].get(target.bar.key) if others else None


def check_target(target: Target, rows: Sequence[Mapping[str, Any]]) -> list[str]:
    """A line of the targets table: the worst of the latest matching configurations against the bar."""
    unit = f" {target.figure.label}" if target.figure.label else ""
    if isinstance(target.bar, Other):
        bar_text = target.bar.label
    else:
        bar_text = dataclasses.replace(target.figure, fmt=target.figure.fmt.lstrip("+")).text(target.bar) + unit
    head = [cell(target.what), cell(f"{target.op} {bar_text}")]
    found = []
    for row in latest_rows_for(rows, target.where, target.backend):
        value, bar = row.get(target.figure.key), bar_value(target, row, rows)
        if isinstance(value, (int, float)) and isinstance(bar, (int, float)):
            found.append((OPS[target.op](value, bar), value - bar, row, value, bar))
    if not found:
        return head + ["no result yet", "", "", "", cell(target.source)]
    met = sum(f[0] for f in found)
    ok, gap, row, value, bar = min(found, key=lambda f: (f[0], -abs(f[1]) if not f[0] else abs(f[1])))
    shown = target.figure.text(value) + unit
    also = [f"{col.text(row.get(col.key))} {col.label}" for col in target.also if row.get(col.key) is not None]
    if also:
        shown += " (" + ", ".join(also) + ")"
    distance = signed(gap * target.figure.scale, target.figure.fmt) + unit
    if isinstance(target.bar, (int, float)) and target.bar > 0 and value >= 0:
        distance += f" ({value / target.bar:.2f} x)"
    status = ("met" if ok else "not met") + (f" ({met} of {len(found)} configurations)" if len(found) > 1 else "")
    cond = row.get("conditions") or {}
    on = f"{cond.get('device_kind')}, {cond.get('cores')} cores"
    return head + [cell(shown), cell(distance), status, cell(on), cell(target.source)]


def signed(value: float, fmt: str) -> str:
    """``value`` with its sign in ``fmt`` (a whole-number format takes only whole numbers)."""
    fmt = "+" + fmt.lstrip("+")
    if fmt.endswith("d") and not float(value).is_integer():
        fmt = "+g"
    return format(int(value) if fmt.endswith("d") else value, fmt)


def render_targets(results: Mapping[str, Sequence[Mapping[str, Any]]]) -> list[str]:
    lines = ["## Targets", "",
             "The bars the project has set, checked against the latest result of each configuration they name "
             "(the worst one where several match); `benchmarks/report.py` holds them (`TARGETS`).", ""]
    body = [check_target(t, results.get(t.bench, ())) for t in TARGETS]
    header = ["target", "bar", "latest", "from the bar", "status", "measured on", "source"]
    return lines + markdown_table(header, body, [False, False, True, True, False, False, False]) + [""]


def results_markdown(results: Mapping[str, Sequence[Mapping[str, Any]]]) -> str:
    """``docs/results.md``: the targets, then one section per results file (spec order, then by name)."""
    names = list(SPECS) + sorted(n for n in results if n not in SPECS)
    lines = ["# Results", "",
             f"Generated by `{REPORT_COMMAND}` from `benchmarks/results/*.jsonl`; do not edit by hand. Every "
             "benchmark and evaluation command takes `--save` to append its rows there (`jaxrace.results`), with "
             "the conditions they were measured under; run the command shown under a table, then the report. "
             "Throughput on a shared machine drifts between runs: compare figures from one run, or the spread of "
             "repeated runs, not single figures across machines. A load average column gives the host's one-minute "
             "load when the timing started or its rows were saved; above the number of cores, other work shared "
             "them.", "",
             "Sections: " + ", ".join(f"[{n}](#{n})" for n in names) + ".", ""]
    lines += render_targets(results)
    drawn = figure_data(results)
    for name in names:
        figures = [f for f in FIGURES if f.bench == name and f.name in drawn]
        lines += render_section(name, SPECS.get(name), results.get(name, ()), figures)
    while lines and not lines[-1]:
        lines.pop()
    return "\n".join(line.rstrip() for line in lines) + "\n"


def headline_block(results: Mapping[str, Sequence[Mapping[str, Any]]]) -> str:
    """The README block between the markers: the headline figures, each with the command that made it."""
    body = []
    for line in HEADLINES:
        name, cols = line.bench, line.figures
        rows = latest_rows_for(results.get(name, ()), line.where)
        link = f"[{cell(line.what)}](docs/results.md#{name})"
        if not rows:
            body.append([link, "no result yet", "", f"`{cell(line.command or SPECS[name].command)}`"])
            continue
        position = {id(r): i for i, r in enumerate(results[name])}
        row = max(rows, key=lambda r: position[id(r)])  # (the most recent, whichever machine it ran on)
        figures = ", ".join(f"{col.text(row.get(col.key))} {col.label}" for col in cols)
        cond = row.get("conditions") or {}
        on = f"{cond.get('device_kind')} ({cond.get('cpu')}, {cond.get('cores')} cores)"
        body.append([link, cell(figures), cell(on), f"`{cell(cond.get('command') or SPECS[name].command)}`"])
    # (the README says, beside the block, where the table comes from)
    return "\n".join(markdown_table(["result", "figure", "measured on", "command"], body,
                                    [False, True, False, False]))


def with_block(readme: str, block: str, path: pathlib.Path | str = "README.md") -> str:
    """``readme`` with the text between the markers replaced by ``block``."""
    if readme.count(BEGIN) != 1 or readme.count(END) != 1 or readme.index(BEGIN) > readme.index(END):
        raise JaxraceError(f"{path} must hold the marker lines {BEGIN} and {END}, once each and in that order, "
                           "around the results block")
    head, rest = readme.split(BEGIN)
    _, tail = rest.split(END)
    return f"{head}{BEGIN}\n{block}\n{END}{tail}"


# ---------------------------------------------------------------------------
# The program.


def read_results(folder: pathlib.Path | str) -> dict[str, list[dict]]:
    """Every ``<name>.jsonl`` of ``folder``: its rows, in the order they were written."""
    folder = pathlib.Path(folder)
    if not folder.is_dir():
        raise JaxraceError(f"--results {folder}: no such folder")
    return {p.stem: [{**r, "bench": p.stem} for r in load(p)] for p in sorted(folder.glob("*.jsonl"))}


def figure_data(results: Mapping[str, Sequence[Mapping[str, Any]]]) -> dict[str, Any]:
    """{figure name: the data it draws} for every figure whose results file holds something to draw."""
    from jaxrace.viz.results_plots import FIGURES as PLOTS

    out = {}
    for fig in FIGURES:
        data = PLOTS[fig.name][0](results.get(fig.bench, ()))
        if data is not None:
            out[fig.name] = data
    return out


def figure_outputs(results_dir: pathlib.Path | str, docs: pathlib.Path | str) -> dict[pathlib.Path, tuple]:
    """What the report draws: {png path: (figure name, data)}, in ``figures/`` beside the results page."""
    folder = pathlib.Path(docs).parent / FIGURE_DIR
    return {folder / f"{name}.png": (name, data) for name, data in figure_data(read_results(results_dir)).items()}


def stale_figures(figures: Mapping[pathlib.Path, tuple]) -> list[pathlib.Path]:
    """The pictures that are missing or were drawn from other data than the results hold now.

    Compared by the data hash each PNG carries (``jaxrace.viz.results_plots``),
    not by its pixels, which differ between matplotlib versions.
    """
    from jaxrace.viz.results_plots import data_hash, png_data_hash

    return [path for path, (_, data) in figures.items() if png_data_hash(path) != data_hash(data)]


def outputs(results_dir: pathlib.Path | str, docs: pathlib.Path | str,
            readme: pathlib.Path | str) -> dict[pathlib.Path, str]:
    """What the report writes: {path: text} for the results page and the README."""
    results = read_results(results_dir)
    readme = pathlib.Path(readme)
    if not readme.is_file():
        raise JaxraceError(f"--readme {readme}: no such file")
    return {pathlib.Path(docs): results_markdown(results),
            readme: with_block(readme.read_text(), headline_block(results), readme)}


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--results", default=str(ROOT / "benchmarks" / "results"), help="results folder")
    ap.add_argument("--docs", default=str(ROOT / "docs" / "results.md"), help="the results page to write")
    ap.add_argument("--readme", default=str(ROOT / "README.md"), help="the README whose block to rewrite")
    ap.add_argument("--check", action="store_true", help="write nothing; exit 1 if a file differs")
    args = ap.parse_args(argv)
    try:
        files = outputs(args.results, args.docs, args.readme)
        figures = figure_outputs(args.results, args.docs)
    except JaxraceError as e:
        print(f"report: error: {e}", file=sys.stderr)
        return 2
    stale = [path for path, text in files.items() if not path.is_file() or path.read_text() != text]
    stale_pictures = stale_figures(figures)
    if args.check:
        for path in stale + stale_pictures:
            print(f"{path} is not what `{REPORT_COMMAND}` makes from the results files; run it", file=sys.stderr)
        return 1 if stale or stale_pictures else 0
    for path in stale:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(files[path])
        print(f"wrote {path}")
    if stale_pictures:
        from jaxrace.viz.results_plots import FIGURES as PLOTS

        for path in stale_pictures:
            name, data = figures[path]
            PLOTS[name][1](data, path)
            print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
