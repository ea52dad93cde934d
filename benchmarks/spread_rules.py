"""Rules for the predictive spread, compared on the leave-one-vehicle-out poses (issue 22, part 2).

Reads the poses that ``python -m benchmarks.lovo_spread ... --dump DUMP`` wrote for each training
vehicle played as new (the model, its leave-one-trajectory-out fold members and the truth, on the
test windows, the fitted windows and each fold's held-out windows) and scores every rule of
:func:`pose_std` over a grid of its parameters: the coverage of the nominal 90 % region of the
position after 16 steps on each held-out vehicle, how many of them fall in the 80-95 % band, and
the mean NLL. Only the training fleet is used. Rules (``res`` the folds' pooled RMS error on the
trajectories they did not see, ``inn`` the model's own RMS error on its fitted windows, ``ref`` the
members' mean disagreement on the fitted windows, ``s`` their disagreement on the window):

- ``widened``: ``k * res * max(1, s / ref) ** p`` (today's rule is ``p = 1``);
- ``blend``: the same with ``res`` replaced by ``sqrt(a * inn**2 + (1 - a) * res**2)`` (the 0.632
  bootstrap's correction of an out-of-sample error for a fit on fewer data is ``a = 0.368``);
- ``additive``: ``sqrt((k * res)**2 + (c * s)**2)``.

Usage::

    python -m benchmarks.spread_rules DUMP [--out OUT.md] [--pattern '*-scratch.npz']
    python -m benchmarks.spread_rules DUMP --pattern 's*/train?.npz'   # DUMP/s0, s1, ...: one dump per seed
"""

from __future__ import annotations

import argparse
import itertools
from pathlib import Path

import numpy as np

from kinofleet.models.spread import TINY, error_rms, position_calibration

BAND = (0.80, 0.95)


def load(path: Path) -> dict:
    d = dict(np.load(path))
    folds = sorted(k for k in d if k.startswith("fold") and k.endswith("_member"))
    d["res"] = error_rms(np.concatenate([d[k] - d[k.replace("_member", "_true")] for k in folds]))
    d["inn"] = error_rms(d["inner_model"] - d["inner_true"])
    d["ref"] = d["fitted_members"].std(axis=0).mean(axis=0)
    d["s"] = d["test_members"].std(axis=0)  # (W, H, 3)
    return d


def pose_std(d: dict, rule: str, k: float, p: float = 1.0, a: float = 0.0, c: float = 0.0) -> np.ndarray:
    """(W, H, 3) predictive std on the test windows under ``rule``."""
    res = d["res"]
    if rule == "blend":
        res = np.sqrt(a * d["inn"] ** 2 + (1 - a) * res**2)
    if rule == "additive":
        return np.sqrt((k * res) ** 2 + (c * d["s"]) ** 2)
    return k * res * np.maximum(1.0, d["s"] / np.maximum(d["ref"], TINY)) ** p


def calibration(d: dict, std: np.ndarray) -> tuple[float, float]:
    """Coverage of the 90 % ellipse and mean NLL of the position after the last step."""
    cal = position_calibration((d["test_true"] - d["test_model"])[:, -1, :2], std[:, -1, :2])
    return cal["coverage_90"], cal["nll"]


def grid() -> list[tuple[str, dict]]:
    ks = (0.5, 0.6, 0.7, 0.8, 0.85, 0.9, 0.95, 1.0, 1.1, 1.2, 1.4, 1.6, 1.8, 2.0, 2.5)
    out = [("widened", {"k": k, "p": p}) for k, p in itertools.product(ks, (0.25, 0.5, 0.75, 1.0))]
    out += [("blend", {"k": k, "a": a}) for k, a in itertools.product(ks, (0.2, 0.368, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0))]
    out += [("additive", {"k": k, "c": c}) for k, c in itertools.product(ks, (0.5, 1.0, 2.0, 3.0))]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dump", help="folder of NAME.npz written by benchmarks.lovo_spread --dump")
    ap.add_argument("--out", help="write the table here (markdown)")
    ap.add_argument("--top", type=int, default=15)
    ap.add_argument("--pattern", default="train?.npz", help="which dumps (e.g. '*-scratch.npz': that candidate's)")
    a = ap.parse_args()
    root = Path(a.dump)  # a pattern may reach into sub-folders, one per seed ('s*/train?.npz'): named s0/train1 ...
    vehicles = {str(p.relative_to(root).with_suffix("")): load(p) for p in sorted(root.glob(a.pattern))}
    rows = []
    for rule, params in grid():
        cal = [calibration(d, pose_std(d, rule, **params)) for d in vehicles.values()]
        cov = [c for c, _ in cal]
        in_band = sum(BAND[0] <= c <= BAND[1] for c in cov)
        rows.append((in_band, -float(np.mean([n for _, n in cal])), rule, params, cov))
    rows.sort(key=lambda r: (r[0], r[1]), reverse=True)
    names = list(vehicles)
    lines = ["| rule | parameters | in 80-95 % | mean NLL | " + " | ".join(names) + " |",
             "| --- | --- | --- | --- |" + " --- |" * len(names)]  # fmt: skip
    for in_band, neg_nll, rule, params, cov in rows[: a.top]:
        ps = ", ".join(f"{k}={v:g}" for k, v in params.items())
        lines.append(f"| {rule} | {ps} | {in_band}/{len(names)} | {-neg_nll:.2f} | "
                     + " | ".join(f"{100 * c:.0f} %" for c in cov) + " |")  # fmt: skip
    text = "\n".join(lines) + "\n"
    if a.out:
        Path(a.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
