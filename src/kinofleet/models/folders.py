"""Loading any model folder kinofleet writes, by the format its ``config.json`` records
(docs/data-format.md); each model module reads and validates its own folders.

    >>> model, meta, history = load_folder("models/car-new2")                # doctest: +SKIP
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

from kinofleet.data.files import CONFIG_FILE, read_json_or_empty
from kinofleet.errors import KinofleetError
from kinofleet.models import anycar, bicycle, history_mlp, kinodynamics, plain_mlp

# format -> loader (model_dir) -> (model, config.json contents)
FORMATS: dict[str, Callable[[Path], tuple[Any, dict]]] = {
    kinodynamics.FORMAT: kinodynamics.load_model,  # From Scratch, neighbours, CAR, MAML
    plain_mlp.FORMAT: plain_mlp.load_plain_mlp,  # kinofleet's method
    anycar.FORMAT: anycar.load_anycar,
    bicycle.FORMAT: bicycle.load_bicycle,
    history_mlp.FORMAT: history_mlp.load_history_mlp,  # the model study's class
}


class Loaded(NamedTuple):
    """A saved model folder ready to score: the model, its ``config.json`` and the transitions it needs first."""

    model: Any  # callable (state (B, S), action (B, A)) -> target (B, 6)
    meta: dict
    history: int  # windows can only be scored from transition ``history`` on (0: any window)


def load_folder(model_dir: str | Path) -> Loaded:
    """Any saved model folder kinofleet writes (:class:`Loaded`); a one-line :class:`KinofleetError`
    naming the folder or file otherwise, listing every accepted format for an unknown one."""
    model_dir = Path(model_dir)
    path = model_dir / CONFIG_FILE
    if not model_dir.is_dir():
        why = "it is a file" if model_dir.exists() else "it does not exist"
        raise KinofleetError(f"{model_dir}: not a model folder ({why})")
    if not path.is_file():
        raise KinofleetError(f"{path}: missing; a model folder holds {CONFIG_FILE} (and its weights)")
    fmt = read_json_or_empty(path).get("format")
    if fmt not in FORMATS:
        got = "no 'format' field (or not JSON)" if fmt is None else f"format {fmt!r}"
        raise KinofleetError(f"{path}: {got}; expected a 'format' of {', '.join(FORMATS)}")
    model, meta = FORMATS[fmt](model_dir)
    return Loaded(model, meta, int(getattr(model, "history", 0)))
