"""Kill anywhere (issue 14): SIGKILL of a writing command leaves its data as before or as after, never half.

Each test runs a real ``kinofleet`` command (a subprocess in its own session, :mod:`procs`) once to
completion on tiny inputs, recording its wall time T and what it wrote. Then it runs the command
again and SIGKILLs its process group at 0.6 T and at the first write it makes (a new
entry in its output folders), one after the other on what the previous kill left, and checks after
each kill: the read-only inputs are byte-identical, every folder the command writes is exactly as
before the command or exactly as after the uninterrupted run (hidden temporary ``.NAME.*.tmp``
leftovers aside: they are listed, and the next run must work with them present), and no process
of the killed run survives. A kill that came too late (the run had finished) leaves the "after"
state; the inputs are then restored before the next run. Finally the command is run to
completion on what the last kill left, and its output must equal the uninterrupted run's.
``reproduce`` resumes instead: killed at the first write of its first stage, then at 0.3, 0.6 and
0.9 T, each run resuming the previous one's folder, which after each kill holds only complete files
of the uninterrupted run; the last resumed run's numbers (``results.json``) equal the
uninterrupted ones. ``adapt`` also writes its knowledge base's calibration cache (``ood.json``).

Outputs are compared byte for byte, except JSON documents, which are compared number by number
with :func:`benchmarks.compare_results.compare` (skipping wall times and timestamps) at zero
tolerance. Each kill prints one ``kill-anywhere:`` line (``pytest -s`` shows them).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from benchmarks.compare_results import compare
from conftest import ADAPT_NEIGHBOURS, ADAPT_NEW, snapshot, write_synthetic_fleet
from kinofleet.adapt.pretrained_mlp import PretrainConfig, pretrain
from kinofleet.data.dataset import FleetDataset
from kinofleet.data.exporters import export_vehicle_bag
from kinofleet.data.schema import COL
from kinofleet.fleet.knowledge_base import KnowledgeBase, build_knowledge_base
from kinofleet.fleet.vehicle_models import train_fleet_models
from procs import HAS_PROC, Outcome, cli, cli_env, run_until
from test_reproduce import _tiny_profile

pytestmark = [pytest.mark.slow, pytest.mark.skipif(not HAS_PROC, reason="needs Linux /proc")]

KILL_FRACTIONS = (0.6,)  # of the uninterrupted wall time; then one kill at the first write
RUN_TIMEOUT_S = 300.0


# --- folder states ---------------------------------------------------------------------------------
def _hidden_temp(rel: Path) -> bool:
    """A temporary file or folder of an atomic write (``.NAME.XXXX.tmp``), or inside one."""
    return any(p.startswith(".") and p.endswith(".tmp") for p in rel.parts)


def visible(root: Path) -> dict[str, bytes]:
    """The files under ``root`` a user sees (temporaries of atomic writes left out); {} when absent."""
    return {k: v for k, v in snapshot(root).items() if not _hidden_temp(Path(k))}


def leftovers(root: Path) -> list[str]:
    """The temporaries of atomic writes under ``root`` (top-most ones only)."""
    found = [p for p in root.rglob("*") if p.name.startswith(".") and p.name.endswith(".tmp")]
    return sorted(str(p.relative_to(root)) for p in found if not _hidden_temp(p.parent.relative_to(root)))


def _steady(doc):
    """A JSON document without what differs between identical runs beyond compare()'s skips: a
    knowledge-base manifest's sha256 of its JSON files (which hold wall times)."""
    if isinstance(doc, dict) and isinstance(doc.get("files"), dict):
        doc = {**doc, "files": {k: (None if k.endswith(".json") else v) for k, v in doc["files"].items()}}
    return doc


def differences(a: dict[str, bytes], b: dict[str, bytes]) -> list[str]:
    """What differs between two folder states: files, bytes, or JSON numbers (times skipped)."""
    out = [f"{k}: only in the first" for k in sorted(a.keys() - b.keys())]
    out += [f"{k}: only in the second" for k in sorted(b.keys() - a.keys())]
    for k in sorted(a.keys() & b.keys()):
        if a[k] == b[k]:
            continue
        if not k.endswith(".json"):
            out.append(f"{k}: bytes differ")
            continue
        try:
            docs = [_steady(json.loads(x)) for x in (a[k], b[k])]
        except ValueError:
            out.append(f"{k}: not complete JSON")
            continue
        out += compare(*docs, 0.0, k)[1]
    return out


