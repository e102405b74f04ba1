"""Figures of results rows: simulator throughput, generation phases, training curves, Table I, closed loop.

Each figure is two functions: ``<name>_data(rows)`` picks and arranges the
numbers from results rows (the JSON lines of ``benchmarks/results/*.jsonl``,
or the rows a command is about to print), returning None when the rows hold
nothing to draw; ``plot_<name>(data, path)`` draws exactly that data to a
PNG. The PNG carries the SHA-256 of the data it was drawn from (and of
:data:`FIGURE_VERSION`) in its metadata (:func:`png_data_hash`), so whether
a committed picture is the picture of the committed results is a comparison
of two hashes, not of pixels, which differ between matplotlib versions.

Rows from several machines are never mixed in one figure: the figure shows
the machine of the most recent row (device kind, CPU, cores, backend), and
the most recent row of each configuration on it.
"""

from __future__ import annotations

import hashlib
import json
import math
import pathlib
from typing import Any, Mapping, Sequence

from jaxrace.paths import atomic_file

FIGURE_VERSION = 1  # bump when a figure's drawing changes, so committed pictures are redrawn
HASH_KEY = "jaxrace-data-sha256"
MACHINE = ("device_kind", "cpu", "cores", "backend")
PHASES = ("setup", "compile", "simulate", "write")
CLOSED_LOOP_METRICS = (("clean_finish_rate", "finished clean", 100.0, "%"),
                       ("position_change", "places gained per race", 1.0, ""),
                       ("overtakes_made", "overtakes made per race", 1.0, ""),
                       ("overtakes_suffered", "overtakes suffered per race", 1.0, ""),
                       ("contacts_caused", "contacts caused per race", 1.0, ""),
                       ("courtesy", "courtesy score", 1.0, ""))
TABLE1_METRICS = (("rmse", "RMSE (m)"), ("nll", "NLL (nats per point)"))
Rows = Sequence[Mapping[str, Any]]


# ---------------------------------------------------------------------------
# Hashes and files.


