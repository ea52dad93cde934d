"""ONNX export of a saved kinodynamics model, its JSON sidecar, and an onnxruntime predictor
(docs/deployment.md; ``kinofleet export onnx``).

:func:`export_onnx` writes ``FILE.onnx`` — a single-file graph of the model's one-step form, or of
its window form for a model that predicts a whole window per call (AnyCar; the dynamic bicycle,
whose velocities and wheel angle carry through the window: a ``Scan`` of its step)
(:meth:`kinofleet.models.predictors.Predictor.export_module`) in physical units, the normalisation folded
in, batch dimension dynamic — and ``FILE.json`` (:class:`Sidecar`): the inputs and outputs with
their feature names, the state/action/target definitions (docs/protocol.md §3), the history the
model needs, the rate, the affine next-state map and the source model. Before anything is written,
onnxruntime runs the graph on a seeded random batch drawn around the model's own normalisation and
its outputs must equal PyTorch's within :data:`TOLERANCE`; both files are written atomically.

:class:`OnnxPredictor` runs an exported file through onnxruntime behind the same rollout
interface as the PyTorch models (the controller takes either).

    >>> sidecar = export_onnx("models/car", "car.onnx")                     # doctest: +SKIP
    >>> pred = OnnxPredictor.open("car.onnx"); pred.rollout(s0, actions)     # doctest: +SKIP
"""

from __future__ import annotations

import contextlib
import io
import logging
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from kinofleet._version import __version__
from kinofleet.data.files import atomic_write_bytes, atomic_write_json, read_versioned_json
from kinofleet.data.transitions import ACTION_NAMES, TARGET_NAMES, next_state, state_names
from kinofleet.errors import KinofleetError
from kinofleet.models.folders import load_folder
from kinofleet.models.predictors import (
    STEP,
    WINDOW,
    History,
    InputSpec,
    Predictor,
    model_rate_hz,
    predictor_for,
    rollout_steps,
)

SIDECAR_FORMAT = "kinofleet-onnx-sidecar"
SIDECAR_VERSION = 1
TOLERANCE = 1e-5  # largest |onnxruntime - PyTorch| accepted at export, physical units
OPSET = 18
INSTALL_HINT = "ONNX export needs onnx, onnxscript and onnxruntime: pip install 'kinofleet[export]'"


def require_onnx():
    """``(onnx, onnxruntime)``, or a one-line KinofleetError saying how to install them."""
    try:
        import onnx
        import onnxruntime
        import onnxscript  # noqa: F401  (the exporter needs it)
    except ImportError as e:
        raise KinofleetError(f"{INSTALL_HINT} ({e.name} is missing)") from None
    return onnx, onnxruntime


