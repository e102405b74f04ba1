"""Bad input over every command: one line naming the problem, exit 2, no traceback, nothing left behind.

Each case runs the command in this process (``jaxrace.cli.main``) from an
empty working folder, beside a small dataset written with the store's own
writer (no simulation, no compile: every case here fails before any race
would run, which is the point). The checks per case:

* exit status 2 and exactly one line on stderr, ``jaxrace: error: ...``,
  holding the expected words (the flag or file the user typed);
* no traceback and no configuration field name (``ClosedLoopConfig.laps``)
  in place of a flag;
* no file or folder created or removed anywhere under the test's folder.

The cases that need a generated dataset (resume with another configuration)
are in tests/test_generate.py, beside its dataset; the ones that need a
process of their own (a signal) are at the end of this file.
"""

from __future__ import annotations

import json
import pathlib
import re
import shutil

import numpy as np
import pytest

from jaxrace.cli import FINITE, IN_FOLDER, OUT_FOLDER, SEED, build_parser, main
from jaxrace.data import format as F
from jaxrace.data import store as S
from jaxrace.drivers.registry import parse_options
from jaxrace.errors import JaxraceError

BIG = str(2**64)


def _records(num_races=2, num_steps=20, num_cars=2):
    out = {}
    for name, f in F.CAR_FIELDS.items():
        out[name] = np.full((num_races, num_steps, num_cars) + f.shape, f.fill, f.np_dtype)
    out["active"][:] = 1
    out["x"][:] = np.linspace(0, 10, num_steps, dtype=np.float32)[None, :, None]
    return out


def _dataset(folder: pathlib.Path, num_shards=2) -> None:
    infos = []
    for i in range(num_shards):
        meta = [{"track": "t", "cars": 2, "seed": 0} for _ in range(2)]
        infos.append(S.write_shard(S.shard_path(folder, i), _records(), meta, {"name": "t"}, config={"seed": 0}))
    S.write_manifest(folder, {"seed": 0}, infos, shard_config={"seed": 0})


def _edit_manifest(folder: pathlib.Path, change) -> None:
    path = folder / "manifest.json"
    manifest = json.loads(path.read_text())
    change(manifest)
    path.write_text(json.dumps(manifest))


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    """A good dataset and copies with a damaged manifest, by name."""
    root = tmp_path_factory.mktemp("datasets")
    good = root / "good"
    _dataset(good)
    out = {"good": good}

    def variant(name, change):
        folder = root / name
        shutil.copytree(good, folder)
        _edit_manifest(folder, change)
        out[name] = folder

    outside = root / "outside.mcap"
    shutil.copy(S.shard_path(good, 0), outside)
    variant("absolute_path", lambda m: m["shards"][0].update(file=str(outside)))
    variant("parent_path", lambda m: m["shards"][0].update(file="../outside.mcap"))
    variant("foreign_name", lambda m: m["shards"][0].update(file="notes.mcap"))
    variant("races_as_text", lambda m: m["shards"][0].update(races="2"))
    variant("samples_as_float", lambda m: m["shards"][0].update(samples=80.0))
    variant("bad_sha", lambda m: m["shards"][0].update(sha256="xyz"))
    variant("shards_not_a_list", lambda m: m.update(shards={"file": "shard-00000.mcap"}))
    variant("car_hours_x1000", lambda m: m["totals"].update(car_hours=m["totals"]["car_hours"] * 1000))
    variant("samples_off", lambda m: m["totals"].update(samples=m["totals"]["samples"] + 1))
    variant("listed_twice", lambda m: m["shards"].__setitem__(1, dict(m["shards"][0])))

    # Entries and totals agree with each other but not with the shards: only reading them tells.
    def inflate(m):
        m["shards"][0]["samples"] *= 2
        m["totals"]["samples"] = sum(s["samples"] for s in m["shards"])
        m["totals"]["car_hours"] = m["totals"]["samples"] / F.SAMPLES_PER_CAR_HOUR

    variant("consistent_but_wrong", inflate)

    # A shard made with another configuration than the manifest records.
    other = root / "other_config"
    shutil.copytree(good, other)
    S.write_shard(S.shard_path(other, 1), _records(), [{"track": "t", "cars": 2, "seed": 7}] * 2, {"name": "t"},
                  config={"seed": 7})
    info = S.shard_info(S.shard_path(other, 1))
    _edit_manifest(other, lambda m: m["shards"][1].update(sha256=info.sha256, bytes=info.bytes) or
                   m["totals"].update(bytes=sum(s["bytes"] for s in m["shards"])))
    out["other_config"] = other

    # 64 bytes flipped inside a shard: its size is right, only its checksum tells.
    flipped = root / "flipped_bytes"
    shutil.copytree(good, flipped)
    shard = S.shard_path(flipped, 1)
    data = bytearray(shard.read_bytes())
    middle = len(data) // 2
    data[middle:middle + 64] = bytes(b ^ 0xFF for b in data[middle:middle + 64])
    shard.write_bytes(bytes(data))
    out["flipped_bytes"] = flipped
    return out


