"""The reproduce report's trust sections (issue 22): each model's recorded error estimate against its
measured test error ("Estimated vs measured"), and its predictive spread's calibration on the test
trajectories ("Predictive spread"); rows for ``results.json``, lines for ``results.md``.
"""

from __future__ import annotations


def estimate_rows(cells: dict) -> list[dict]:
    """Estimated vs measured: one row per cell whose model recorded a held-out error estimate
    (kinofleet's method, :mod:`kinofleet.fleet.estimate`), with its measured test score."""
    rows = []
    for cid, c in sorted(cells.items()):
        est = (c.get("info") or {}).get("estimate")
        score = c.get("score")
        if not est or not score:
            continue
        cov = est.get("coverage")
        chosen = ((c.get("info") or {}).get("choice") or {}).get("chosen")  # out of distribution: the model written
        rows.append({
            "cell": cid, "vehicle": c["vehicle"], "method": cid.split("@")[0], "seed": c.get("seed"),
            "estimated_mse": est["rollout_mse"], "measured_mse": score["rollout_mse"],
            "ratio": score["rollout_mse"] / est["rollout_mse"] if est["rollout_mse"] > 0 else None,
            "estimated_pos_err_m": est["position_error_m"], "measured_pos_err_m": score["horizon_position_error_m"],
            "lowest_coverage": None if not cov else min(cov.items(), key=lambda kv: kv[1]),
            "chosen": chosen,
        })  # fmt: skip
    return rows


def render_estimates(rows: list[dict]) -> list[str]:
    """The report's "Estimated vs measured" section (empty without estimates)."""
    if not rows:
        return []
    lines = [
        "## Estimated vs measured",
        "",
        "The error estimate each model recorded when it was made (leave one of its few trajectories out, "
        "windows from transition 100), against its measured error on the held-out test trajectories. "
        "measured / estimated within [0.5, 2] is the target; the lowest coverage of the fleet's driving "
        "envelope by the few trajectories says where the estimate cannot see.",
        "",
        "| vehicle | model | seed | estimated MSE | measured MSE | measured / estimated | estimated pos. err. (m) "
        "| measured pos. err. (m) | lowest coverage |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        cov = (
            "-" if r["lowest_coverage"] is None else f"{r['lowest_coverage'][0]} {100 * r['lowest_coverage'][1]:.0f} %"
        )
        ratio = "-" if r["ratio"] is None else f"{r['ratio']:.2f}"
        model = (
            r["method"] if r.get("chosen") in (None, "fleet") else f"{r['method']} ({r['chosen']}, out of distribution)"
        )
        lines.append(
            f"| {r['vehicle']} | {model} | {r['seed']} | {r['estimated_mse']:.4f} | {r['measured_mse']:.4f} | "
            f"{ratio} | {r['estimated_pos_err_m']:.3f} | {r['measured_pos_err_m']:.3f} | {cov} |"
        )
    return [*lines, ""]


def spread_rows(cells: dict) -> list[dict]:
    """The predictive spread's calibration on the test trajectories: one row per cell whose model has
    one (kinofleet's method, :mod:`kinofleet.models.spread`)."""
    rows = []
    for cid, c in sorted(cells.items()):
        sp = (c.get("score") or {}).get("spread")
        if sp:
            rows.append({"cell": cid, "vehicle": c["vehicle"], "method": cid.split("@")[0], "seed": c.get("seed"),
                         "coverage_90": sp["coverage_90"], "nll": sp["nll"], "radius_90_m": sp["radius_90_m"],
                         "rule": sp["rule"], "members": sp["members"], "windows": sp["windows"]})  # fmt: skip
    return rows


def render_spread(rows: list[dict]) -> list[str]:
    """The report's "Predictive spread" section (empty without a spread)."""
    if not rows:
        return []
    lines = [
        "## Predictive spread",
        "",
        "Each model's predictive spread (its leave-one-trajectory-out fold models, calibrated jackknife) on "
        "the held-out test trajectories: the share of windows whose true position after 16 steps lies in "
        "the nominal 90 % region (target 80-95 %), the mean negative log-likelihood of that position "
        "(nats) and the region's mean radii.",
        "",
        "| vehicle | model | seed | coverage of the 90 % region | NLL | mean radii (m) | rule |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        rx, ry = r["radius_90_m"]
        lines.append(
            f"| {r['vehicle']} | {r['method']} | {r['seed']} | {100 * r['coverage_90']:.0f} % | {r['nll']:.2f} | "
            f"{rx:.2f} x {ry:.2f} | {r['rule']}, {r['members']} members |"
        )
    return [*lines, ""]
