"""Files kinofleet writes and reads back: atomic writes, self-describing JSON and model folders.

Every write goes through :func:`atomic_write_bytes` (a temporary file in the same folder, then a
rename), so an interrupted run never leaves a half-written file. Every self-describing file
(``fleet.json``, a knowledge-base manifest, a model's ``config.json``) is read through
:func:`read_versioned_json`, so all report bad files with the same one-line errors. A model folder
holds ``model.safetensors`` (weights, never pickle) and ``config.json`` (format, versions, the
model's own fields and the weights' sha256): :func:`save_model_folder` writes one,
:func:`read_model_config` and :func:`load_weights` read it back, for every model kind.

    >>> save_model_folder(model, "models/car", "kinofleet-kinodynamics-model", 1, fields)   # doctest: +SKIP
    >>> meta = read_model_config("models/car", "kinofleet-kinodynamics-model", 1, ("model",), "a model")  # doctest: +SKIP
    >>> load_weights(model, "models/car", meta)                                           # doctest: +SKIP
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from kinofleet._version import __version__
from kinofleet.errors import KinofleetError

if TYPE_CHECKING:  # torch and safetensors are imported where a model is written or read, so that
    from torch import nn  # the data commands (which write JSON and parquet through here) start fast

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"


# --- atomic writes and versioned JSON -------------------------------------------------------------
# A temporary sibling is named .NAME.PID-XXXXXXXX.tmp: the writer's process id lets the next writer
# of NAME sweep what a killed one left (its process is gone) without touching a live writer's.
_TEMP = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)-[^.]*\.tmp$")


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def sweep_temps(path: Path) -> list[Path]:
    """Remove the hidden temporaries of ``path`` whose writer is gone (what a SIGKILL left); returns them."""
    try:
        entries = list(path.parent.iterdir())
    except OSError:
        return []
    swept = []
    for p in entries:
        m = _TEMP.match(p.name)
        if m is None or m["name"] != path.name or int(m["pid"]) == os.getpid() or _process_alive(int(m["pid"])):
            continue
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)
        swept.append(p)
    return swept


def temp_dir_for(path: Path) -> Path:
    """A new empty hidden folder beside ``path``, to fill and rename onto it (stale ones of ``path`` swept first)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    sweep_temps(path)
    return Path(tempfile.mkdtemp(prefix=f".{path.name}.{os.getpid()}-", suffix=".tmp", dir=path.parent))


RENAME_EXCHANGE = 2  # renameat2 flag (Linux >= 3.15): swap two paths in one step
AT_FDCWD = -100


def _exchange(a: Path, b: Path) -> bool:
    """Swap the paths ``a`` and ``b`` atomically (Linux ``renameat2``); False where the OS or file system cannot."""
    import ctypes
    import errno

    renameat2 = getattr(ctypes.CDLL(None, use_errno=True), "renameat2", None)
    if renameat2 is None:
        return False
    if renameat2(AT_FDCWD, os.fsencode(a), AT_FDCWD, os.fsencode(b), RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP, errno.EOPNOTSUPP):
        return False
    raise OSError(err, os.strerror(err), str(b))


def replace_dir(new: Path, path: Path) -> None:
    """Put the folder ``new`` (a sibling of ``path``) in place of the folder ``path``, whose old
    contents are then removed; ``new`` is gone afterwards.

    Atomic where the OS swaps two paths (Linux): ``path`` holds the old folder or the new one,
    never neither. Elsewhere, two renames: the old folder goes aside to ``.NAME.replaced-PID`` (a
    name no sweep removes: a kill between the renames leaves it there to recover) and comes back
    if the second rename fails. A failure before either leaves ``path`` as it was.
    """
    if _exchange(new, path):
        shutil.rmtree(new, ignore_errors=True)  # now the old folder
        return
    aside = path.parent / f".{path.name}.replaced-{os.getpid()}"
    os.rename(path, aside)
    try:
        os.rename(new, path)
    except BaseException:
        os.rename(aside, path)
        raise
    shutil.rmtree(aside, ignore_errors=True)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder and a rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    sweep_temps(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}-", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; give the file normal permissions
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_json(path: Path, obj: dict) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2) + "\n").encode())


def read_versioned_json(path: Path, fmt: str, version: int, *, reads: str = "format_version", hint: str = "") -> dict:
    """Read a JSON object whose ``format`` must be ``fmt`` and ``format_version`` ``version``.

    Every self-describing file of kinofleet (fleet.json, a knowledge-base manifest, a model
    config) is opened through here, so all report bad files with the same one-line errors.
    """
    try:
        meta = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise KinofleetError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(meta, dict) or meta.get("format") != fmt:
        raise KinofleetError(f"{path}: field 'format' must be {fmt!r}")
    found = meta.get("format_version")
    if found != version:
        raise KinofleetError(
            f"{path}: format_version {found!r} is not supported; this kinofleet ({__version__}) reads "
            f"{reads} {version}{hint}"
        )
    return meta


