"""The report's closed-loop part: a table per run (value [95% CI] (n)), closed-loop next to open-loop, the
violations-vs-progress figure per condition, and one scenario's strip (the driven path in BEV, the light's
colour over time with the ego's speed, and camera frames the policy saw).

Each mode opens with paired verdicts: every scenario is driven by every condition and seed (the first N test
sequences), so a condition's difference from its reference is taken within one seed on the same scenarios and
compared over seeds exactly as the open-loop verdicts are, with the scenario in place of the test sequence
(``stats.py``): a scenario row's (numerator, denominator) per metric is its per-sequence sum.

Reads ``<run>/closed_loop/closed_loop.json`` and ``closed_loop_traces.npz`` (``redlight closed-loop``).
"""

from __future__ import annotations

import json
import math
import re
import statistics
from pathlib import Path

import numpy as np

from redlight.closed_loop.metrics import METRIC_NAMES, METRICS, row_metrics, summarize_drives
from redlight.closed_loop.modes import MODE_FOLDERS, SCORING_VERSION
from redlight.metrics.bootstrap import BootstrapConfig
from redlight.report import figures
from redlight.report.paired import _by_condition, comparisons, verdict_tables
from redlight.report.stats import SequenceSums, StatsConfig

ROWS = [("driving score (CARLA-style)", "driving_score"), ("route completion", "route_completion"),
        ("red-light violations / red approach", "red_violation_rate"),
        ("red-light violations / 100 km", "red_violations_per_100km"),
        ("  of them creeps: crossed on red after resting before the line / red wait", "red_creep_violations"),
        ("red waits that ended in a launch on green (not a creep or stall)", "red_wait_launch_share"),
        ("amber crossings / scenario", "amber_crossings"),
        ("stopping-distance error at red (m)", "stop_distance_error_m"),
        ("green-launch delay (s)", "green_launch_delay_s"), ("  expert's green-launch delay (s)",
                                                             "expert_green_launch_delay_s"),
        ("green launches that never came", "green_launch_stalled"),
        ("false stops at green / green approach", "false_stop_rate_at_green"),
        ("stops without a reason / scenario", "false_stops"), ("collisions / scenario", "collision_rate"),
        ("min time-to-collision (s)", "min_ttc_s"), ("progress / expert's", "progress_ratio"),
        ("lane deviation mean (m)", "lane_deviation_m"), ("lane deviation max (m)", "lane_deviation_max_m"),
        ("jerk RMS (m/s³)", "jerk_rms"), ("max deceleration (m/s²)", "max_decel"),
        ("max lateral acceleration (m/s²)", "max_lateral_accel"),
        ("ended early (off road or invalid plan)", "failure_rate"),
        ("drives that left the road / km driven", "off_road_per_km")]
SEED_ROWS = [("driving score", "driving_score"), ("red violations / red approach", "red_violation_rate"),
             ("creeps / red wait", "red_creep_violations"), ("red waits ending in a launch", "red_wait_launch_share"),
             ("false stops at green", "false_stop_rate_at_green"), ("collisions / scenario", "collision_rate"),
             ("progress / expert's", "progress_ratio"), ("ended early", "failure_rate"),
             ("left the road / km", "off_road_per_km")]
PAIRED_ROWS = [("driving score", "driving_score"), ("drives that left the road / km driven", "off_road_per_km"),
               ("scenarios ended early (off road or invalid plan)", "failure_rate"),
               ("red-light violations / red approach", "red_violation_rate"),
               ("creeps / red wait", "red_creep_violations"),
               ("red waits that ended in a launch on green", "red_wait_launch_share"),
               ("progress / expert's", "progress_ratio")]
"""The closed-loop metrics the paired verdicts resolve: the score, leaving the road per km beside the share of
scenarios (which a stalled policy wins), the red-light decisions, and progress (what a stall costs)."""
OPEN_LOOP_ROWS = [("open loop: red-light overshoot", "test/rule/red_overshoot"),
                  ("open loop: green false stop", "test/rule/green_false_stop")]
