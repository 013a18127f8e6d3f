"""The paper's tables as Markdown, from stored results (``{key: {"value", "n", "ci95"}}``).

One place defines which keys make up which table, used by ``redlight evaluate`` and ``redlight report``.
"""

from __future__ import annotations

import math

from redlight.metrics.functional.displacement import BUCKETS

DISPLACEMENT_ROWS = [("TL", "tl"), ("non-TL", "nontl")]
RULE_ROWS = [("red-light overshoot rate", "rule/red_overshoot"),
             ("green-light false-stop rate", "rule/green_false_stop"),
             ("stop-line velocity error (m/s)", "rule/stopline_vel_err"),
             ("decision frames: red-light overshoot", "rule/decision/red_overshoot"),
             ("  of them at amber (stop when comfortable)", "rule/decision/amber/red_overshoot"),
             ("  of them at red (always stop)", "rule/decision/red/red_overshoot"),
             ("at rest: green launch missed", "rule/decision/green_false_stop"),
             ("red-wait creep (5 s travel > 0.5 m)", "rule/red_wait_creep")]
AUX_ROWS = [("TL presence acc", "aux/tl_presence_acc"), ("TL colour acc", "aux/tl_color_acc"),
            ("SL presence acc", "aux/sl_presence_acc"), ("SL rho MAE (m)", "aux/sl_rho_mae"),
            ("SL orientation MAE (deg)", "aux/sl_orient_mae_deg")]
WEIGHTER_STUDY_COLUMNS = [("green false stop", "rule/green_false_stop"), ("red overshoot", "rule/red_overshoot"),
                          ("stop-line vel err (m/s)", "rule/stopline_vel_err"),
                          ("TL high-curv ADE@5s", "bucket/tl/high_curvature/ade@5s"),
                          ("non-TL high-curv ADE@5s", "bucket/nontl/high_curvature/ade@5s"),
                          ("TL future-high-curv ADE@5s", "bucket/tl/future_high_curvature/ade@5s"),
                          ("non-TL future-high-curv ADE@5s", "bucket/nontl/future_high_curvature/ade@5s")]
"""The weighter study's columns: what the rule and lateral weighters target."""
PROBE_COLUMNS = [("probe travel Δ@5s (m)", "probe/travel_delta@5s"), ("probe decision flips", "probe/decision_flip")]
"""Counterfactual-probe columns, shown when some run has them."""
COMFORT_ROWS = [(f"{sl} {who} {what}", f"comfort/{sl}/{who}_{what}") for sl in ("tl", "nontl")
                for what in ("jerk_rms", "max_decel") for who in ("pred", "gt")]


def fmt(entry: dict | None, digits: int = 3, ci: bool = True) -> str:
    """``value [low, high] (n)``; ``n/a (n=0)`` for a metric with no eligible frame."""
    if entry is None:
        return "-"
    value = entry.get("value")
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return f"n/a (n={entry.get('n', 0)})"
    text = f"{value:.{digits}f}"
    low, high = (entry.get("ci95") or [None, None])[:2]
    if ci and low is not None and high is not None and not (math.isnan(low) or math.isnan(high)):
        text += f" [{low:.{digits}f}, {high:.{digits}f}]"
    return text + f" (n={entry.get('n', 0)})"


def _table(title: str, header: list[str], rows: list[list[str]]) -> str:
    lines = [f"### {title}", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def run_tables(results: dict, prefix: str) -> str:
    """All tables for one run's results with keys under ``prefix`` (e.g. ``test/``)."""
    g = lambda key: results.get(prefix + key)  # noqa: E731
    out = [_table("TL / non-TL ADE and FDE @3s (m)", ["slice", "ADE@3s", "FDE@3s"],
                  [[label, fmt(g(f"{s}/ade@3s")), fmt(g(f"{s}/fde@3s"))] for label, s in DISPLACEMENT_ROWS])]
    out.append(_table("Rule compliance (TL slice)", ["metric", "value"], [[lbl, fmt(g(k))] for lbl, k in RULE_ROWS]))
    out.append(_table("Aux agreement", ["metric", "value"], [[lbl, fmt(g(k))] for lbl, k in AUX_ROWS]))
    bucket_rows = [[b, fmt(g(f"bucket/tl/{b}/ade@5s")), fmt(g(f"bucket/nontl/{b}/ade@5s"))]
                   for b in (*BUCKETS, "overall")]
    out.append(_table("Scenario-bucketed ADE@5s (m)", ["bucket", "TL", "non-TL"], bucket_rows))
    out.append(_table("Comfort", ["metric", "value"], [[lbl, fmt(g(k))] for lbl, k in COMFORT_ROWS]))
    return "\n".join(out)


def comparison_table(title: str, runs: dict[str, dict], prefix: str, rows: list[tuple[str, str]],
                     baseline: str | dict[str, str] | None = None, digits: int = 3) -> str:
    """One row per metric, one column per run; with ``baseline``, each cell also shows Δ vs it.

    ``baseline`` is one run's name (every Δ against it) or a map run -> its reference run (e.g. the Baseline
    of the same seed); a run without a reference, or that is its own, shows no Δ.
    """
    names = list(runs)
    reference = baseline if isinstance(baseline, dict) else {n: baseline for n in names} if baseline else {}
    body = []
    for label, key in rows:
        cells = [label]
        for name in names:
            entry = runs[name].get(prefix + key)
            cell = fmt(entry, digits)
            ref = reference.get(name)
            base = runs.get(ref, {}).get(prefix + key) if ref else None
            if base and entry and name != ref and _finite(entry) and _finite(base):
                cell += f" Δ {entry['value'] - base['value']:+.{digits}f}"
            cells.append(cell)
        body.append(cells)
    return _table(title, ["metric", *names], body)


def per_run_table(title: str, runs: dict[str, dict], prefix: str, columns: list[tuple[str, str]],
                  labels: dict[str, str] | None = None, digits: int = 3) -> str:
    """One row per run, one column per metric (``value [CI] (n)``); ``labels`` adds a description column."""
    header = ["run", *(["condition"] if labels else []), *[c for c, _ in columns]]
    rows = [[name, *([labels.get(name, "")] if labels else []), *[fmt(results.get(prefix + key), digits)
                                                                   for _, key in columns]]
            for name, results in runs.items()]
    return _table(title, header, rows)


def _finite(entry: dict) -> bool:
    v = entry.get("value")
    return v is not None and not (isinstance(v, float) and math.isnan(v))