def which(state: dict[str, bytes], before: dict[str, bytes], after: dict[str, bytes]) -> str | None:
    """``before``, ``after``, or None (half written). A fleet dataset has one more state: killed
    between the rename of a new vehicle's Parquet file and that of ``fleet.json``, it reads as
    before and holds the complete new file, unlisted (a re-run replaces it)."""
    if not differences(state, before):
        return "before"
    if not differences(state, after):
        return "after"
    new = {k: v for k, v in state.items() if k not in before}
    if (
        "fleet.json" in before
        and all(k.endswith(".parquet") and k in after for k in new)
        and not differences({k: v for k, v in state.items() if k in before}, before)
        and not differences(new, {k: after[k] for k in new})
    ):
        return f"before (+ complete unlisted {', '.join(sorted(new))})"
    return None


def assert_readable(root: Path) -> None:
    """A fleet dataset under ``root`` opens and every vehicle's Parquet file matches fleet.json."""
    if (root / "fleet.json").exists():
        ds = FleetDataset.open(root)
        for name in ds.names:
            ds.table(name)


def test_the_state_check_tells_half_written_data():
    """The checker itself: before, after, the unlisted-Parquet state of a dataset, and half states."""
    before = {"fleet.json": b'{"v": 1}', "vehicles/a.parquet": b"A"}
    after = {"fleet.json": b'{"v": 2}', "vehicles/a.parquet": b"A", "vehicles/b.parquet": b"B"}
    assert which(dict(before), before, after) == "before" and which(dict(after), before, after) == "after"
    assert which({**before, "vehicles/b.parquet": b"B"}, before, after).startswith("before (+ complete unlisted")
    assert which({**before, "vehicles/b.parquet": b"B-half"}, before, after) is None  # a partial new file
    assert which({"fleet.json": b'{"v": 2}', "vehicles/a.parquet": b"A"}, before, after) is None  # listed, missing
    assert which({"model.safetensors": b"W"}, {}, {"model.safetensors": b"W", "config.json": b"{}"}) is None
    # JSON documents compare by their numbers, wall times and timestamps aside
    a, b = b'{"loss": 0.5, "wall_s": 1.0, "created": "x"}', b'{"loss": 0.5, "wall_s": 2.0, "created": "y"}'
    assert differences({"c.json": a}, {"c.json": b}) == []
    assert differences({"c.json": a}, {"c.json": b'{"loss": 0.6, "wall_s": 1.0, "created": "x"}'}) != []
    assert differences({"c.json": b'{"loss": 0.'}, {"c.json": a}) == ["c.json: not complete JSON"]