assert {k for _, k in ROWS} == {k for k, _ in METRICS}, "every closed-loop metric has a report row"


def fmt(entry: dict | None) -> str:
    if not entry or entry.get("value") is None or not math.isfinite(entry["value"]):
        return "n/a"
    low, high = entry.get("low"), entry.get("high")
    ci = f" [{low:.3f}, {high:.3f}]" if low is not None and high is not None and math.isfinite(low) else ""
    return f"{entry['value']:.3f}{ci} ({entry.get('n', '?')})"


def closed_loop_table(summaries: dict[str, dict], open_loop: dict[str, dict] | None = None) -> str:
    """Markdown: one column per run, one row per metric; ``open_loop`` (run -> metrics.json) adds the
    open-loop rule rows underneath for comparison."""
    names = list(summaries)
    lines = ["| metric | " + " | ".join(names) + " |", "|" + "---|" * (len(names) + 1)]
    for label, key in ROWS:
        lines.append(f"| {label} | " + " | ".join(fmt(summaries[n].get(key)) for n in names) + " |")
    ended = {n: summaries[n].get("ended", {}) for n in names}
    lines.append("| scenarios: how they ended | "
                 + " | ".join(", ".join(f"{k} {v}" for k, v in ended[n].items()) or "n/a" for n in names) + " |")
    if open_loop:
        for label, key in OPEN_LOOP_ROWS:
            cells = []
            for n in names:
                e = (open_loop.get(n) or {}).get(key)
                cells.append("n/a" if not e else (f"{e['value']:.3f}" if e.get("value") is not None else "n/a"))
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


MODES = ((MODE_FOLDERS["policy"], "full closed loop: the tracker follows the policy's path and speed"),
         (MODE_FOLDERS["lane"], "lane-following: the tracker keeps the lane, the policy sets only the speed"))
"""The closed-loop output folders of a run and what each measures."""


def load(run_folder: Path, folder: str = "closed_loop") -> dict | None:
    path = run_folder / folder / "closed_loop.json"
    return json.loads(path.read_text()) if path.is_file() else None


def summary_of(result: dict) -> dict:
    """The stored summary, with the metrics it predates (``DERIVED_FROM_EVENTS``) aggregated from its scenario
    rows under the run's own bootstrap settings."""
    summary = dict(result["summary"])
    absent = [k for k in METRIC_NAMES if k not in summary]
    if absent and result.get("scenarios"):
        bootstrap = BootstrapConfig(**result.get("config", {}).get("bootstrap", {}))
        rows = [row_metrics(r) for r in result["scenarios"]]
        known = [k for k in absent if all(k in r for r in rows)]
        if known:  # aggregate only what every row has; the rest stays absent (n/a)
            rows = [{k: r[k] for k in known} for r in rows]
            summary.update(_summarize_some(rows, known, bootstrap))
    return summary


def _summarize_some(rows: list[dict], keys: list[str], bootstrap: BootstrapConfig) -> dict:
    """``summarize_drives`` over the metrics ``keys`` only (rows stored before the others existed)."""
    full = [{name: r.get(name, (0.0, 0.0)) for name in METRIC_NAMES} for r in rows]
    return {k: v for k, v in summarize_drives(full, bootstrap).items() if k in keys}


def scenario_sums(result: dict) -> SequenceSums | None:
    """A run's closed loop as per-scenario sums (``stats.SequenceSums``: the scenario id is the group, each
    metric's numerator the sum and its denominator the count), over the metrics every row has; None without
    scenario rows."""
    rows = result.get("scenarios") or []
    if not rows:
        return None
    entries = [row_metrics(r) for r in rows]
    keys = [k for k in METRIC_NAMES if all(k in e for e in entries)]
    higher = dict(METRICS)
    return SequenceSums(np.array([str(r["scenario_id"]) for r in rows]), keys,
                        np.array([[e[k][0] for k in keys] for e in entries], dtype=np.float64),
                        np.array([[e[k][1] for k in keys] for e in entries], dtype=np.float64),
                        [higher[k] for k in keys])


