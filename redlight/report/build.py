"""``redlight report runs/<sweep>``: ``report/report.md`` and one self-contained ``report/report.html``.

Everything comes from the run folders: ``metrics.json`` (test on the tested checkpoint, with CIs; ``tested.json``
names its step and weights; ``run.json`` the machine),
``config.yaml`` (the resolved LightningCLI config), ``qualitative.npz`` (overlay frames) and, when the runs
were driven in closed loop, ``closed_loop*/closed_loop.json`` and their traces.
"""

from __future__ import annotations

import base64
import html
import json
import math
import re
import statistics
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import yaml

from redlight.atomic import atomic_write_bytes
from redlight.errors import InputNotFoundError
from redlight.metrics.functional.config import MetricConfig
from redlight.metrics.functional.coverage import FRACTIONS, GROUPS
from redlight.metrics.functional.displacement import BUCKETS
from redlight.report import figures
from redlight.report.closed_loop import closed_loop_section
from redlight.report.cost import cost_section
from redlight.report.explain import explanations
from redlight.report.paired import PAIRED_FIGURE, paired_section, verdict_matrix
from redlight.report.tables import (
    AUX_ROWS,
    DISPLACEMENT_ROWS,
    PROBE_COLUMNS,
    RULE_ROWS,
    WEIGHTER_STUDY_COLUMNS,
    comparison_table,
    per_run_table,
)

PREFIX = "test/"
SCALING_KEYS = ["tl/ade@3s", "nontl/ade@3s", "rule/red_overshoot", "rule/stopline_vel_err"]


@dataclass
class RunRecord:
    name: str
    folder: Path
    metrics: dict
    config: dict
    status: str
    machine_label: str | None = None
    """Set when the report pools runs from several kinds of machine (``collect_runs``): the short label of this
    run's kind (``m1``, ``m2``, ...), so each (seed, machine) pair is its own draw."""

    @cached_property
    def run_status(self) -> dict:
        path = self.folder / "run.json"
        try:
            return json.loads(path.read_text()) if path.is_file() else {}
        except ValueError:
            return {}

    @cached_property
    def tested(self) -> dict | None:
        """What the test evaluated: ``{"step", "weights", "checkpoint"}`` (``tested.json``), or None for a run
        tested before it was recorded."""
        path = self.folder / "tested.json"
        try:
            return json.loads(path.read_text()) if path.is_file() else self.run_status.get("tested")
        except ValueError:
            return None

    @property
    def machine_kind(self) -> str:
        """The kind of machine the run trained on, what byte-for-byte reproduction needs to be equal: the CPU
        model, torch's CPU kernels' instruction set and the device (``run.json``); ``unknown`` without one."""
        m = self.run_status.get("machine") or {}
        if not m:
            return "unknown"
        return f"{m.get('cpu') or '?'} / {m.get('cpu_capability') or '?'} / {m.get('device') or '?'}"

    @property
    def draw(self):
        """The key a paired comparison pairs on: the seed, or ``<seed>@<machine label>`` when runs of several
        machine kinds are pooled (another CPU kind is another draw of the training noise)."""
        seed = self.seed if self.seed is not None else 0
        return seed if self.machine_label is None else f"{seed}@{self.machine_label}"

    def get(self, dotted: str, default=None):
        node = self.config
        for part in dotted.split("."):
            if not isinstance(node, dict) or part not in node:
                return default
            node = node[part]
        return node

    @property
    def weighters(self) -> list:
        return list(self.get("model.loss.reweighting.weighters", []) or [])

    @property
    def aux(self) -> tuple[bool, bool]:
        return bool(self.get("model.vla.aux.tl", False)), bool(self.get("model.vla.aux.sl", False))

    @property
    def is_oracle(self) -> bool:
        return bool(self.get("model.vla.oracle.enabled", False))

    @property
    def is_blind(self) -> bool:
        return self.get("model.vla.vision.enabled", True) is False

    @property
    def is_bound(self) -> bool:
        """The floor (blind) or the ceiling (oracle): drawn beside the conditions, never their Δ reference."""
        return self.is_oracle or self.is_blind

    @property
    def is_recovery(self) -> bool:
        """Trained with recovery frames (``WorldConfig.recovery``): compared with the plain Baseline."""
        return float(self.get("data.init_args.world.recovery.share", 0.0) or 0.0) > 0.0

    @cached_property
    def _dagger_marker(self) -> dict | None:
        """The folder's ``dagger.json`` (``redlight dagger --evaluate`` wrote it), read once; None without one."""
        path = self.folder / "dagger.json"
        return json.loads(path.read_text()) if path.is_file() else None

    @property
    def is_dagger(self) -> bool:
        """Fine-tuned with DAgger (``redlight dagger --evaluate`` wrote this folder): compared with its condition."""
        return self._dagger_marker is not None and not self.is_fine_tune_control

    @property
    def is_fine_tune_control(self) -> bool:
        """DAgger's control (``redlight dagger --fine_tune_only --evaluate``): the same fine-tune, no frames."""
        return self._dagger_marker is not None and bool(self._dagger_marker.get("fine_tune_only"))

    @property
    def is_variant(self) -> bool:
        """Recovery-trained, DAgger-fine-tuned or its control: compared with the same condition without, never a
        reference."""
        return self.is_recovery or self.is_dagger or self.is_fine_tune_control

    @property
    def is_baseline(self) -> bool:
        return not self.weighters and not any(self.aux) and not self.is_bound and not self.is_variant

    @property
    def is_full(self) -> bool:
        return bool(self.weighters) and all(self.aux)

    @property
    def train_fraction(self) -> float:
        return float(self.get("data.init_args.train_fraction", 1.0) or 1.0)

    @property
    def seed(self) -> int | None:
        value = self.get("seed_everything")
        if value is None:
            match = re.search(r"-seed(\d+)", self.name)
            value = match.group(1) if match else None
        return None if value is None else int(value)

    @property
    def w_max(self) -> float:
        return float(self.get("model.loss.reweighting.w_max", 15.0))