@dataclass(frozen=True)
class Sidecar:
    """What a program needs to run an exported graph without kinofleet (``FILE.json``)."""

    onnx_file: str  # the graph's file name, beside the sidecar
    kind: str  # "step": (state, action[, history]) -> target; "window": [state0,] [history,] actions -> targets
    inputs: tuple[InputSpec, ...]
    output: InputSpec
    state_kind: str  # "paper" or "extended" (docs/protocol.md §3)
    state_names: tuple[str, ...]
    action_names: tuple[str, ...]
    target_names: tuple[str, ...]
    history: int  # K transitions before the current step the graph reads (0: none)
    history_fields: tuple[str, ...]  # of states, actions, targets, in input order
    max_steps: int | None  # window graphs: most future actions per call
    rate_hz: float
    next_state_weight: tuple[tuple[float, ...], ...]  # (6, S): state_{t+1} = target_t @ W + b
    next_state_bias: tuple[float, ...]  # (S,)
    source: dict  # model folder, method, format, weights sha256
    check: dict  # the export-time onnxruntime-vs-PyTorch comparison
    opset: int

    @property
    def extended(self) -> bool:
        return self.state_kind == "extended"

    def to_json(self) -> dict:
        return {
            "format": SIDECAR_FORMAT,
            "format_version": SIDECAR_VERSION,
            "kinofleet_version": __version__,
            "onnx_file": self.onnx_file,
            "kind": self.kind,
            "inputs": [i.to_json() for i in self.inputs],
            "output": self.output.to_json(),
            "state_kind": self.state_kind,
            "state_names": list(self.state_names),
            "action_names": list(self.action_names),
            "target_names": list(self.target_names),
            "history": self.history,
            "history_fields": list(self.history_fields),
            "max_steps": self.max_steps,
            "rate_hz": self.rate_hz,
            "dt": 1.0 / self.rate_hz,
            "next_state": {
                "doc": "state_{t+1} = target_t @ weight + bias (docs/protocol.md §3); "
                "a history shifts by (state_t, action_t, target_t)",
                "weight": [list(r) for r in self.next_state_weight],
                "bias": list(self.next_state_bias),
            },
            "source": self.source,
            "check": self.check,
            "opset": self.opset,
        }

    @classmethod
    def from_json(cls, d: dict, where: str = "sidecar") -> Sidecar:
        try:
            ns = d["next_state"]
            out = cls(
                onnx_file=str(d["onnx_file"]),
                kind=str(d["kind"]),
                inputs=tuple(InputSpec.from_json(i) for i in d["inputs"]),
                output=InputSpec.from_json(d["output"]),
                state_kind=str(d["state_kind"]),
                state_names=tuple(d["state_names"]),
                action_names=tuple(d["action_names"]),
                target_names=tuple(d["target_names"]),
                history=int(d["history"]),
                history_fields=tuple(d["history_fields"]),
                max_steps=None if d["max_steps"] is None else int(d["max_steps"]),
                rate_hz=float(d["rate_hz"]),
                next_state_weight=tuple(tuple(float(v) for v in r) for r in ns["weight"]),
                next_state_bias=tuple(float(v) for v in ns["bias"]),
                source=dict(d["source"]),
                check=dict(d["check"]),
                opset=int(d["opset"]),
            )
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise KinofleetError(f"{where}: malformed sidecar ({type(e).__name__}: {e})") from None
        if out.kind not in (STEP, WINDOW) or out.state_kind not in ("paper", "extended"):
            raise KinofleetError(f"{where}: field 'kind' must be step or window and 'state_kind' paper or extended")
        if out.state_names != state_names(out.extended) or out.target_names != TARGET_NAMES:
            raise KinofleetError(f"{where}: fields 'state_names'/'target_names' differ from kinofleet's definitions")
        return out


def sidecar_path(onnx_path: str | Path) -> Path:
    """``FILE.json`` beside ``FILE.onnx``."""
    return Path(onnx_path).with_suffix(".json")


def read_sidecar(path: str | Path) -> Sidecar:
    """The :class:`Sidecar` of ``path`` (the ``.json`` itself or its ``.onnx``); KinofleetError naming the file."""
    path = Path(path)
    path = sidecar_path(path) if path.suffix == ".onnx" else path
    if not path.is_file():
        raise KinofleetError(f"{path}: missing; an exported model is FILE.onnx with its sidecar FILE.json")
    return Sidecar.from_json(read_versioned_json(path, SIDECAR_FORMAT, SIDECAR_VERSION), str(path))


def _next_state_map(extended: bool) -> tuple[np.ndarray, np.ndarray]:
    """``(W (6, S), b (S,))`` with ``next_state(y) == y @ W + b``."""
    b = next_state(np.zeros((1, 6)), extended=extended)[0]
    return next_state(np.eye(6), extended=extended) - b, b


def _random_inputs(pred: Predictor, specs: list[InputSpec], batch: int, seed: int) -> dict[str, np.ndarray]:
    """A seeded batch around the model's normalisation (its training data's scale) for every input."""
    rng = np.random.default_rng(seed)
    norm = getattr(pred.model, "normalization", None)
    steps = min(4, pred.max_steps or 4)
    out = {}
    for spec in specs:
        shape = [batch if d == "batch" else steps if d == "steps" else int(d) for d in spec.shape]
        feats = spec.features
        if norm is not None and feats == ACTION_NAMES:
            mean, std = norm.action_mean, norm.action_std
        elif norm is not None and feats == TARGET_NAMES:
            mean, std = norm.target_mean, norm.target_std
        elif norm is not None:
            mean, std = norm.state_mean, norm.state_std
        else:
            mean, std = np.zeros(shape[-1]), np.ones(shape[-1])
        out[spec.name] = (mean + std * rng.standard_normal(shape)).astype(np.float32)
    return out