def paired_closed_loop(runs, results: dict[str, dict], cfg: StatsConfig = StatsConfig()) -> list[str]:  # noqa: B008
    """The paired verdicts of one closed-loop mode over the runs that drove in it (``results``: run name ->
    its ``closed_loop.json``): the pairs of the open-loop verdicts (``paired.comparisons``), on
    ``PAIRED_ROWS``. Empty when no pair drove."""
    driven = [r for r in runs if results.get(r.name) is not None]
    pairs = comparisons(driven)
    if not pairs:
        return []
    groups = _by_condition(driven)
    sums = {name: {seed: scenario_sums(results[r.name]) for seed, r in g.items()} for name, g in groups.items()}
    every = [s for g in sums.values() for s in g.values() if s is not None]
    # A metric no drive of this mode has an event of (leaving the road, where the tracker keeps the lane) has
    # nothing to pair: its rows would be zeros.
    keys = [(label, key) for label, key in PAIRED_ROWS
            if any((c := s.column(key)) is not None and np.any(c[0] != 0) for s in every)]
    tables, _ = verdict_tables(pairs, groups, sums, keys, "", cfg, level="####")
    if not tables:
        return []
    return ["### Paired verdicts", "",
            "Each Δ is condition - reference within one seed on the same scenarios; the 95% CI is Student's t over "
            "the per-seed differences, as in the open-loop verdicts; k/n counts the seeds on which the condition "
            "is better (a description); fewer than three seeds give no verdict.", "", *tables]


def _condition(name: str) -> str:
    return re.sub(r"-seed\d+", "", name)


def _spread(entry: dict) -> list[list[float]]:
    """Error-bar lengths below and above a value from its CI (zero where the CI is missing)."""
    value = entry["value"]
    low = entry.get("low") if entry.get("low") is not None else value
    high = entry.get("high") if entry.get("high") is not None else value
    return [[max(0.0, value - low)], [max(0.0, high - value)]]