def collect_runs(sweep_dir: str | Path, pool: list[str | Path] = ()) -> list[RunRecord]:
    """The runs of ``sweep_dir`` and of the ``pool`` folders (the same sweep run on other machines). When they
    span several machine kinds, each run gets its kind's label (``machine_labels``) and pairs only within it."""
    runs = [r for folder in (sweep_dir, *pool) for r in _collect_folder(Path(folder))]
    labels = machine_labels(runs)
    if len(labels) > 1:
        for r in runs:
            r.machine_label = labels[r.machine_kind]
    return runs


def machine_labels(runs: list[RunRecord]) -> dict[str, str]:
    """Machine kind -> ``m1``, ``m2``, ... in order of first appearance."""
    labels: dict[str, str] = {}
    for r in runs:
        labels.setdefault(r.machine_kind, f"m{len(labels) + 1}")
    return labels


def _collect_folder(sweep_dir: Path) -> list[RunRecord]:
    if not sweep_dir.is_dir():
        raise InputNotFoundError(f"{sweep_dir}: no such sweep folder")
    runs = []
    for folder in sorted(p for p in sweep_dir.iterdir() if p.is_dir()):
        status_file, metrics_file = folder / "run.json", folder / "metrics.json"
        if not metrics_file.is_file() and not status_file.is_file():
            continue
        status = json.loads(status_file.read_text()).get("status", "?") if status_file.is_file() else "?"
        metrics = json.loads(metrics_file.read_text()) if metrics_file.is_file() else {}
        config = yaml.safe_load((folder / "config.yaml").read_text()) if (folder / "config.yaml").is_file() else {}
        runs.append(RunRecord(folder.name, folder, metrics, config or {}, status))
    if not runs:
        raise InputNotFoundError(f"{sweep_dir}: no runs (folders with run.json or metrics.json)")
    return runs


