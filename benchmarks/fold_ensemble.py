"""Would averaging a model with its estimate's fold models make it more accurate? (issue 23, item 1)

Reads the leave-one-vehicle-out dumps of ``python -m benchmarks.lovo_spread ... --dump D/sS
--candidates`` (each training vehicle played as new: the written model's and its fold models'
poses on the held-out test windows, and the truth) and prints, per model kind, the mean position
error after the horizon of the model alone, of the mean of the model and its folds, and of the
folds' mean, with how many held-out trials the average improves. Only the training fleet is used.

Usage::

    python -m benchmarks.fold_ensemble D            # D/s0, D/s1, ...: one dump folder per seed
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

KINDS = (("fine-tuned from the fleet", "s*/train?.npz"), ("plain MLP from scratch", "s*/*-scratch.npz"),
         ("bicycle fit", "s*/*-bicycle.npz"))  # fmt: skip


def position_error(poses: np.ndarray, truth: np.ndarray) -> float:
    """Mean distance (m) between predicted and true positions after the last step; (W, H, 3) poses."""
    return float(np.linalg.norm(poses[:, -1, :2] - truth[:, -1, :2], axis=-1).mean())


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dump", type=Path, help="the folder of per-seed dump folders (s0, s1, ...)")
    a = ap.parse_args(argv)
    print(
        "| model kind | trials | model alone (m) | mean of model and folds (m) | folds' mean (m) | average better on |"
    )
    print("| --- | --- | --- | --- | --- | --- |")
    for kind, pattern in KINDS:
        rows = []
        for f in sorted(a.dump.glob(pattern)):
            d = np.load(f)
            model, members, truth = d["test_model"], d["test_members"], d["test_true"]  # (W, H, 3), (K, W, H, 3)
            both = (model + members.sum(axis=0)) / (1 + len(members))
            rows.append((position_error(model, truth), position_error(both, truth),
                         position_error(members.mean(axis=0), truth)))  # fmt: skip
        if not rows:
            continue
        r = np.array(rows)
        print(f"| {kind} | {len(r)} | {r[:, 0].mean():.3f} | {r[:, 1].mean():.3f} | {r[:, 2].mean():.3f} | "
              f"{int((r[:, 1] < r[:, 0]).sum())} of {len(r)} |")  # fmt: skip


if __name__ == "__main__":
    main()