# --- one command, killed anywhere ------------------------------------------------------------------
@dataclass
class Case:
    """A writing command and its folders under ``work``."""

    name: str
    args: list
    work: Path
    copies: dict[str, Path]  # folder under work -> the pristine source it is copied from (fresh inputs)
    written: list[str]  # folders under work it writes: its output (appended to, or created), then caches
    read_only: list[str]  # folders and files under work it must leave byte-identical

    def reset(self) -> None:
        """Fresh inputs, no outputs (what the command starts from)."""
        for rel in self.written:
            shutil.rmtree(self.work / rel, ignore_errors=True)
        for rel, src in self.copies.items():
            shutil.rmtree(self.work / rel, ignore_errors=True)
            shutil.copytree(src, self.work / rel) if src.is_dir() else shutil.copy2(src, self.work / rel)

    def states(self) -> dict[str, dict[str, bytes]]:
        return {rel: visible(self.work / rel) for rel in self.written}

    def inputs(self) -> dict[str, dict[str, bytes]]:
        return {rel: snapshot(self.work / rel) if (self.work / rel).is_dir() else {rel: (self.work / rel).read_bytes()}
                for rel in self.read_only}  # fmt: skip

    def run(self) -> float:
        """Run the command to completion; its wall time."""
        t0 = time.monotonic()
        r = subprocess.run(cli(*self.args), env=cli_env(), capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
        assert r.returncode == 0, f"{self.name}: exit {r.returncode}\n{r.stderr[-3000:]}"
        return time.monotonic() - t0

    def killed_run(self, label: str, trigger: Callable[[float], bool], inputs: dict) -> Outcome:
        """A run SIGKILLed by ``trigger``: no process of it survives, it succeeded if it ended first, and
        its read-only inputs are unchanged."""
        out = run_until(self.args, trigger, timeout_s=RUN_TIMEOUT_S)
        assert not out.survivors, f"{self.name}: alive after SIGKILL of the process group: {out.survivors}"
        if not out.killed:
            assert out.returncode == 0, f"{self.name} re-run after a kill failed: {out.stderr[-3000:]}"
        assert self.inputs() == inputs, f"{self.name} killed at {label}: its read-only inputs changed"
        return out

    def report(self, label: str, out: Outcome, wall: float, found: str, root: Path) -> None:
        when = "killed" if out.killed else "finished before the kill"
        left = leftovers(root) if root.exists() else []
        print(
            f"kill-anywhere: {self.name}: {when} at {label} ({out.elapsed_s:.2f} s of T = {wall:.2f} s): {found}; "
            f"temporaries left: {left or 'none'}"
        )

    def first_write(self, under: Path | None = None) -> Callable[[float], bool]:
        """A trigger that fires once a new entry shows in a written folder or next to it (or under ``under``)."""

        def entries() -> set[str]:
            if under is not None:
                return {str(p) for p in under.rglob("*")} if under.is_dir() else set()
            names = {str(p) for p in self.work.iterdir()}
            for rel in self.written:
                if (self.work / rel).is_dir():
                    names |= {str(p) for p in (self.work / rel).rglob("*")}
            return names

        start = entries()
        return lambda _t: entries() != start


def kill_anywhere(case: Case) -> None:
    case.reset()
    before, inputs = case.states(), case.inputs()
    wall = case.run()
    after = case.states()
    assert after != before, f"{case.name}: the uninterrupted run wrote nothing"
    assert case.inputs() == inputs, f"{case.name}: the uninterrupted run changed its inputs"

    case.reset()
    points = [(f"{f:g}T", lambda t, f=f: t >= f * wall) for f in KILL_FRACTIONS]
    points.append(("first write", None))
    for label, trigger in points:
        out = case.killed_run(label, trigger or case.first_write(), inputs)
        state = case.states()
        verdicts = {rel: which(state[rel], before[rel], after[rel]) for rel in case.written}
        for rel in case.written:
            assert_readable(case.work / rel)
        for rel, v in verdicts.items():
            assert v is not None, (
                f"{case.name} killed at {label} ({out.elapsed_s:.2f} s): {rel} is neither as before nor as after: "
                f"{differences(state[rel], after[rel])[:6]}"
            )
        case.report(label, out, wall, ", ".join(f"{k} {v}" for k, v in verdicts.items()), case.work)
        if verdicts[case.written[0]] == "after":
            case.reset()  # done already: a re-run would be refused (the name or the folder is taken)
    case.run()  # on what the last kill left (its temporaries included)
    final = case.states()
    for rel in case.written:
        diffs = differences(final[rel], after[rel])
        assert not diffs, f"{case.name}: the re-run after the kills differs from the uninterrupted run: {diffs[:6]}"
    assert case.inputs() == inputs


# --- inputs --------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> dict[str, Path]:
    """Read-only sources of the tests' inputs: a synthetic two-vehicle fleet (4 x 10 s each), a new
    vehicle (3 x 10 s), a knowledge base of the fleet with its vehicle models, small pretrained
    fleet models of kinofleet's method, and one fleet vehicle as a ROS 1 bag and as CSV logs."""
    root = tmp_path_factory.mktemp("pristine")
    fleet = root / "fleet"
    write_synthetic_fleet(fleet, ADAPT_NEIGHBOURS, 4, duration=10.0)
    write_synthetic_fleet(root / "new", (ADAPT_NEW,), 3, seed=1, duration=10.0)
    build_knowledge_base(
        fleet, root / "kb", profile="quick", seed=0, max_iters=10,
        extra_stage=lambda ds, tmp: train_fleet_models(ds, tmp / "models", seed=0, steps=20, workers=1),
    )  # fmt: skip
    ds = FleetDataset.open(fleet)
    pretrain(ds, KnowledgeBase.open(root / "kb"), root / "pretrained", seed=0, config=PretrainConfig(steps=30))
    logs = root / "logs"
    logs.mkdir()
    export_vehicle_bag(fleet, "nb_heavy", logs / "heavy.bag")
    cols = ["t", "x", "y", "z", "roll", "pitch", "yaw", "steer_cmd", "speed_cmd"]
    for i, rows in enumerate(ds.trajectories("nb_heavy")):
        np.savetxt(logs / f"heavy{i}.csv", rows[:, [COL[c] for c in cols]], delimiter=",", header=",".join(cols),
                   comments="")  # fmt: skip
    return {"fleet": fleet, "new": root / "new", "kb": root / "kb", "pretrained": root / "pretrained", "logs": logs}


# --- the commands --------------------------------------------------------------------------------
def test_simulate_append(pristine, tmp_path):
    args = ["simulate", tmp_path / "fleet", "--vehicle", "extra=1.5,0.7,1.2", "--trajectories", "2",
            "--duration", "5", "--workers", "1"]  # fmt: skip
    kill_anywhere(Case("simulate (append)", args, tmp_path, {"fleet": pristine["fleet"]}, ["fleet"], []))


@pytest.mark.parametrize("kind", ["bag", "csv"])
def test_import_append(pristine, tmp_path, kind):
    logs = tmp_path / "logs"
    if kind == "bag":
        src = [logs / "heavy.bag", "--pose-topic", "/odom", "--cmd-topic", "/ackermann_cmd"]
    else:
        src = sorted(logs / p.name for p in pristine["logs"].glob("*.csv"))
    args = ["import", kind, *src, "--out", tmp_path / "fleet", "--vehicle", "imported"]
    copies = {"fleet": pristine["fleet"], "logs": pristine["logs"]}
    kill_anywhere(Case(f"import {kind}", args, tmp_path, copies, ["fleet"], ["logs"]))


def test_build_kb(pristine, tmp_path):
    args = ["build-kb", tmp_path / "fleet", "--out", tmp_path / "kb", "--max-iters", "10", "--model-steps", "20",
            "--workers", "1"]  # fmt: skip
    kill_anywhere(Case("build-kb", args, tmp_path, {"fleet": pristine["fleet"]}, ["kb"], ["fleet"]))


def test_train(pristine, tmp_path):
    args = ["train", tmp_path / "fleet", "--vehicle", "nb_light", "--out", tmp_path / "model", "--steps", "30",
            "--batch", "32"]  # fmt: skip
    kill_anywhere(Case("train", args, tmp_path, {"fleet": pristine["fleet"]}, ["model"], ["fleet"]))


@pytest.mark.parametrize("method", ["kinofleet", "paper"])
def test_adapt(pristine, tmp_path, method):
    # kinofleet's error estimate (three more adaptations before the same write) is left out: what is
    # tested is the write
    extra = ["--method", "paper"] if method == "paper" else ["--pretrained", tmp_path / "pretrained", "--no-estimate"]
    args = ["adapt", tmp_path / "kb", tmp_path / "new", "--out", tmp_path / "model", "--steps", "10", "--batch",
            "32", "--force", *extra]  # fmt: skip
    copies = {k: pristine[k] for k in ("kb", "new", "pretrained")}
    # the knowledge base gains its out-of-distribution calibration cache (ood.json) on first use
    kill_anywhere(Case(f"adapt --method {method}", args, tmp_path, copies, ["model", "kb"], ["new", "pretrained"]))


# --- reproduce: resumed after each kill ------------------------------------------------------------
BINARY = (".parquet", ".safetensors", ".png")  # files a complete run writes the same bytes of


def test_reproduce_resumes_to_the_same_numbers(tmp_path):
    prof = tmp_path / "profile"
    prof.mkdir()
    profile = _tiny_profile(prof)  # test_reproduce's tiny profile, restricted to Table I below
    out = tmp_path / "run"
    case = Case("reproduce", ["reproduce", "--profile", profile, "--out", out, "--tables", "I", "--workers", "1"],
                tmp_path, {}, ["run"], ["profile"])  # fmt: skip
    inputs = case.inputs()
    wall = case.run()
    whole = visible(out)
    numbers = json.loads(whole["results.json"])
    shutil.rmtree(out)

    # the first write under stages/ is the fleet stage's (its temporary folder): a kill in the first
    # stage; then kills spread over T. Each run resumes what the previous kill left.
    points = [("first stage write", case.first_write(under=out / "stages"))]
    points += [(f"{f:g}T", lambda t, f=f: t >= f * wall) for f in (0.3, 0.6, 0.9)]
    for label, trigger in points:
        o = case.killed_run(label, trigger, inputs)
        state = visible(out)
        extra = state.keys() - whole.keys()
        assert not extra, f"reproduce killed at {label}: files a complete run lacks: {extra}"
        for k, v in state.items():
            if k.endswith(".json"):
                json.loads(v)  # complete
            elif k.endswith(BINARY):
                assert v == whole[k], f"reproduce killed at {label}: {k} differs from the uninterrupted run's"
        if "results.json" in state:
            assert not compare(json.loads(state["results.json"]), numbers, 0.0)[1]
        log = (out / "stages.log").read_text().splitlines() if (out / "stages.log").exists() else []
        stages = [" ".join(ln.split()[1:3]) for ln in log]  # "fleet: ran", "new: cached", ...
        case.report(label, o, wall, f"stages.log {stages or 'absent'}", out)
    case.run()  # resume into the same folder
    final = visible(out)
    n, diffs, _ = compare(json.loads(final["results.json"]), numbers, 0.0)
    assert n > 0 and not diffs, f"reproduce: the resumed run's numbers differ: {diffs[:6]}"
    assert [k for k in whole if k.endswith(BINARY) and final.get(k) != whole[k]] == []
    assert case.inputs() == inputs