def _order(runs: list[RunRecord]) -> list[RunRecord]:
    rank = {"blind": 0, "baseline": 1, "br": 2, "aux": 3, "full": 4, "oracle": 5}
    return sorted(runs, key=lambda r: (r.is_recovery, r.is_dagger, rank.get(r.name.split("-")[0].split("_")[0], 9),
                                       r.name))


def _baseline(runs: list[RunRecord]) -> RunRecord | None:
    candidates = [r for r in runs if r.is_baseline and r.metrics]
    return max(candidates, key=lambda r: r.train_fraction) if candidates else None


def delta_references(runs: list[RunRecord], base: RunRecord | None) -> dict[str, str]:
    """Each run's Δ reference: the Baseline of the same seed (and train fraction) when the sweep has one, else
    the sweep's full-data Baseline."""
    baselines = [r for r in runs if r.is_baseline]
    out = {}
    for r in runs:
        same = [b for b in baselines if b.draw == r.draw and b.train_fraction == r.train_fraction]
        same = same or [b for b in baselines if b.draw == r.draw]
        ref = max(same, key=lambda b: b.train_fraction) if same else base
        if ref is not None:
            out[r.name] = ref.name
    return out


def build_report(sweep_dir: str | Path, out_dir: str | Path | None = None,
                 pool: list[str | Path] = ()) -> tuple[Path, Path, str]:
    """Write report.md, report.html and the PNGs; returns their paths and the Markdown text. ``pool``: folders
    of the same sweep run on other machines, pooled with ``sweep_dir``'s runs (``collect_runs``)."""
    sweep_dir = Path(sweep_dir)
    out = Path(out_dir) if out_dir else sweep_dir / "report"
    runs = _order(collect_runs(sweep_dir, pool))
    done = [r for r in runs if r.metrics]
    table = {r.name: r.metrics for r in done}
    base = _baseline(done)
    refs = delta_references(done, base)
    several_seeds = len({r.draw for r in done}) > 1
    md = [f"# redlight report: {sweep_dir.name}", "",
          f"{len(done)} of {len(runs)} runs have test metrics ({_tested_summary(done)}, test split); values are "
          "`value [95% CI] (n)`, CIs from a sequence-level bootstrap."
          + ((" Δ is against the Baseline of the same seed." if several_seeds else f" Δ is against `{base.name}`.")
             if base else ""), ""]
    md += verdict_matrix(done) if done else []
    pooled = any(r.machine_label for r in runs)
    md += pooling_lines(runs) if pooled else []
    md += ["| run | status | tested (step, weights) | BR weighters | aux TL/SL | train fraction | w_max |"
           + (" machine |" if pooled else ""), "|---|---|---|---|---|---|---|" + ("---|" if pooled else "")]
    md += [f"| {r.name} | {r.status} | {_tested_cell(r)} | {'+'.join(r.weighters) or 'off'} | "
           f"{int(r.aux[0])}/{int(r.aux[1])} | {r.train_fraction:g} | {r.w_max:g} |"
           + (f" {r.machine_label} |" if pooled else "") for r in runs]
    md.append("")
    if done:
        # What the sweep found first: the paired verdicts' figure and the bounds figure, then the verdict
        # tables, then the tables they were read from.
        verdicts, bounds = paired_section(done, out), _bounds(done, out)
        at = verdicts.index(PAIRED_FIGURE) + 2 if PAIRED_FIGURE in verdicts else len(verdicts)
        md += verdicts[:at] + bounds + verdicts[at:]
        disp_rows = [(f"{label} ADE@3s (m)", f"{s}/ade@3s") for label, s in DISPLACEMENT_ROWS]
        disp_rows += [(f"{label} FDE@3s (m)", f"{s}/fde@3s") for label, s in DISPLACEMENT_ROWS]
        md.append(comparison_table("TL / non-TL ADE and FDE @3s", table, PREFIX, disp_rows, refs))
        if any(PREFIX + CURVE_ROWS[0][1] in r.metrics for r in done):
            md.append(comparison_table(f"Curve following (frames whose expert moves at least "
                                       f"{MetricConfig().curve_min_lateral_m:g} m sideways by the horizon: the "
                                       "plan's lateral position over the expert's; below 1 it under-steers, what "
                                       "compounds in closed loop)", table, PREFIX, CURVE_ROWS, refs))
        md.append(comparison_table("Rule compliance (TL slice; lower is better)", table, PREFIX, RULE_ROWS,
                                   refs))
        md.append(comparison_table("Aux agreement", table, PREFIX, AUX_ROWS, refs))
        if any(PREFIX + "probe/travel_delta@5s" in r.metrics for r in done):
            md.append(comparison_table("Counterfactual probe (the light's colour swapped in the pixels, all else "
                                       "identical; a policy blind to the light scores 0)", table, PREFIX,
                                       PROBE_ROWS, refs))
        if any(PREFIX + SENSITIVITY_ROWS[0][1] in r.metrics for r in done):
            md.append(comparison_table("Plan sensitivity (moving frames: the plan's lateral move at 3 s when the "
                                       "route shifts 1 m left, over 1 m; and when the history's curvature grows "
                                       "by 0.005 1/m, over continuing it)", table, PREFIX, SENSITIVITY_ROWS, refs))
        for sl, label in (("tl", "TL"), ("nontl", "non-TL")):
            rows = [(b, f"bucket/{sl}/{b}/ade@5s") for b in (*BUCKETS, "overall")]
            md.append(comparison_table(f"Scenario-bucketed ADE@5s (m), {label} slice, Δ vs Baseline", table,
                                       PREFIX, rows, refs))
        if any(set(r.weighters) - {"dccl", "accl"} for r in done):
            columns = WEIGHTER_STUDY_COLUMNS + [c for c in PROBE_COLUMNS
                                                if any(PREFIX + c[1] in r.metrics for r in done)]
            labels = {r.name: f"BR {'+'.join(r.weighters) or 'off'}, aux {'on' if any(r.aux) else 'off'}"
                      for r in done}
            md.append(per_run_table("Weighter study: what the rule and lateral weighters target", table, PREFIX,
                                    columns, labels))
        md += _across_seeds(done)
        md += explanations(done, *_dataset_and_weighting(done))
        md += _figures(done, base, out)
        md += closed_loop_section(done, out)
    md += cost_section(runs, sweep_dir)
    text = "\n".join(md) + "\n"
    md_path = out / "report.md"
    atomic_write_bytes(md_path, text.encode())
    html_path = out / "report.html"
    atomic_write_bytes(html_path, markdown_to_html(text, out, title=f"redlight report: {sweep_dir.name}").encode())
    return md_path, html_path, text


