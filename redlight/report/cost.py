"""The report's cost section: where a sweep's wall time went (per run and stage, from each run's ``run.json``),
the machine each run ran on, and a warning when the report pairs runs from different machines (trained runs
reproduce exactly only on one kind of CPU; across kinds, kernels round differently and runs diverge)."""

from __future__ import annotations

import json
from pathlib import Path

from redlight.sweep_progress import run_seconds

MACHINE_KEYS = ("cpu", "cpu_capability", "cores", "torch_threads", "device")


def _status(folder: Path) -> dict:
    try:
        return json.loads((folder / "run.json").read_text())
    except (OSError, ValueError):
        return {}


def _cell(record: dict | None, rate: bool = False) -> str:
    if not record:
        return "-"
    text = f"{record['seconds']:.0f}"
    if rate and record.get("steps_per_s"):
        text += f" ({record['steps_per_s']:.2f} steps/s)"
    return text


def cost_section(runs, sweep_dir: Path) -> list[str]:
    """Markdown lines: the cost table (seconds per stage and run; data generation and the closed-loop modes are
    inside the stage that ran them), its sum against the sweep's wall time, and the machines."""
    # Pooled runs of several machines share their names: each is listed as <name>@<machine label>.
    records = {(f"{r.name}@{r.machine_label}" if getattr(r, "machine_label", None) else r.name): _status(r.folder)
               for r in runs}
    timed = {name: rec for name, rec in records.items() if rec.get("stages")}
    if not timed:
        return []
    lines = ["## Cost", "", "Wall seconds per run and stage (`run.json`); data generation runs inside the first "
             "fit, the closed loop inside the test, or in a stage of its own for a run tested before; fit, test, "
             "that closed-loop stage and DAgger add up to the total.", "",
             "| run | fit | of which data | test | of which closed loop | closed loop (own stage) | DAgger | total |",
             "|---|---|---|---|---|---|---|---|"]
    total = 0.0
    for name, rec in timed.items():
        stages = rec["stages"]
        driving = sum(v.get("seconds", 0.0) for k, v in stages.items() if k.startswith("test/closed-loop ("))
        dagger = sum((stages.get(k) or {}).get("seconds", 0.0) for k in ("dagger", "dagger-control"))
        seconds = run_seconds(stages)
        total += seconds
        lines.append(f"| {name} | {_cell(stages.get('fit'), rate=True)} | {_cell(stages.get('fit/data'))} | "
                     f"{_cell(stages.get('test'))} | {driving:.0f} | {_cell(stages.get('closed-loop'))} | "
                     f"{dagger:.0f} | {seconds:.0f} |")
    lines.append("")
    try:
        sweep = json.loads((Path(sweep_dir) / "sweep.json").read_text())
    except (OSError, ValueError):
        sweep = None
    if sweep:
        lines += [f"The stages sum to {total:.0f} s; the last `redlight sweep` took {sweep['seconds']:.0f} s of wall "
                  f"time ({sweep['start']} to {sweep['end']}; runs it skipped as finished count their earlier "
                  "times).", ""]
    machines = {name: rec.get("machine") for name, rec in timed.items() if rec.get("machine")}
    if machines:
        lines += ["| run | " + " | ".join(MACHINE_KEYS) + " |", "|---" * (len(MACHINE_KEYS) + 1) + "|"]
        lines += [f"| {name} | " + " | ".join(str(m.get(k, "-")) for k in MACHINE_KEYS) + " |"
                  for name, m in machines.items()]
        lines.append("")
        kinds = {(m.get("cpu"), m.get("cpu_capability"), m.get("device")) for m in machines.values()}
        if len(kinds) > 1:
            pooled = any(getattr(r, "machine_label", None) for r in runs)
            lines += ["**Warning: these runs ran on different machines** "
                      f"({'; '.join(' / '.join(str(x) for x in k) for k in sorted(kinds, key=str))}). Same seed, "
                      "same bytes holds on one kind of CPU only: on another, the kernels round differently and "
                      "training draws new noise, as another seed would, so a run from another CPU kind is another "
                      "draw, not a reproduction. "
                      + ("This report pools them: each (seed, machine) pair is a draw, paired within its machine "
                         "(see the verdicts' note)." if pooled else
                         "Paired differences between runs of different machines mix the conditions' effect with "
                         "that noise: give each machine's runs their own folder and pool them with `redlight "
                         "report DIR --pool OTHER_DIR`, which pairs each run only within its seed and machine."),
                      ""]
    return lines