@pytest.fixture(scope="module")
def policies(tmp_path_factory):
    """RCP policy folders: one damaged after saving (64 bytes flipped in its largest weight file), one whose
    weights folder is empty, one whose policy.json is not JSON."""
    from jaxrace.models import rcp as M
    from jaxrace.models.checkpoint import CHECKSUMS_FILE
    from jaxrace.policies.rcp import POLICY_FILE, Policy, save_policy

    root = tmp_path_factory.mktemp("policies")
    out = {}
    for name in ("damaged", "empty_weights", "bad_json"):
        out[name] = root / name
        save_policy(str(out[name]), Policy(model=M.make_rcp_model(M.RCPModelConfig(hidden=(4,)))))
    weights = out["damaged"] / M.WEIGHTS_DIR
    target = max((p for p in weights.rglob("*") if p.is_file() and p.name != CHECKSUMS_FILE),
                 key=lambda p: p.stat().st_size)
    data = bytearray(target.read_bytes())
    data[len(data) // 2:len(data) // 2 + 64] = bytes(b ^ 0xFF for b in data[len(data) // 2:len(data) // 2 + 64])
    target.write_bytes(bytes(data))
    out["damaged_file"] = target
    shutil.rmtree(out["empty_weights"] / M.WEIGHTS_DIR)
    (out["empty_weights"] / M.WEIGHTS_DIR).mkdir()
    (out["bad_json"] / POLICY_FILE).write_text("{not json")
    return out


def _tree(root: pathlib.Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*")}


# (case id, argv with {tmp} / {file} / {dir} / {data:<name>} placeholders, words the message holds)
CASES = [
    # tracks
    ("tracks-show-empty-out", ["tracks", "show", "lvms", "--out", ""], "--out: the output path is empty"),
    ("tracks-show-not-png", ["tracks", "show", "lvms", "--out", "{tmp}/x.jpg"], "must name a .png file"),
    ("tracks-show-out-is-folder", ["tracks", "show", "lvms", "--out", "{dir}"], "is a folder"),
    ("tracks-show-proc", ["tracks", "show", "lvms", "--out", "/proc/x.png"], "cannot write in /proc"),
    ("tracks-show-under-file", ["tracks", "show", "lvms", "--out", "{file}/x.png"], "is a file, not a folder"),
    ("tracks-show-unknown", ["tracks", "show", "daytona", "--out", "{tmp}/x.png"], "unknown track 'daytona'"),
    ("tracks-export-file", ["tracks", "export", "lvms", "--out", "{file}"], "exists and is not a folder"),
    ("tracks-export-proc", ["tracks", "export", "lvms", "--out", "/proc/x"], "cannot write in /proc"),
    ("tracks-export-empty", ["tracks", "export", "lvms", "--out", ""], "--out: the output folder is empty"),
    ("tracks-list-negative", ["tracks", "list", "--procedural", "-1"], "--procedural: must be in 0..1000"),
    ("tracks-list-text", ["tracks", "list", "--procedural", "many"], "--procedural: expected a whole number"),
    ("tracks-list-missing", ["tracks", "list", "{tmp}/none.csv"], "no such track file"),
    # race
    ("race-zero-races", ["race", "--races", "0"], "--races must be at least 1"),
    ("race-text-races", ["race", "--races", "lots"], "--races: expected a whole number"),
    ("race-randomize-nan", ["race", "--randomize", "nan"], "--randomize: must be a finite number"),
    ("race-randomize-inf", ["race", "--randomize", "inf"], "--randomize: must be a finite number"),
    ("race-randomize-negative", ["race", "--randomize", "-0.5"], "--randomize must be in [0, 1)"),
    ("race-randomize-two", ["race", "--randomize", "2"], "--randomize must be in [0, 1)"),
    ("race-seed-65-bits", ["race", "--seed", BIG], "--seed: must be in 0.."),
    ("race-seed-negative", ["race", "--seed", "-1"], "--seed: must be in 0.."),
    ("race-cars", ["race", "--cars", "33"], "--cars must be between 1 and 32"),
    ("race-laps", ["race", "--laps", "0"], "--laps must be at least 1"),
    ("race-png-proc", ["race", "--png", "/proc/x.png"], "--png: /proc/x.png: cannot write in /proc"),
    ("race-png-folder", ["race", "--png", "{dir}"], "--png: {dir}: is a folder"),
    ("race-png-suffix", ["race", "--png", "{tmp}/x.jpg"], "must name a .png file"),
    ("race-driver", ["race", "--driver", "nobody"], "--driver: invalid choice: 'nobody'"),
    ("race-track-file", ["race", "--track", "{tmp}/nowhere.csv"], "no such track file"),
    ("race-too-many", ["race", "--races", "20000000"], "--races 20000000 x --cars 11"),
    ("race-start", ["race", "--start", "sideways"], "--start: invalid choice: 'sideways'"),
    ("race-unknown-track", ["race", "--track", "daytona"], "unknown track 'daytona'"),
    # generate
    ("generate-hours-inf", ["generate", "--hours", "inf", "--out", "{tmp}/d"], "--hours: must be a finite number"),
    ("generate-hours-nan", ["generate", "--hours", "nan", "--out", "{tmp}/d"], "--hours: must be a finite number"),
    ("generate-hours-negative", ["generate", "--hours", "-1", "--out", "{tmp}/d"], "--hours must be positive"),
    ("generate-hours-huge", ["generate", "--hours", "1e9", "--out", "{tmp}/d"], "of disk"),
    ("generate-seed-65-bits", ["generate", "--seed", BIG, "--out", "{tmp}/d"], "--seed: must be in 0.."),
    ("generate-randomize-negative", ["generate", "--randomize", "-0.5", "--out", "{tmp}/d"],
     "--randomize must be in [0, 1), got -0.5"),
    ("generate-randomize-nan", ["generate", "--randomize", "nan", "--out", "{tmp}/d"], "--randomize: must be a finite"),
    ("generate-randomize-two", ["generate", "--randomize", "2", "--out", "{tmp}/d"], "--randomize must be in [0, 1)"),
    ("generate-out-empty", ["generate", "--out", ""], "--out: the output folder is empty"),
    ("generate-out-proc", ["generate", "--out", "/proc/x"], "cannot write in /proc"),
    ("generate-out-file", ["generate", "--out", "{file}"], "exists and is not a folder"),
    ("generate-out-under-file", ["generate", "--out", "{file}/d"], "is a file, not a folder"),
    ("generate-cars", ["generate", "--cars", "0", "--out", "{tmp}/d"], "--cars must be between 1 and 32"),
    ("generate-races-per-shard", ["generate", "--races-per-shard", "0", "--out", "{tmp}/d"],
     "--races-per-shard must be an integer >= 1"),
    ("generate-episode-steps", ["generate", "--episode-steps", "5", "--out", "{tmp}/d"],
     "--episode-steps must be an integer >= 10"),
    ("generate-episode-huge", ["generate", "--episode-steps", "100000000", "--out", "{tmp}/d"], "of host memory"),
    ("generate-track", ["generate", "--track", "{tmp}/nowhere.csv", "--out", "{tmp}/d"], "no such track file"),
    ("generate-unknown-track", ["generate", "--track", "daytona", "--out", "{tmp}/d"], "unknown track 'daytona'"),
    ("generate-mix-unknown-track", ["generate", "--track", "lvms", "--track", "daytona", "--out", "{tmp}/d"],
     "unknown track 'daytona'"),
    ("generate-mix-missing-file", ["generate", "--track", "lvms", "--track", "{tmp}/nowhere.csv",
                                   "--out", "{tmp}/d"], "no such track file"),
    ("generate-mix-share-count", ["generate", "--track", "lvms", "--track", "procedural:1", "--track-share", "1",
                                  "--out", "{tmp}/d"],
     "--track-share given 1 times for 2 track(s) (lvms, procedural:1)"),
    ("generate-share-count-one-track", ["generate", "--track-share", "1", "--track-share", "2", "--out", "{tmp}/d"],
     "--track-share given 2 times for 1 track(s) (lvms)"),
    ("generate-mix-share-zero", ["generate", "--track", "lvms", "--track", "procedural:1", "--track-share", "1",
                                 "--track-share", "0", "--out", "{tmp}/d"],
     "--track-share must be positive and finite, got 0.0"),
    ("generate-mix-share-negative", ["generate", "--track", "lvms", "--track", "procedural:1", "--track-share", "-1",
                                     "--track-share", "1", "--out", "{tmp}/d"], "--track-share must be positive"),
    ("generate-mix-share-nan", ["generate", "--track", "lvms", "--track", "procedural:1", "--track-share", "nan",
                                "--track-share", "1", "--out", "{tmp}/d"], "--track-share: must be a finite number"),
    ("generate-mix-twice", ["generate", "--track", "lvms", "--track", "procedural:1", "--track", "lvms",
                            "--out", "{tmp}/d"], "--track lvms is given twice"),
    ("generate-episodes-per-start-0", ["generate", "--episodes-per-start", "0", "--out", "{tmp}/d"],
     "--episodes-per-start must be between 1 and the races per shard (512), got 0"),
    ("generate-episodes-per-start-over", ["generate", "--races-per-shard", "8", "--episodes-per-start", "9",
                                          "--out", "{tmp}/d"], "--episodes-per-start must be between 1 and"),
    # inspect
    ("inspect-missing", ["inspect", "{tmp}/nothing"], "nothing: no such folder"),
    ("inspect-file", ["inspect", "{file}"], "not a folder"),
    ("inspect-empty-folder", ["inspect", "{dir}"], "no dataset manifest"),
    ("manifest-absolute-path", ["inspect", "{data:absolute_path}"], "'file' must be a shard file name"),
    ("manifest-parent-path", ["inspect", "{data:parent_path}"], "'file' must be a shard file name"),
    ("manifest-foreign-name", ["inspect", "{data:foreign_name}"], "'file' must be a shard file name"),
    ("manifest-races-as-text", ["inspect", "{data:races_as_text}"], "'races' must be an integer >= 1, got '2'"),
    ("manifest-samples-as-float", ["inspect", "{data:samples_as_float}"], "'samples' must be an integer"),
    ("manifest-bad-sha", ["inspect", "{data:bad_sha}"], "'sha256' must be 64 lower-case hex digits"),
    ("manifest-shards-not-a-list", ["inspect", "{data:shards_not_a_list}"], "'shards' must be a list"),
    ("manifest-car-hours-x1000", ["inspect", "{data:car_hours_x1000}"], "totals do not match: car_hours"),
    ("manifest-samples-off", ["inspect", "{data:samples_off}"], "totals do not match: samples"),
    ("manifest-listed-twice", ["inspect", "{data:listed_twice}"], "listed twice: shard-00000.mcap"),
    ("verify-recounts", ["inspect", "{data:consistent_but_wrong}", "--verify"], "holds 2 races and 80 samples"),
    ("verify-config", ["inspect", "{data:other_config}", "--verify"], "seed 7 in the shard, 0 in the manifest"),
    ("verify-flipped-bytes", ["inspect", "{data:flipped_bytes}", "--verify"],
     "shard-00001.mcap: sha256 checksum mismatch"),
    # replay
    ("replay-nothing-asked", ["replay", "{data:good}"], "give --out RACE.mcap"),
    ("replay-out-suffix", ["replay", "{data:good}", "--out", "{tmp}/x.png"], "must name a .mcap file"),
    ("replay-png-proc", ["replay", "{data:good}", "--png", "/proc/x.png"], "--png: /proc/x.png: cannot write"),
    ("replay-gif-under-file", ["replay", "{data:good}", "--gif", "{file}/r.gif"],
     "--gif: {file}/r.gif: {file} is a file"),
    ("replay-out-under-file", ["replay", "{data:good}", "--out", "{file}/r.mcap"], "is a file, not a folder"),
    ("replay-race", ["replay", "{data:good}", "--race", "99", "--out", "{tmp}/r.mcap"], "--race must be in 0..3"),
    ("replay-rate", ["replay", "{data:good}", "--rate", "0", "--out", "{tmp}/r.mcap"], "--rate must be between"),
    ("replay-rate-nan", ["replay", "{data:good}", "--rate", "nan", "--out", "{tmp}/r.mcap"], "--rate: must be a"),
    ("replay-not-a-dataset", ["replay", "{dir}", "--out", "{tmp}/r.mcap"], "no dataset manifest"),
    # evaluate rcp
    ("rcp-work-proc", ["evaluate", "rcp", "--work", "/proc/x"], "cannot write in /proc"),
    ("rcp-work-file", ["evaluate", "rcp", "--work", "{file}"], "exists and is not a folder"),
    ("rcp-checkpoint", ["evaluate", "rcp", "--checkpoint", "{tmp}/none", "--work", "{tmp}/w"],
     "is not a policy folder"),
    ("rcp-laps", ["evaluate", "rcp", "--laps", "0", "--work", "{tmp}/w"], "--laps must be >= 1"),
    ("rcp-hours-inf", ["evaluate", "rcp", "--hours", "inf", "--work", "{tmp}/w"], "--hours: must be a finite"),
    ("rcp-hours-negative", ["evaluate", "rcp", "--hours", "-1", "--work", "{tmp}/w"], "--hours must be positive"),
    ("rcp-hours-huge", ["evaluate", "rcp", "--hours", "1e9", "--work", "{tmp}/w"], "of disk"),
    ("rcp-reference", ["evaluate", "rcp", "--reference", "middle", "--work", "{tmp}/w"],
     "--reference: invalid choice: 'middle'"),
    ("rcp-unknown-track", ["evaluate", "rcp", "--track", "daytona", "--work", "{tmp}/w"], "unknown track 'daytona'"),
    ("rcp-seed", ["evaluate", "rcp", "--seed", BIG, "--work", "{tmp}/w"], "--seed: must be in 0.."),
    # evaluate tables
    ("tables-work-proc", ["evaluate", "tables", "--work", "/proc/x"], "cannot write in /proc"),
    ("tables-work-file", ["evaluate", "tables", "--work", "{file}"], "exists and is not a folder"),
    ("tables-data-missing", ["evaluate", "tables", "--work", "{tmp}/w", "--data", "{tmp}/none"], "no such folder"),
    ("tables-data-not-dataset", ["evaluate", "tables", "--work", "{tmp}/w", "--data", "{dir}"],
     "no dataset manifest"),
    ("tables-hours", ["evaluate", "tables", "--work", "{tmp}/w", "--hours", "-1"], "--hours must be a positive"),
    ("tables-hours-huge", ["evaluate", "tables", "--work", "{tmp}/w", "--hours", "1e9", "--quiet"], "of disk"),
    ("tables-steps", ["evaluate", "tables", "--work", "{tmp}/w", "--tpp-steps", "-1"], "--tpp-steps must be"),
    ("tables-rcp-laps", ["evaluate", "tables", "--work", "{tmp}/w", "--rcp-laps", "0"], "--rcp-laps must be"),
    ("tables-seed", ["evaluate", "tables", "--work", "{tmp}/w", "--seed", BIG], "--seed: must be in 0.."),
    ("tables-preset", ["evaluate", "tables", "--work", "{tmp}/w", "--preset", "huge"],
     "--preset: invalid choice: 'huge'"),
    ("tables-table", ["evaluate", "tables", "--work", "{tmp}/w", "--table", "4"], "--table: invalid choice: 4"),
    # evaluate closed-loop
    ("closed-loop-driver", ["evaluate", "closed-loop", "--ego", "nobody"], "unknown driver 'nobody'"),
    ("closed-loop-option-key", ["evaluate", "closed-loop", "--ego", "rcp", "--ego-option", "bogus=1"],
     "driver 'rcp' has no option 'bogus'; its options: checkpoint"),
    ("closed-loop-option-type", ["evaluate", "closed-loop", "--ego", "learned", "--ego-option", "plan_hz=fast"],
     "--ego-option 'plan_hz=fast': plan_hz is float (expected a number)"),
    ("closed-loop-option-form", ["evaluate", "closed-loop", "--ego", "rcp", "--ego-option", "checkpoint"],
     "expected KEY=VALUE"),
    ("closed-loop-option-choice", ["evaluate", "closed-loop", "--ego", "rcp", "--ego-option", "reference=middle"],
     "expected one of raceline, centerline"),
    ("closed-loop-options-none", ["evaluate", "closed-loop", "--ego-option", "x=1"], "its options: none"),
    ("closed-loop-laps", ["evaluate", "closed-loop", "--laps", "0"], "--laps must be an integer >= 1"),
    ("closed-loop-cars", ["evaluate", "closed-loop", "--cars", "40"], "--cars must be an integer in 1..32"),
    ("closed-loop-slot", ["evaluate", "closed-loop", "--grid-slot", "20"], "--grid-slot must be a grid position"),
    ("closed-loop-slot-name", ["evaluate", "closed-loop", "--grid-slot", "pole"], "--grid-slot must be one of"),
    ("closed-loop-races", ["evaluate", "closed-loop", "--races", "0"], "--races must be >= 1"),
    ("closed-loop-checkpoint", ["evaluate", "closed-loop", "--ego", "rcp", "--ego-option", "checkpoint=2024"],
     "2024: not an RCP policy folder"),
    ("closed-loop-too-many", ["evaluate", "closed-loop", "--races", "20000000"], "--races 20000000 x --cars 11"),
    ("closed-loop-png-proc", ["evaluate", "closed-loop", "--png", "/proc/x.png"], "--png: /proc/x.png: cannot write"),
    ("closed-loop-png-suffix", ["evaluate", "closed-loop", "--png", "{tmp}/x.jpg"], "must name a .png file"),
    ("closed-loop-png-under-file", ["evaluate", "closed-loop", "--png", "{file}/x.png"], "is a file, not a folder"),
    ("closed-loop-unknown-track", ["evaluate", "closed-loop", "--track", "daytona"], "unknown track 'daytona'"),
    ("closed-loop-damaged-policy", ["evaluate", "closed-loop", "--ego", "rcp", "--ego-option",
                                    "checkpoint={policy:damaged}"], "{policy:damaged_file}: sha256 checksum mismatch"),
    ("closed-loop-empty-weights", ["evaluate", "closed-loop", "--ego", "rcp", "--ego-option",
                                   "checkpoint={policy:empty_weights}"], "weights: empty checkpoint folder"),
    ("closed-loop-policy-json", ["evaluate", "closed-loop", "--ego", "rcp", "--ego-option",
                                 "checkpoint={policy:bad_json}"], "policy.json: not valid JSON"),
    ("rcp-damaged-policy", ["evaluate", "rcp", "--checkpoint", "{policy:damaged}", "--work", "{tmp}/w", "--quiet"],
     "{policy:damaged_file}: sha256 checksum mismatch"),
    # the command line itself
    ("no-command", [], "the following arguments are required: COMMAND"),
    ("unknown-command", ["fly"], "invalid choice: 'fly'"),
    ("unknown-flag", ["race", "--turbo"], "unrecognized arguments: --turbo"),
]


@pytest.mark.parametrize("argv, words", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_is_one_line_exit_2_and_leaves_nothing(argv, words, datasets, policies, tmp_path, monkeypatch,
                                                         capsys):
    (tmp_path / "a_file").write_text("not a folder")
    (tmp_path / "a_folder.png").mkdir()
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)

    def fill(text):
        text = text.replace("{tmp}", str(tmp_path)).replace("{file}", str(tmp_path / "a_file"))
        text = text.replace("{dir}", str(tmp_path / "a_folder.png"))
        text = re.sub(r"\{data:(\w+)\}", lambda m: str(datasets[m.group(1)]), text)
        return re.sub(r"\{policy:(\w+)\}", lambda m: str(policies[m.group(1)]), text)

    argv, words = [fill(a) for a in argv], fill(words)
    before, data_before = _tree(tmp_path), {k: _tree(v) for k, v in datasets.items()}
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.endswith("\n") and err.count("\n") == 1, err
    assert err.startswith("jaxrace: error: ") and words in err, err
    assert "Traceback" not in err and "Config." not in err, err
    assert _tree(tmp_path) == before
    assert {k: _tree(v) for k, v in datasets.items()} == data_before


def _train_script(name):
    import importlib.util

    path = pathlib.Path(__file__).resolve().parents[1] / "train" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"train_{name}_bad_input", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


TRAIN_CASES = [
    ("tpp", ["--data", "{tmp}/none", "--out", "{tmp}/o"], "argument --data: {tmp}/none: no such folder"),
    ("tpp", ["--data", "{data:good}", "--out", "/proc/x"], "argument --out: /proc/x: cannot write in /proc"),
    ("tpp", ["--data", "{data:good}", "--out", "{tmp}/o", "--steps", "0"], "--steps must be a positive integer"),
    ("tpp", ["--data", "{data:good}", "--out", "{tmp}/o", "--lr", "-1"], "--lr must be a finite number >= 0"),
    ("tpp", ["--data", "{data:good}"], "the following arguments are required: --out"),
    ("rcp", ["--data", "{file}", "--out", "{tmp}/o"], "argument --data: {file}: not a folder"),
    ("rcp", ["--data", "{data:good}", "--out", "{file}"], "argument --out: {file}: exists and is not a folder"),
    ("baselines", ["--data", "{data:good}", "--out", "{tmp}/o", "nobody"], "unknown baseline 'nobody'"),
    ("ppo", ["--out", "{file}/x"], "argument --out: {file}/x: {file} is a file, not a folder"),
    ("tpp", ["--data", "{data:good}", "--out", "{tmp}/o", "--devices", "0"], "--devices must be a whole number in 1.."),
    ("rcp", ["--data", "{data:good}", "--out", "{tmp}/o", "--num-processes", "2", "--process-id", "2"],
     "--process-id 2 is not one of the 2 processes"),
    ("baselines", ["--data", "{data:good}", "--out", "{tmp}/o", "--coordinator", "nowhere"],
     "--coordinator must be HOST:PORT"),
]


@pytest.mark.parametrize("script, argv, words", TRAIN_CASES,
                         ids=[f"{c[0]}-{i}" for i, c in enumerate(TRAIN_CASES)])
def test_train_scripts_answer_bad_input_as_the_command_does(script, argv, words, datasets, tmp_path, capsys):
    """train/*.py: the same one line ``jaxrace: error: ...`` naming the flag, exit 2, nothing made."""
    (tmp_path / "a_file").write_text("not a folder")

    def fill(text):
        text = text.replace("{tmp}", str(tmp_path)).replace("{file}", str(tmp_path / "a_file"))
        return str(datasets[text[len("{data:"):-1]]) if text.startswith("{data:") else text

    argv, words = [fill(a) for a in argv], fill(words)
    before = _tree(tmp_path)
    assert _train_script(script).main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("jaxrace: error: ") and words in err, err
    assert "Config." not in err and "Traceback" not in err, err
    assert _tree(tmp_path) == before


def _commands(parser=None, prefix=()):
    """Every command the parser knows, as word tuples (("tracks", "show"), ("race",), ...)."""
    import argparse

    parser = parser or build_parser()
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        return [prefix]
    return [c for a in subs for name, sub in a.choices.items() for c in _commands(sub, (*prefix, name))]


def test_the_table_covers_every_command():
    """A command added to the CLI without a bad-input case here fails this test."""
    covered = {tuple(argv[:len(c)]) for _, argv, _ in CASES for c in _commands() if tuple(argv[:len(c)]) == c}
    assert set(_commands()) - covered == set()


def test_save_into_an_unwritable_results_folder_is_refused_before_work(tmp_path, monkeypatch, capsys):
    """``--save`` is checked before the command runs: a results folder under a file is one line, nothing made."""
    (tmp_path / "a_file").write_text("not a folder")
    monkeypatch.setenv("JAXRACE_RESULTS_DIR", str(tmp_path / "a_file" / "results"))
    before = _tree(tmp_path)
    assert main(["race", "--races", "1", "--save", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("jaxrace: error: --save: cannot write results to "), err
    assert _tree(tmp_path) == before


def test_the_good_dataset_reads_and_verifies(datasets, capsys):
    """The damaged copies above fail for their damage alone: the dataset they come from is sound."""
    assert main(["inspect", str(datasets["good"]), "--verify"]) == 0
    assert "verified: 2 shards read back" in capsys.readouterr().out
    assert S.Dataset(datasets["good"]).verify() == {"shards": 2, "races": 4, "samples": 160,
                                                    "car_hours": 160 / F.SAMPLES_PER_CAR_HOUR,
                                                    "bytes": sum(p.stat().st_size for p in
                                                                 datasets["good"].glob("*.mcap"))}


def test_every_output_number_and_seed_flag_is_checked_by_the_parser():
    """Each flag that names an output, a float or a seed has a type that refuses bad values before any work."""
    parser = build_parser()
    checked_paths = {OUT_FOLDER, IN_FOLDER}

    def walk(p, prog):
        for action in p._actions:
            if hasattr(action, "choices") and isinstance(action.choices, dict):  # subcommands
                for name, sub in action.choices.items():
                    yield from walk(sub, f"{prog} {name}")
            elif action.option_strings or action.dest not in ("help",):
                yield prog, action

    seen = 0
    for prog, action in walk(parser, "jaxrace"):
        flag = "/".join(action.option_strings) or action.dest
        if action.dest in ("out", "png", "gif", "work", "data") and action.nargs != 0:  # (not a switch)
            assert action.type in checked_paths or getattr(action.type, "__name__", "") == "path", (prog, flag)
            seen += 1
        if action.dest == "seed":
            assert action.type is SEED, (prog, flag)
        if action.type is float:
            pytest.fail(f"{prog} {flag}: a plain float takes inf and nan; use FINITE")
        if action.type is int:
            pytest.fail(f"{prog} {flag}: use integer() (a whole number, with its bounds)")
        if action.type is FINITE:
            seen += 1
    assert seen > 10


def test_driver_options_are_parsed_by_their_declared_type():
    assert parse_options("rcp", ["checkpoint=2024"]) == {"checkpoint": "2024"}
    opts = parse_options("learned", ["planner=runs/tpp", "plan_hz=20", "plan_steps=3", "keep_distance=true"])
    assert opts == {"planner": "runs/tpp", "plan_hz": 20.0, "plan_steps": 3, "keep_distance": True}
    assert isinstance(opts["plan_hz"], float) and isinstance(opts["plan_steps"], int)
    search = parse_options("learned", ["plan_method=ascent", "consistency_weight=0"])
    assert search == {"plan_method": "ascent", "consistency_weight": 0.0}
    assert isinstance(search["consistency_weight"], float)
    for bad, words in ((["plan_steps=2.5"], "expected an integer"), (["plan_hz=inf"], "finite"),
                       (["planner="], "expected a value"), (["rcp=a", "rcp=b"], "given twice"),
                       (["keep_distance=maybe"], "true or false"), (["plan_method=newton"], "lattice, ascent"),
                       (["consistency_weight=nan"], "finite")):
        with pytest.raises(JaxraceError, match=words):
            parse_options("learned", bad, "--ego-option")


def test_an_output_file_in_a_missing_folder_is_written_there(tmp_path, capsys):
    """A missing parent folder of an output file is made when the file is written (and only then)."""
    out = tmp_path / "new" / "deeper" / "lvms.png"
    assert main(["tracks", "show", "lvms", "--out", str(out)]) == 0
    assert out.read_bytes()[:4] == b"\x89PNG"
    assert sorted(p.name for p in out.parent.iterdir()) == ["lvms.png"]  # no temporary file beside it


def test_a_failed_write_leaves_no_temporary_file(tmp_path):
    from jaxrace.paths import atomic_file

    target = tmp_path / "x.png"
    with pytest.raises(RuntimeError):
        with atomic_file(target, ".png") as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("the writer failed")
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(KeyboardInterrupt):
        with atomic_file(target) as tmp:
            tmp.write_bytes(b"half")
            raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == []


def test_made_folder_removes_only_what_it_made_and_left_empty(tmp_path):
    from jaxrace.paths import made_folder

    with pytest.raises(KeyboardInterrupt):
        with made_folder(tmp_path / "a" / "b"):
            raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(RuntimeError):
        with made_folder(tmp_path / "a" / "b") as folder:
            (folder / "shard").write_text("kept")
            raise RuntimeError
    assert (tmp_path / "a" / "b" / "shard").exists()


def test_config_field_names_become_the_flags_the_user_typed():
    from jaxrace.cli import CONFIG_FLAGS
    from jaxrace.config import flag_message

    flags = CONFIG_FLAGS["evaluate closed-loop"]
    assert flag_message("ClosedLoopConfig.laps must be an integer >= 1, got 0", flags) == \
        "--laps must be an integer >= 1, got 0"
    assert flag_message("num_races 5 x ClosedLoopConfig.num_cars 3", flags) == "--races 5 x --cars 3"
    tables = CONFIG_FLAGS["evaluate tables"]
    assert flag_message("hours must be positive, got -1", tables) == "--hours must be positive, got -1"
    # A bare name is replaced only where it starts the message.
    assert flag_message("the hours must be positive", tables) == "the hours must be positive"


def test_resources_refuse_what_cannot_fit():
    from jaxrace import resources

    with pytest.raises(JaxraceError, match=r"needs at least 2 GiB of host memory, 1 GiB available"):
        resources.check_memory("the request", 2 * 2**30, 2**30, "host")
    resources.check_memory("the request", 2**30, None)  # unknown: not refused
    assert resources.host_memory_available() > 0
    with pytest.raises(JaxraceError, match="of disk"):
        resources.check_disk("the dataset", 2**70, "/")


def test_a_checkpoint_without_checksums_loads_with_one_warning_line(tmp_path, capsys):
    """The documented choice for checkpoints saved before checksums: loaded, with a one-line warning naming the
    folder (as every jaxrace program prints warnings), not refused."""
    import argparse

    import jax.numpy as jnp

    from jaxrace.config import run_command
    from jaxrace.models.checkpoint import CHECKSUMS_FILE, load_params, save_params

    params = {"w": jnp.ones((2, 3))}
    folder = tmp_path / "old"
    save_params(str(folder), params)
    (folder / CHECKSUMS_FILE).unlink()
    got = {}

    def run(args):
        got.update(load_params(str(folder), params))

    assert run_command(argparse.ArgumentParser(prog="x"), run, []) == 0
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"jaxrace: warning: {folder}: checkpoint without checksums"), err
    assert float(got["w"].sum()) == 6.0