def _tested_cell(run: RunRecord) -> str:
    t = run.tested
    return "-" if not t else f"{t.get('step', '?')}, {t.get('weights', '?')}"


def _tested_summary(runs: list[RunRecord]) -> str:
    """One phrase for what the runs were tested on: ``step 600, EMA weights`` when every run agrees, else what
    differs (a grid compared at different budgets mixes the condition's effect with the selection's)."""
    kinds = {(t.get("step"), t.get("weights")) if (t := r.tested) else None for r in runs}
    if kinds == {None}:
        return "checkpoint not recorded"
    if len(kinds) == 1:
        step, weights = next(iter(kinds))
        return f"all at step {step}, {'EMA' if weights == 'ema' else 'trained'} weights"
    return "**runs tested at different steps or weights: see the run table**"


def pooling_lines(runs: list[RunRecord]) -> list[str]:
    """The pooling note: the machine kinds and what a draw is."""
    labels = machine_labels(runs)
    return ["Runs from several kinds of machine are pooled: "
            + "; ".join(f"{label} = {kind}" for kind, label in labels.items())
            + ". A trained run reproduces byte for byte only on one kind of CPU; on another, the kernels round "
            "differently and training draws new noise, as a new seed would. Each (seed, machine) pair is one "
            "draw, paired only with the other conditions of its own seed and machine. Draws with the same seed "
            "share their initial weights and data order, so they are not fully independent; the verdicts count "
            "them as independent draws, and the check under the verdict matrix compares their spread with that "
            "of different seeds.", ""]