def read_json_or_empty(path: str | Path) -> dict:
    """A JSON object from ``path``, or ``{}`` when it is missing or unreadable (caches, logs)."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def read_yaml(path: str | Path, what: str = "file"):
    """The parsed YAML document at ``path``; :class:`KinofleetError` naming the file if unreadable or invalid."""
    import yaml

    path = Path(path)
    try:
        return yaml.safe_load(path.read_text())
    except OSError as e:
        raise KinofleetError(f"{path}: cannot read the {what} ({e.strerror})") from None
    except yaml.YAMLError as e:
        raise KinofleetError(f"{path}: not valid YAML ({str(e).splitlines()[0]})") from None


# --- model folders ---------------------------------------------------------------------------
def read_model_config(
    model_dir: str | Path,
    fmt: str,
    version: int,
    required: Sequence[str],
    kind: str,
    weights: bool = True,
) -> dict:
    """The validated ``config.json`` of a model folder (format, version and ``required`` fields checked);
    ``kind`` names the folder in errors (e.g. ``"an AnyCar model"``); ``weights`` False: a folder of
    ``config.json`` alone (an analytic model)."""
    model_dir = Path(model_dir)
    path = model_dir / CONFIG_FILE
    if not model_dir.is_dir():
        why = "it is a file" if model_dir.exists() else "it does not exist"
        raise KinofleetError(f"{model_dir}: not {kind} folder ({why})")
    if not path.is_file():
        holds = f"{CONFIG_FILE} and {WEIGHTS_FILE}" if weights else CONFIG_FILE
        raise KinofleetError(f"{path}: missing; {kind} folder holds {holds}")
    meta = read_versioned_json(path, fmt, version)
    for key in required:
        if key not in meta:
            raise KinofleetError(f"{path}: missing field {key!r}")
    return meta


def save_model_folder(model: nn.Module, model_dir: str | Path, fmt: str, version: int, fields: dict) -> Path:
    """Write ``model``'s weights (safetensors) and ``config.json`` (format, versions, ``fields``) as one
    folder, atomically.

    Every model folder kinofleet writes goes through here; :func:`load_weights` reads the weights back.
    """
    from safetensors.torch import save as st_save

    model_dir = Path(model_dir)
    tensors = {k: v.detach().contiguous().clone() for k, v in model.state_dict().items()}
    # one metadata entry: safetensors writes its entries in hash order, which changes from process to
    # process, so two entries made the files (and sha256) of identical models differ between runs
    blob = st_save(tensors, metadata={"format": f"{fmt} {version}"})
    meta = {
        "format": fmt,
        "format_version": version,
        "kinofleet_version": __version__,
        **fields,
        "weights": {"file": WEIGHTS_FILE, "sha256": hashlib.sha256(blob).hexdigest(), "tensors": len(tensors)},
    }
    # Both files go into a temporary sibling folder renamed into place, so that a kill between the
    # two writes leaves no folder of weights without config.json (a re-run would refuse it as not
    # empty); an existing model folder is replaced file by file, weights first.
    tmp = temp_dir_for(model_dir)
    try:
        atomic_write_bytes(tmp / WEIGHTS_FILE, blob)
        atomic_write_json(tmp / CONFIG_FILE, meta)
        if model_dir.is_dir() and any(model_dir.iterdir()):
            for name in (WEIGHTS_FILE, CONFIG_FILE):
                os.replace(tmp / name, model_dir / name)
        else:
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp, 0o777 & ~umask)  # mkdtemp creates 0700; give the folder normal permissions
            os.replace(tmp, model_dir)  # onto an absent or empty folder: it appears complete, or not at all
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return model_dir


def load_weights(model: nn.Module, model_dir: str | Path, meta: dict) -> None:
    """Load ``meta["weights"]`` (safetensors, sha256-checked) of a model folder into ``model``, then eval mode.

    Shared by every model folder kinofleet writes; :class:`KinofleetError` names the file and what is wrong.
    """
    from safetensors import SafetensorError
    from safetensors.torch import load as st_load

    config_path = Path(model_dir) / CONFIG_FILE
    if not isinstance(meta.get("weights"), dict):
        raise KinofleetError(f"{config_path}: field 'weights' must be an object with 'file' and 'sha256'")
    wpath = Path(model_dir) / str(meta["weights"].get("file", WEIGHTS_FILE))
    if not wpath.is_file():
        raise KinofleetError(f"{wpath}: missing weights file of the model")
    blob = wpath.read_bytes()
    sha = meta["weights"].get("sha256")
    if sha is not None and hashlib.sha256(blob).hexdigest() != sha:
        raise KinofleetError(
            f"{wpath}: sha256 differs from the one in {CONFIG_FILE}; the file was replaced or is corrupt"
        )
    try:
        tensors = st_load(blob)
    except (SafetensorError, ValueError, OSError) as e:
        raise KinofleetError(f"{wpath}: not a readable safetensors file ({e})") from None
    expected = model.state_dict()
    missing = sorted(set(expected) - set(tensors))
    extra = sorted(set(tensors) - set(expected))
    if missing or extra:
        raise KinofleetError(
            f"{wpath}: tensors do not match the architecture (missing {missing[:3]}, unexpected {extra[:3]})"
        )
    for k, v in tensors.items():
        if v.shape != expected[k].shape:
            raise KinofleetError(
                f"{wpath}: tensor {k!r} has shape {tuple(v.shape)}, expected {tuple(expected[k].shape)}"
            )
    model.load_state_dict(tensors)
    model.eval()