def data_hash(data: Any) -> str:
    """SHA-256 of the figure's data (canonical JSON) and :data:`FIGURE_VERSION`."""
    text = json.dumps({"version": FIGURE_VERSION, "data": data}, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def png_data_hash(path) -> str | None:
    """The data hash a PNG written by :func:`save` carries, or None (no file, not a PNG, no hash)."""
    try:
        from PIL import Image

        with Image.open(path) as image:
            return image.text.get(HASH_KEY) if image.format == "PNG" else None
    except (OSError, ValueError, AttributeError):
        return None


def _figure(width: float, height: float):
    """A matplotlib Figure on the Agg canvas (no pyplot state, safe in any thread)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def save(fig, path, data) -> pathlib.Path:
    """Writes ``fig`` as a PNG at ``path`` with the hash of ``data``; atomically (temporary name, rename)."""
    path = pathlib.Path(path)
    with atomic_file(path, ".png") as tmp:  # (no .tmp.png left behind when drawing fails)
        fig.savefig(tmp, format="png", metadata={HASH_KEY: data_hash(data), "Software": None})
    return path


# ---------------------------------------------------------------------------
# Picking rows.


def _machine(row: Mapping[str, Any]) -> tuple:
    cond = row.get("conditions") or {}
    return tuple(cond.get(k) for k in MACHINE)


def _latest(rows: Rows, keys: Sequence[str]) -> list[Mapping[str, Any]]:
    """The latest row of each configuration (the values of ``keys``) on the machine of the last row."""
    if not rows:
        return []
    here = _machine(rows[-1])
    out: dict[str, Mapping[str, Any]] = {}
    for row in rows:
        if _machine(row) == here:
            out[json.dumps([row.get(k) for k in keys], default=str)] = row
    return list(out.values())


def _number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


# ---------------------------------------------------------------------------
# Simulator throughput.


def sim_throughput_data(rows: Rows) -> dict | None:
    """{"cars": {n: [[races, M car-steps/s, load average or None], ...]}} of the latest runs (one line per
    car count; the host's load when the timing started, as the program recorded it)."""
    picked = _latest([r for r in rows if _number(r.get("car_steps_per_s")) and r.get("races") and r.get("cars")],
                     ("races", "cars", "devices", "block", "steps"))
    if not picked:
        return None
    lines: dict[str, list] = {}
    for r in sorted(picked, key=lambda r: (r["cars"], r["races"])):
        load = r.get("loadavg_1min")
        lines.setdefault(str(r["cars"]), []).append([r["races"], round(r["car_steps_per_s"] / 1e6, 4),
                                                     round(load, 1) if _number(load) else None])
    return {"cars": lines, "device": _machine(picked[-1])[0] or picked[-1].get("device")}


def plot_sim_throughput(data: dict, path) -> pathlib.Path:
    fig = _figure(6.0, 3.6)
    ax = fig.add_subplot()
    for cars, points in data["cars"].items():
        races, rate, load = zip(*points)
        ax.plot(races, rate, marker="o", label=f"{cars} car{'s' if cars != '1' else ''}")
        for x, y, z in points:
            if z is not None:  # (the host's load beside each timing: a shared host slows them all)
                ax.annotate(f"load {z:g}", (x, y), textcoords="offset points", xytext=(4, 6), fontsize="x-small")
    ax.set_xscale("log", base=2)
    ax.set_xticks(sorted({r for points in data["cars"].values() for r, *_ in points}))
    ax.xaxis.set_major_formatter("{x:,.0f}")
    ax.xaxis.set_minor_formatter("")
    ax.set_xlabel("races in one batch")
    ax.set_ylabel("M car-steps per second")
    ax.set_title("Race step throughput" + (f" ({data['device']})" if data.get("device") else ""))
    ax.set_ylim(0, 1.2 * max(y for points in data["cars"].values() for _, y, _ in points))
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    return save(fig, path, data)


# ---------------------------------------------------------------------------
# Generation phases.


def generate_phases_data(rows: Rows) -> dict | None:
    """{"runs": [[label, {phase: s}], ...]}: where the wall time of each latest generation run went."""
    picked = _latest([r for r in rows if isinstance(r.get("phases_s"), Mapping) and _number(r.get("seconds"))],
                     ("hours_requested", "devices", "races_per_shard", "episode_steps", "cold_cache"))
    if not picked:
        return None
    runs = []
    for r in picked:
        phases = {p: round(float(r["phases_s"].get(p, 0.0)), 2) for p in PHASES}
        phases["start-up and the rest"] = round(max(r["seconds"] - sum(phases.values()), 0.0), 2)
        cold = "cold" if r.get("cold_cache") else "warm"
        runs.append([f"{r.get('hours_requested')} car-h, {r.get('devices')} dev., {cold}", phases])
    return {"runs": runs}


def plot_generate_phases(data: dict, path) -> pathlib.Path:
    runs = data["runs"]
    fig = _figure(7.5, 1.5 + 0.55 * len(runs))
    ax = fig.add_subplot()
    labels = [label for label, _ in runs]
    left = [0.0] * len(runs)
    for phase in list(PHASES) + ["start-up and the rest"]:
        width = [phases[phase] for _, phases in runs]
        ax.barh(labels, width, left=left, label=phase)
        left = [a + b for a, b in zip(left, width)]
    ax.set_xlabel("seconds (wall clock)")
    ax.set_title("jaxrace generate: where the time goes")
    fig.legend(*ax.get_legend_handles_labels(), loc="outside lower center", ncols=5, fontsize="small")
    ax.invert_yaxis()
    return save(fig, path, data)


# ---------------------------------------------------------------------------
# Training curves.


def training_curves_data(rows: Rows) -> dict | None:
    """{"runs": [[model, steps, loss, val_steps, val metric name, values], ...]} of the latest run per model.

    Rows as :func:`jaxrace.eval.tables.training_curves` makes them: ``model``,
    ``steps`` and ``loss`` (train lines), ``val_steps`` and ``val`` {metric:
    values}; the first ``rmse`` metric (else the first) is drawn.
    """
    picked = _latest([r for r in rows if r.get("model") and r.get("steps")], ("model", "preset"))
    if not picked:
        return None
    runs = []
    for r in sorted(picked, key=lambda r: r["model"]):
        val = r.get("val") or {}
        name = next((k for k in sorted(val) if k.startswith("rmse")), next(iter(sorted(val)), None))
        runs.append([r["model"], r["steps"], r["loss"], r.get("val_steps", []), name, val.get(name, [])])
    return {"runs": runs}


def plot_training_curves(data: dict, path) -> pathlib.Path:
    runs = data["runs"]
    cols = min(3, len(runs))
    rows = math.ceil(len(runs) / cols)
    fig = _figure(3.4 * cols, 2.6 * rows)
    for i, (model, steps, loss, val_steps, name, values) in enumerate(runs):
        ax = fig.add_subplot(rows, cols, i + 1)
        ax.plot(steps, loss, color="tab:blue", label="train loss")
        ax.set_title(model)
        ax.set_xlabel("step")
        ax.set_ylabel("train loss", color="tab:blue")
        ax.grid(alpha=0.3)
        if name and any(v is not None for v in values):
            twin = ax.twinx()
            pts = [(s, v) for s, v in zip(val_steps, values) if v is not None]
            twin.plot(*zip(*pts), color="tab:orange", marker="o", linestyle="--")
            twin.set_ylabel(f"val {name}", color="tab:orange")
    fig.suptitle("Training curves (each model's own loss)")
    return save(fig, path, data)


# ---------------------------------------------------------------------------
# Table I.


def table1_data(rows: Rows) -> dict | None:
    """{"scenes": [...], "models": [...], "horizons": [...], "values": {metric: {scene: {model: [per horizon]}}}}
    of the latest Table I run (the rows sharing its preset, dataset and run time)."""
    t1 = [r for r in rows if r.get("table", "table1") == "table1" and r.get("scene") and r.get("model")]
    if not t1:
        return None
    last = t1[-1]
    run = [r for r in t1 if all(r.get(k) == last.get(k) for k in ("preset", "dataset_sha256", "seconds"))]
    horizons = sorted({k.split("_", 1)[1] for r in run for k in r if k.startswith(("rmse_", "nll_"))},
                      key=lambda h: float(h.rstrip("s")))
    scenes = list(dict.fromkeys(r["scene"] for r in run))
    models = list(dict.fromkeys(r["model"] for r in run))
    values: dict = {}
    for metric, _ in TABLE1_METRICS:
        values[metric] = {s: {m: [None] * len(horizons) for m in models} for s in scenes}
        for r in run:
            for j, h in enumerate(horizons):
                v = r.get(f"{metric}_{h}")
                values[metric][r["scene"]][r["model"]][j] = v if _number(v) else None
    return {"scenes": scenes, "models": models, "horizons": horizons, "values": values,
            "preset": last.get("preset")}


def plot_table1(data: dict, path) -> pathlib.Path:
    scenes, models, horizons = data["scenes"], data["models"], data["horizons"]
    fig = _figure(3.6 * len(scenes) + 1.0, 5.2)
    width = 0.8 / max(len(horizons), 1)
    for i, (metric, label) in enumerate(TABLE1_METRICS):
        for j, scene in enumerate(scenes):
            ax = fig.add_subplot(len(TABLE1_METRICS), len(scenes), i * len(scenes) + j + 1)
            for k, h in enumerate(horizons):
                ys = [data["values"][metric][scene][m][k] for m in models]
                xs = [x + (k - (len(horizons) - 1) / 2) * width for x in range(len(models))]
                ax.bar([x for x, y in zip(xs, ys) if y is not None], [y for y in ys if y is not None], width,
                       label=f"{h}")
            ax.set_xticks(range(len(models)), models, fontsize="small")
            ax.set_title(f"{scene}: {label}", fontsize="medium")
            ax.grid(axis="y", alpha=0.3)
            if i == 0 and j == 0:
                ax.legend(title="horizon", fontsize="small")
    fig.suptitle(f"Table I: open-loop planning ({data.get('preset')} preset; lower is better)")
    return save(fig, path, data)


# ---------------------------------------------------------------------------
# Closed loop.


def closed_loop_data(rows: Rows) -> dict | None:
    """{"drivers": [label, ...], "metrics": {key: [value per driver]}}: the latest race of each ego
    (its row and its opponents', pooled) on each track."""
    picked = _latest([r for r in rows if r.get("driver")], ("ego", "driver", "track"))
    if not picked:
        return None
    labels = [f"{r['driver']} ({r.get('races')} races)" if r["driver"] == r.get("ego") or not r.get("ego")
              else f"{r['ego']}'s opponents" for r in picked]
    metrics = {key: [r.get(key) if _number(r.get(key)) else None for r in picked]
               for key, *_ in CLOSED_LOOP_METRICS}
    return {"drivers": labels, "metrics": metrics}


def plot_closed_loop(data: dict, path) -> pathlib.Path:
    drivers = data["drivers"]
    fig = _figure(11.0, 1.6 + 0.9 * len(drivers))
    for i, (key, label, scale, unit) in enumerate(CLOSED_LOOP_METRICS):
        ax = fig.add_subplot(2, 3, i + 1)
        values = [v * scale if v is not None else 0.0 for v in data["metrics"][key]]
        ax.barh(range(len(drivers)), values, color=[f"C{k}" for k in range(len(drivers))])
        ax.set_yticks(range(len(drivers)), drivers if i % 3 == 0 else [""] * len(drivers), fontsize="small")
        ax.invert_yaxis()
        ax.set_title(label + (f" ({unit})" if unit else ""), fontsize="medium")
        ax.axvline(0.0, color="black", linewidth=0.6)
        ax.grid(axis="x", alpha=0.3)
    fig.suptitle("Closed loop: the ego among expert opponents (per car per race; opponents pooled)")
    return save(fig, path, data)


FIGURES = {
    "sim_throughput": (sim_throughput_data, plot_sim_throughput),
    "generate_phases": (generate_phases_data, plot_generate_phases),
    "training_curves": (training_curves_data, plot_training_curves),
    "table1": (table1_data, plot_table1),
    "closed_loop": (closed_loop_data, plot_closed_loop),
}