HEADLINE_KEYS = [("TL ADE@3s (m)", "tl/ade@3s"), ("non-TL ADE@3s (m)", "nontl/ade@3s"),
                 ("TL future-decel ADE@5s (m)", "bucket/tl/future_decel/ade@5s"),
                 ("TL future-accel ADE@5s (m)", "bucket/tl/future_accel/ade@5s"),
                 ("red-light overshoot", "rule/red_overshoot"), ("green false stop", "rule/green_false_stop"),
                 ("decision frames: red overshoot", "rule/decision/red_overshoot"),
                 ("red-wait creep", "rule/red_wait_creep"),
                 ("stop-line vel err (m/s)", "rule/stopline_vel_err"),
                 ("probe: travel green - red @5s (m)", "probe/travel_delta@5s"),
                 ("probe: stop/go decision flips", "probe/decision_flip"),
                 ("probe: overshoot with red shown green", "probe/red_overshoot/swapped")]
"""The panels of the bounds figure: the headline metrics and the counterfactual probe."""
PROBE_ROWS = [("travel green - red @5s (m)", "probe/travel_delta@5s"),
              ("red overshoot, as rendered", "probe/red_overshoot/original"),
              ("red overshoot, red shown green", "probe/red_overshoot/swapped"),
              ("stop/go decision flips", "probe/decision_flip"),
              ("aux colour flips", "probe/aux_color_flip"),
              ("aux P(red), red frames", "probe/aux_p_red/red"),
              ("aux P(red), red frames shown green", "probe/aux_p_red/red_swapped"),
              ("aux P(red), green frames", "probe/aux_p_red/green"),
              ("aux P(red), green frames shown red", "probe/aux_p_red/green_swapped")]
SENSITIVITY_ROWS = [("route following @3s (1: follows the road)", "probe/route_follow@3s"),
                    ("history continuation @3s (1: continues its own curvature)", "probe/history_continuation@3s")]
"""The plan-sensitivity probe (``metrics/functional/sensitivity.py``): what a lateral plan depends on."""
CURVE_ROWS = [*((f"curve gain @{h}s (1: turns as far as the road)", f"path/curve_gain@{h}s")
                for h in MetricConfig().curve_horizons_s),
              ("curve lateral error @2s (over the expert's lateral)", "path/curve_lateral_error@2s"),
              ("curve entries (history straight): gain @2s", "path/curve_entry_gain@2s"),
              ("curve entries: lateral error @2s", "path/curve_entry_lateral_error@2s")]
"""Curve following (``metrics/functional/displacement.py``): how much of a curve the plan turns."""
SEED_KEYS = [("TL ADE@3s (m)", "tl/ade@3s"), ("non-TL ADE@3s (m)", "nontl/ade@3s"),
             ("curve gain @2s", "path/curve_gain@2s"),
             ("TL future-decel ADE@5s (m)", "bucket/tl/future_decel/ade@5s"),
             ("TL future-accel ADE@5s (m)", "bucket/tl/future_accel/ade@5s"),
             *RULE_ROWS, ("TL colour acc", "aux/tl_color_acc"),
             ("probe: travel green - red @5s (m)", "probe/travel_delta@5s"),
             ("probe: stop/go decision flips", "probe/decision_flip"),
             ("probe: aux P(red), red frames", "probe/aux_p_red/red"),
             ("probe: aux P(red), red frames shown green", "probe/aux_p_red/red_swapped"),
             *SENSITIVITY_ROWS]