def _export_bytes(module: torch.nn.Module, specs: list[InputSpec], example: dict[str, np.ndarray], output: str,
                  max_steps: int | None) -> bytes:  # fmt: skip
    """The ONNX model (bytes) of ``module`` traced on ``example``; the batch (and steps) dimensions dynamic."""
    dim = {"batch": torch.export.Dim("batch", min=1), "steps": torch.export.Dim("steps", min=1, max=max_steps)}
    dims = tuple({i: dim[d] for i, d in enumerate(s.shape) if isinstance(d, str)} for s in specs)
    args = tuple(torch.from_numpy(example[s.name]) for s in specs)
    quiet = contextlib.redirect_stdout(io.StringIO())
    loggers = [logging.getLogger(n) for n in ("torch.onnx", "torch.export", "torch._dynamo", "onnxscript")]
    levels = [lg.level for lg in loggers]
    try:
        for lg in loggers:
            lg.setLevel(logging.ERROR)
        with quiet, warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")
            program = torch.onnx.export(
                module, args, dynamo=True, input_names=[s.name for s in specs], output_names=[output],
                dynamic_shapes=dims, opset_version=OPSET, verbose=False, optimize=True,
            )  # fmt: skip
    finally:
        for lg, lv in zip(loggers, levels):
            lg.setLevel(lv)
    return program.model_proto.SerializeToString()


def _session(onnxruntime, model: bytes | str):
    opts = onnxruntime.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    opts.log_severity_level = 3
    return onnxruntime.InferenceSession(model, opts, providers=["CPUExecutionProvider"])


def export_onnx(model_dir: str | Path, out: str | Path, *, check_batch: int = 64, seed: int = 0) -> Sidecar:
    """Export the model folder ``model_dir`` to ``out`` (``.onnx``) and its sidecar; returns the sidecar.

    Every model folder kinofleet writes exports, the fitted dynamic bicycle included: its graph is
    :class:`kinofleet.models.bicycle.BicycleGraph`, the numpy model's maths in float32 torch scanned over
    the steps (a ``window`` graph ``state0 (B, S), actions (B, h, 2) -> targets (B, h, 6)``, any h).
    Raises KinofleetError (nothing written) when onnx is missing, the model has no graph or
    onnxruntime's outputs differ from PyTorch's by more than :data:`TOLERANCE`.
    """
    model_dir, out = Path(model_dir), Path(out)
    if out.suffix != ".onnx":
        raise KinofleetError(f"--out {out}: expected a FILE.onnx path")
    if out.is_dir():
        raise KinofleetError(f"--out {out}: is a folder; give a FILE.onnx path")
    _, onnxruntime = require_onnx()
    model, meta, history = load_folder(model_dir)
    pred = predictor_for(model, history, meta)
    module, specs, output = pred.export_module()
    rate = model_rate_hz(meta, str(model_dir / "config.json"))
    example = _random_inputs(pred, specs, 3, seed)
    try:
        blob = _export_bytes(module, specs, example, output.name, pred.max_steps)
    except Exception as e:  # the exporter raises many kinds; say which model and why, in one line
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise KinofleetError(f"{model_dir}: the ONNX exporter failed on a {type(model).__name__} ({first})") from None
    check = _check(onnxruntime, blob, module, specs, output.name, pred, check_batch, seed)
    if not check["max_abs_error"] <= TOLERANCE:
        raise KinofleetError(
            f"{out}: onnxruntime differs from PyTorch by {check['max_abs_error']:.3g} (> {TOLERANCE:g}) on "
            f"{check_batch} random inputs; nothing written"
        )
    w, b = _next_state_map(pred.extended)
    sidecar = Sidecar(
        onnx_file=out.name, kind=pred.kind, inputs=tuple(specs), output=output,
        state_kind="extended" if pred.extended else "paper", state_names=state_names(pred.extended),
        action_names=ACTION_NAMES, target_names=TARGET_NAMES, history=pred.history,
        history_fields=pred.history_fields, max_steps=pred.max_steps, rate_hz=rate,
        next_state_weight=tuple(tuple(float(v) for v in r) for r in w), next_state_bias=tuple(float(v) for v in b),
        source={
            "model_dir": str(model_dir.resolve()), "method": meta.get("method"), "format": meta.get("format"),
            "model_class": type(model).__name__, "weights_sha256": (meta.get("weights") or {}).get("sha256"),
        },
        check=check, opset=OPSET,
    )  # fmt: skip
    atomic_write_bytes(out, blob)
    atomic_write_json(sidecar_path(out), sidecar.to_json())
    return sidecar