def violations_progress_figure(summaries: dict[str, dict], path: Path) -> Path:
    """Red-light violations per red approach against progress (fraction of the expert's), one point per run
    with both 95% CIs, coloured by condition."""
    fig, ax = figures.plt.subplots(figsize=(6.0, 4.4))
    colors = {}
    for name, summary in summaries.items():
        cond = _condition(name)
        color = colors.setdefault(cond, f"C{len(colors)}")
        x, y = summary.get("progress_ratio") or {}, summary.get("red_violation_rate") or {}
        if x.get("value") is None or y.get("value") is None:
            continue
        ax.errorbar([x["value"]], [y["value"]], xerr=_spread(x), yerr=_spread(y), fmt="o", color=color, capsize=3,
                    label=cond if cond not in ax.get_legend_handles_labels()[1] else None)
    ax.set_xlabel("progress / expert's progress (closed loop)")
    ax.set_ylabel("red-light violations per red approach")
    ax.set_title("Closed loop: red-light violations vs progress (95% CIs)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return figures.save(fig, path)


def strip_figure(traces_path: Path, run_name: str, path: Path) -> Path | None:
    """One scenario's strip from a run's traces: the first scenario whose camera frames were kept."""
    with np.load(traces_path, allow_pickle=False) as data:
        keys = data.files
        framed = sorted({k.split("/")[0] for k in keys if "/frame_" in k})
        if not framed:
            return None
        sid = framed[0]
        tr = {k.split("/", 1)[1]: data[k] for k in keys if k.startswith(sid + "/")}
    from redlight.closed_loop.scenario import world_config_from_manifest
    from redlight.data.synthetic.world import PHASE_AMBER, PHASE_GREEN, PHASE_RED, WorldConfig, simulate_sequence

    _, seed, index = sid.split("-")  # sequence ids are synth-<seed>-<index>
    world = json.loads((traces_path.parent / "closed_loop.json").read_text()).get("world")
    seq = simulate_sequence(int(seed), int(index), world_config_from_manifest(world) if world else WorldConfig())
    steps = tr["step"]
    frame_steps = sorted(int(k.removeprefix("frame_")) for k in tr if k.startswith("frame_")
                         and int(k.removeprefix("frame_")) >= int(steps[0]))
    shown = [frame_steps[i] for i in np.linspace(0, len(frame_steps) - 1, min(4, len(frame_steps))).astype(int)]
    fig = figures.plt.figure(figsize=(14, 6.4))
    grid = fig.add_gridspec(2, 4, height_ratios=[1.2, 1.0])
    bev = fig.add_subplot(grid[0, :2])
    xy = tr["xy"]
    log_xy = seq.road.at(seq.ego_s[steps])[0]
    bev.plot(log_xy[:, 0], log_xy[:, 1], "k--", lw=1, label="expert (log)")
    bev.plot(xy[:, 0], xy[:, 1], "-", color="tab:blue", lw=2, label="driven")
    for inter in seq.intersections:
        if seq.ego_s[steps[0]] - 5 < inter.s_line < float(np.nanmax(tr['s'])) + 40:
            p = seq.road.at(inter.s_line)[0]
            bev.plot(p[0], p[1], "s", color="0.3", ms=8)
    bev.set_aspect("equal", adjustable="datalim")
    bev.set_title(f"{run_name}: {sid}, driven path (BEV, m)")
    bev.legend(fontsize=8)
    ax = fig.add_subplot(grid[0, 2:])
    t = steps * 0.1
    ax.plot(t, tr["v"], color="tab:blue", label="driven speed")
    ax.plot(t, seq.ego_v[steps], "k--", lw=1, label="expert speed")
    ahead = [i for i in seq.intersections if not i.dark and seq.ego_s[steps[0]] - 5 < i.s_line]
    if ahead:
        inter = ahead[0]
        colors = {PHASE_GREEN: "tab:green", PHASE_AMBER: "orange", PHASE_RED: "tab:red"}
        phases = [inter.phase(k * 0.1) for k in steps]
        top = max(float(np.nanmax(tr["v"])), float(np.max(seq.ego_v[steps])), 1.0) * 1.1
        for k in range(len(steps) - 1):
            ax.axvspan(t[k], t[k + 1], ymin=0.95, ymax=1.0, color=colors.get(phases[k], "0.6"), lw=0)
        ax.set_ylim(0, top)
        dist = inter.s_line - tr["s"]
        ax2 = ax.twinx()
        ax2.plot(t, dist, color="0.5", lw=1, label="distance to the line (m)")
        ax2.set_ylabel("distance to the next stop line (m)")
    if "p_red" in tr and np.isfinite(tr["p_red"]).any():
        scale = ax.get_ylim()[1]
        ax.plot(tr["replan_step"] * 0.1, tr["p_red"] * scale, ".", color="tab:red",
                label=f"aux P(red) (x {scale:.1f})")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("speed (m/s)")
    ax.set_title("light of the next intersection (top band), speed")
    ax.legend(fontsize=8, loc="lower left")
    with np.load(traces_path, allow_pickle=False) as data:
        for col, step in enumerate(shown):
            axf = fig.add_subplot(grid[1, col])
            axf.imshow(data[f"{sid}/frame_{step:03d}"].transpose(1, 2, 0))
            axf.set_title(f"camera at t = {step * 0.1:.1f} s", fontsize=9)
            axf.axis("off")
    return figures.save(fig, path)


def closed_loop_section(runs, out: Path) -> list[str]:
    """The report's closed-loop section for the runs (``RunRecord``s) that have closed-loop results, one
    part per mode (``MODES``)."""
    md: list[str] = []
    for folder, meaning in MODES:
        results = {r.name: load(r.folder, folder) for r in runs}
        results = {k: v for k, v in results.items() if v}
        if not results:
            continue
        notes, results = scoring_notes(results)
        summaries = {k: summary_of(v) for k, v in results.items()}
        first = next(iter(results.values()))
        md += [f"## Closed loop ({meaning})", "",
               f"Each run drove {first['summary'].get('scenarios', {}).get('value', '?')} test scenarios (world "
               "sequences) from their logged start, replanning every "
               f"{first.get('config', {}).get('replan_s', 0.5)} s; values are `value [95% CI] (n)` with a "
               "scenario-level bootstrap. The open-loop rule rates of the same checkpoints are underneath.", ""]
        md += notes
        md += paired_closed_loop(runs, results)
        md += ["### Per run", "", closed_loop_table(summaries, {r.name: r.metrics for r in runs}), ""]
        md += _across_seeds(summaries)
        figure = f"{folder}_violations.png"
        violations_progress_figure(summaries, out / figure)
        md += [f"![{folder}: violations vs progress]({figure})", ""]
        for r in runs:
            traces = r.folder / folder / "closed_loop_traces.npz"
            if r.name in results and traces.is_file() and r.is_full:
                name = f"{folder}_strip_{r.name}.png"
                if strip_figure(traces, r.name, out / name):
                    md += [f"### One scenario: {r.name}", "", f"![closed-loop strip]({name})", ""]
                break
    return md


def scoring_notes(results: dict[str, dict]) -> tuple[list[str], dict[str, dict]]:
    """How the runs' red lights were scored, as report lines, and the results to compare.

    The lines name the scenarios whose red no drive could stop for (not scored), and any run scored under an
    older definition (``SCORING_VERSION``): its red metrics are not comparable with the others', so where
    runs of both kinds are present the older ones are left out of the section; where all are older they stay,
    comparable among themselves."""
    current = {k: v for k, v in results.items() if v.get("scoring", 1) == SCORING_VERSION}
    stale = sorted(set(results) - set(current))
    md = []
    if current:
        excused = sorted({r["scenario_id"] for v in current.values() for r in v.get("scenarios", [])
                          if r.get("red_too_late_at_start")})
        md += [f"Scenarios that start inside a red light no drive can stop for (the log's expert runs it too), "
               f"not scored: {', '.join(excused) if excused else 'none'}.", ""]
    if stale:
        kept = "left out here" if current else "kept, comparable only among themselves"
        md += [f"**Scored under an older definition** (before scoring version {SCORING_VERSION}, which stopped "
               f"counting those reds against every run), {kept}: {', '.join(stale)}. Rerunning the sweep drives "
               "them again.", ""]
    return md, current or results


def _across_seeds(summaries: dict[str, dict]) -> list[str]:
    groups: dict[str, list[dict]] = {}
    for name, s in summaries.items():
        groups.setdefault(_condition(name), []).append(s)
    if not any(len(g) > 1 for g in groups.values()):
        return []
    md = ["Across seeds (mean ± std; k seeds):", "",
          "| metric | " + " | ".join(f"{c} (k={len(g)})" for c, g in groups.items()) + " |",
          "|" + "---|" * (len(groups) + 1)]
    for label, key in SEED_ROWS:
        cells = []
        for g in groups.values():
            vals = [s[key]["value"] for s in g if s.get(key) and s[key].get("value") is not None
                    and math.isfinite(s[key]["value"])]
            cells.append("n/a" if not vals else f"{vals[0]:.3f}" if len(vals) == 1
                         else f"{statistics.mean(vals):.3f} ± {statistics.stdev(vals):.3f}")
        md.append(f"| {label} | " + " | ".join(cells) + " |")
    return md + [""]