def _across_seeds(runs: list[RunRecord]) -> list[str]:
    """Mean ± sample std over seeds, per condition, when some condition ran with several seeds."""
    groups: dict[str, list[RunRecord]] = {}
    for r in runs:
        groups.setdefault(re.sub(r"-seed\d+", "", r.name), []).append(r)
    if not any(len(g) > 1 for g in groups.values()):
        return []
    names = list(groups)
    lines = ["### Across seeds (mean ± std over seeds; k = number of seeds)", "",
             "| metric | " + " | ".join(f"{n} (k={len(groups[n])})" for n in names) + " |",
             "|" + "---|" * (len(names) + 1)]
    for label, key in SEED_KEYS:
        cells = []
        for n in names:
            vals = [r.metrics.get(PREFIX + key, {}).get("value") for r in groups[n]]
            vals = [v for v in vals if v is not None and not (isinstance(v, float) and math.isnan(v))]
            if not vals:
                cells.append("n/a")
            elif len(vals) == 1:
                cells.append(f"{vals[0]:.3f}")
            else:
                cells.append(f"{statistics.mean(vals):.3f} ± {statistics.stdev(vals):.3f}")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return lines + [""]


def _dataset_and_weighting(runs: list[RunRecord]):
    """The sweep's dataset folder (from a run's resolved data section) and the BR settings of its first BR
    run; (None, None) where either cannot be read."""
    from redlight.closed_loop.command import load_datamodule
    from redlight.errors import RedlightError
    from redlight.module import as_config
    from redlight.reweighting import ReweightingConfig

    br = next((r for r in runs if r.weighters), None)
    if br is None or not (br.folder / "config.yaml").is_file():
        return None, None
    try:
        datamodule = load_datamodule([str(br.folder / "config.yaml")])
    except (RedlightError, ValueError, TypeError, KeyError):  # a config this code cannot parse: no coverage
        return None, None
    path = datamodule.dataset_path() if hasattr(datamodule, "dataset_path") else Path(datamodule.path)
    return path, as_config(ReweightingConfig, br.get("model.loss.reweighting", {}))


def _condition(run: RunRecord) -> str:
    return re.sub(r"-seed\d+", "", run.name)


def _bounds(runs: list[RunRecord], out: Path) -> list[str]:
    """The bounds figure, when the sweep has a floor or a ceiling beside its conditions."""
    if not any(r.is_bound for r in runs) or all(r.is_bound for r in runs):
        return []
    conditions: dict[str, list[dict]] = {}
    for r in runs:
        if not r.is_bound:
            conditions.setdefault(_condition(r), []).append(r.metrics)
    floor = [r.metrics for r in runs if r.is_blind and not r.is_variant] or None
    ceiling = [r.metrics for r in runs if r.is_oracle and not r.is_variant] or None
    metrics = [(label, key) for label, key in HEADLINE_KEYS
               if any(PREFIX + key in m for ms in conditions.values() for m in ms)]

    def strip(ms):
        return None if ms is None else [{k.removeprefix(PREFIX): v for k, v in m.items()} for m in ms]

    figures.bounds_figure(metrics, {name: strip(ms) for name, ms in conditions.items()}, out / "bounds.png",
                          strip(floor), strip(ceiling))
    return ["### Between the floor and the ceiling", "",
            "Each panel is one headline metric on the test split: every condition's value with its 95% CI (one "
            "point per seed when several ran), the blind floor and the oracle ceiling as dashed lines.", "",
            "![bounds](bounds.png)", ""]