def _check(onnxruntime, blob, module, specs, output, pred, batch, seed) -> dict:
    """onnxruntime vs PyTorch on a seeded random batch (and, for a window graph, every step count up to 4)."""
    sess = _session(onnxruntime, blob)
    worst = 0.0
    steps_list = [1, min(4, pred.max_steps or 4)] if pred.kind == WINDOW else [None]
    for i, steps in enumerate(steps_list):
        feed = _random_inputs(pred, specs, batch, seed + 1 + i)
        if steps is not None:
            feed["actions"] = feed["actions"][:, :steps]
        with torch.no_grad():
            ref = module(*(torch.from_numpy(feed[s.name]) for s in specs)).double().numpy()
        got = sess.run([output], feed)[0].astype(np.float64)
        if got.shape != ref.shape:
            raise KinofleetError(f"the exported graph gives shape {got.shape}, PyTorch {ref.shape}")
        worst = max(worst, float(np.abs(got - ref).max()))
    return {"max_abs_error": worst, "tolerance": TOLERANCE, "batch": batch, "seed": seed,
            "onnxruntime": onnxruntime.__version__, "torch": torch.__version__}  # fmt: skip


class OnnxPredictor(Predictor):
    """An exported graph run by onnxruntime (one thread), behind :class:`~kinofleet.models.predictors.Predictor`'s rollout."""

    def __init__(self, session, sidecar: Sidecar) -> None:
        super().__init__(None, extended=sidecar.extended, history=sidecar.history)
        self.session, self.sidecar = session, sidecar
        self.kind, self.history_fields = sidecar.kind, sidecar.history_fields
        self._names = [i.name for i in sidecar.inputs]
        known = {"state0", "actions", *(f"history_{f}" for f in self.history_fields)}
        if self.kind == WINDOW and not set(self._names) <= known:
            raise KinofleetError(f"window graph inputs {self._names}: expected state0, actions, history_<field>")

    @classmethod
    def open(cls, onnx_path: str | Path) -> OnnxPredictor:
        _, onnxruntime = require_onnx()
        onnx_path = Path(onnx_path)
        sidecar = read_sidecar(onnx_path)
        graph = onnx_path.parent / sidecar.onnx_file
        if not graph.is_file():
            raise KinofleetError(f"{graph}: missing; the sidecar {sidecar_path(onnx_path)} names it")
        return cls(_session(onnxruntime, str(graph)), sidecar)

    @property
    def max_steps(self) -> int | None:
        return self.sidecar.max_steps

    def _run(self, *arrays: Tensor) -> Tensor:
        feed = {n: np.ascontiguousarray(a.detach().numpy(), dtype=np.float32) for n, a in zip(self._names, arrays)}
        return torch.from_numpy(self.session.run([self.sidecar.output.name], feed)[0])

    def rollout(self, state0: Tensor, actions: Tensor, history: History | None = None) -> Tensor:
        self.check_history(history)
        if self.kind == WINDOW:  # inputs by name: state0 (the bicycle), history_<field> (AnyCar), actions
            h = history.expand(len(actions)) if self.history_fields else None
            given = {"state0": state0, "actions": actions, **{f"history_{f}": h.field(f) for f in self.history_fields}}
            return self._run(*(given[n] for n in self._names))
        return rollout_steps(
            self._run, state0, actions, history, fields=self.history_fields, extended=self.extended,
            dt=1.0 / self.sidecar.rate_hz,
        )  # fmt: skip