def _figures(runs: list[RunRecord], base: RunRecord | None, out: Path) -> list[str]:
    md: list[str] = []
    first = runs[0].metrics
    coverage = {g: {f: (first.get(f"{PREFIX}coverage/{g}/{f}") or {}).get("value") for f in FRACTIONS}
                for g in GROUPS}
    if any(v is not None for g in coverage.values() for v in g.values()):
        figures.coverage_figure(coverage, out / "coverage.png")
        md += ["### Kinematic coverage", "", "![coverage](coverage.png)", ""]
    full = sorted((r for r in runs if r.is_full), key=lambda r: r.train_fraction)
    if len({r.train_fraction for r in full}) > 1:
        xs = [r.train_fraction for r in full]
        series = {k: [r.metrics.get(PREFIX + k) for r in full] for k in SCALING_KEYS}
        ref = {k: base.metrics.get(PREFIX + k) for k in SCALING_KEYS} if base else None
        figures.curve_figure(xs, series, out / "data_scaling.png", "train fraction",
                             "Data scaling: Full vs full-data Baseline", ref, "Baseline (1.0)")
        md += ["### Data scaling", "", "![data scaling](data_scaling.png)", ""]
    by_wmax = sorted((r for r in runs if r.is_full), key=lambda r: r.w_max)
    if len({r.w_max for r in by_wmax}) > 1:
        xs = [r.w_max for r in by_wmax]
        series = {k: [r.metrics.get(PREFIX + k) for r in by_wmax] for k in SCALING_KEYS}
        figures.curve_figure(xs, series, out / "w_max.png", "w_max", "The w_max curve (Full)")
        md += ["### The w_max curve", "", "![w_max](w_max.png)", ""]
    for r in runs:
        qual = r.folder / "qualitative.npz"
        if qual.is_file():
            with np.load(qual, allow_pickle=False) as data:
                frames = {k: data[k] for k in data.files}
            fig = figures.overlay_figure(frames)
            figures.save(fig, out / f"overlay_{r.name}.png")
            md += [f"### Qualitative TL overlays: {r.name}", "", f"![overlay {r.name}](overlay_{r.name}.png)", ""]
    return md


def _inline_image(match_path: Path) -> str:
    data = base64.b64encode(match_path.read_bytes()).decode()
    return f'<img alt="{html.escape(match_path.stem)}" src="data:image/png;base64,{data}" style="max-width:100%">'


def markdown_to_html(text: str, folder: Path, title: str) -> str:
    """The report's own Markdown (headings, pipe tables, images, paragraphs) as one self-contained page."""
    body, table = [], []

    def flush_table():
        if not table:
            return
        rows = [[c.strip() for c in line.strip().strip("|").split("|")]
                for line in table if not set(line) <= set("|-: ")]
        head, *rest = rows
        body.append("<table><thead><tr>" + "".join(f"<th>{html.escape(c)}</th>" for c in head) + "</tr></thead><tbody>"
                    + "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in rest)
                    + "</tbody></table>")
        table.clear()

    for line in text.splitlines():
        if line.startswith("|"):
            table.append(line)
            continue
        flush_table()
        if line.startswith("# "):
            body.append(f"<h1>{html.escape(line[2:])}</h1>")
        elif line.startswith("## "):
            body.append(f"<h2>{html.escape(line[3:])}</h2>")
        elif line.startswith("### "):
            body.append(f"<h3>{html.escape(line[4:])}</h3>")
        elif line.startswith("- "):
            body.append(f"<p>&bull; {html.escape(line[2:])}</p>")
        elif line.startswith("![") and "](" in line:
            name = line[line.index("](") + 2 : -1]
            path = folder / name
            # A missing figure stays an image that fails to load (naturalWidth 0), so a browser check sees it.
            body.append(_inline_image(path) if path.is_file() else
                        f'<img alt="missing figure {html.escape(name)}" src="{html.escape(name)}">')
        elif line.strip():
            body.append(f"<p>{html.escape(line)}</p>")
    flush_table()
    style = ("body{font-family:sans-serif;max-width:1200px;margin:2em auto;}table{border-collapse:collapse;"
             "margin:1em 0;font-size:13px}td,th{border:1px solid #ccc;padding:3px 6px;text-align:left}"
             "th{background:#f0f0f0}")
    return (f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
            f"<style>{style}</style></head><body>{''.join(body)}</body></html>")


