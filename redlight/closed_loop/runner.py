"""The closed loop: scenarios stepped together at 10 Hz, the policy called every ``replan_s`` on a batch of
observations from the driven poses, the tracker following its plans in between, and each drive scored.

Deterministic: the world, the other vehicles and the tracker have no randomness (perception noise, when
asked for, is seeded by scenario and step), so a deterministic policy gives the same bytes on every run.
A plan with NaN or inf or a drive off the road ends that scenario with the failure recorded; a collision is
counted and the drive goes on (CARLA's leaderboard); the run itself never stops for them.
"""

from __future__ import annotations

import io
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from redlight import progress
from redlight.atomic import atomic_write_bytes, atomic_write_json
from redlight.closed_loop.config import ClosedLoopConfig
from redlight.closed_loop.drive import CAMERA_SPAN_STEPS, ENDED_OK, Drive
from redlight.closed_loop.metrics import DriveTrace, drive_metrics, row_metrics, summarize_drives
from redlight.closed_loop.modes import SCORING_VERSION
from redlight.closed_loop.observation import build_batch, plan_to_world
from redlight.closed_loop.scenario import Scenario
from redlight.closed_loop.tracker import (
    integrate,
    lateral_command,
    longitudinal_command,
    lookahead,
    plan_profile,
    pursuit,
)
from redlight.data.synthetic.world import PHASE_RED, VEHICLE_LENGTH_M
from redlight.errors import ConfigError
from redlight.kinematics import DT
from redlight.metrics.results import json_safe

Policy = Callable[[dict], object]


@dataclass
class ClosedLoopResult:
    """Per-scenario rows (events and metrics), the aggregate with CIs, and the drives' traces.

    ``traces[scenario_id]`` holds the driven state per step (``step``, ``xy``, ``heading``, ``v``, ``a``,
    ``s``, ``offset``, ``others_s``) and the policy's ``p_red`` at each replan (NaN without an AUX head).
    """

    scenarios: list[dict]
    summary: dict
    traces: dict[str, dict[str, np.ndarray]]
    sim_seconds: float
    wall_seconds: float
    config: dict = field(default_factory=dict)
    frames: dict[str, dict[int, np.ndarray]] = field(default_factory=dict)
    world: dict = field(default_factory=dict)
    request: dict | None = None
    """What the caller asked to drive (split, scenario count or ids; ``command.DriveRequest.record``), so a
    rerun with another request is told apart from a finished one."""
    peak_frames_per_drive: int = 0
    """The most camera frames one drive held at once (of the drives that keep only what they need)."""

    def to_json(self) -> dict:
        """Everything but the traces, as strict JSON (NaN -> null)."""
        return json_safe({"summary": self.summary, "scenarios": self.scenarios, "sim_seconds": self.sim_seconds,
                          "wall_seconds": self.wall_seconds, "config": self.config, "world": self.world,
                          "request": self.request, "peak_frames_per_drive": self.peak_frames_per_drive,
                          "scoring": SCORING_VERSION})

    def save(self, out: str | Path) -> Path:
        """Write ``closed_loop.json`` and ``closed_loop_traces.npz`` into ``out`` (atomically); return the JSON."""
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_json(out / "closed_loop.json", self.to_json())
        arrays = {f"{sid}/{k}": v for sid, tr in self.traces.items() for k, v in tr.items()}
        for sid, frames in self.frames.items():
            for step, frame in frames.items():
                arrays[f"{sid}/frame_{step:03d}"] = frame
        buf = io.BytesIO()
        np.savez_compressed(buf, **arrays)
        atomic_write_bytes(out / "closed_loop_traces.npz", buf.getvalue())
        return out / "closed_loop.json"


def _plan_array(out, rows: int) -> tuple[np.ndarray, np.ndarray | None]:
    """The policy's plan as float64 (rows, K, 2) and its red probability (rows,) if it has one."""
    p_red = None
    if isinstance(out, dict):
        if "future_delta" not in out:
            raise ConfigError("closed loop: the policy returned a dict without 'future_delta'")
        logit = out.get("tl_color_logit")  # (B,) red-vs-green logit of an AUX head
        if logit is not None:
            p_red = torch.sigmoid(torch.as_tensor(logit).float().reshape(rows)).numpy()
        out = out["future_delta"]
    plan = out.detach().cpu().double().numpy() if isinstance(out, torch.Tensor) else np.asarray(out, np.float64)
    if plan.ndim != 3 or plan.shape[0] != rows or plan.shape[2] != 2 or plan.shape[1] < 2:
        raise ConfigError(f"closed loop: the policy returned a plan of shape {plan.shape}; expected "
                          f"({rows}, K >= 2, 2) per-step ego-frame displacements (m)")
    return plan, p_red


def logged_others(seq, lo: int, hi: int) -> np.ndarray:
    """(A, hi - lo) arc lengths (m) of the logged other vehicles over steps lo..hi - 1, NaN where absent."""
    if not seq.others_s:
        return np.full((0, hi - lo), np.nan)
    return np.stack([np.where(valid[lo:hi], s[lo:hi], np.nan) for s, valid in zip(seq.others_s, seq.others_valid)])


def _collided(drive: Drive, t: int, lateral_limit: float) -> bool:
    s, off = drive.s[t], drive.offset[t]
    for other in drive.others_s[:, t]:
        if not np.isnan(other) and s > other - VEHICLE_LENGTH_M and s - VEHICLE_LENGTH_M < other \
                and abs(off) < lateral_limit:
            return True
    return False


def _run_batch(policy: Policy, scenarios: list[Scenario], cfg: ClosedLoopConfig, with_images: bool,
               keep_frames: set[str], recorder=None):
    end_default = min(len(sc.seq.ego_s) for sc in scenarios) - 1
    end = end_default if cfg.end_step is None else cfg.end_step
    drives = [Drive(sc, cfg.start_step, min(end, len(sc.seq.ego_s) - 1), with_images,
                    keep_frames=sc.scenario_id in keep_frames) for sc in scenarios]
    replan_every = max(1, int(round(cfg.replan_s / DT)))
    b = len(drives)
    k_max = 1
    points = np.zeros((b, 2, 2))
    arc = np.zeros((b, 2))
    speed = np.zeros((b, 2))
    travelled = np.zeros(b)
    p_red = {d.scenario.scenario_id: [] for d in drives}
    noise_seed = cfg.noise_seed if cfg.perception_noise else None
    for t in range(cfg.start_step, max(d.end_step for d in drives)):
        active = [i for i, d in enumerate(drives) if d.active and d.last_step == t]
        if not active:
            break
        tau = (t - cfg.start_step) % replan_every
        if tau == 0:
            batch = build_batch([drives[i] for i in active], t, with_images, noise_seed)
            if recorder is not None:  # before eviction: the recorder may keep this observation's frames
                recorder([drives[i] for i in active], batch, t)
            for i in active:  # the next observation shows nothing older than this
                drives[i].evict_frames(t + replan_every - CAMERA_SPAN_STEPS)
            plan, red = _plan_array(policy(batch), len(active))
            world = plan_to_world(np.nan_to_num(plan), batch["closed_loop"]["pose"])
            if plan.shape[1] != k_max:  # every active row replans at once: resize the plan buffers
                k_max = plan.shape[1]
                points, arc, speed = (np.zeros((b, k_max + 1, 2)), np.zeros((b, k_max + 1)),
                                      np.zeros((b, k_max + 1)))
            arc_new, speed_new = plan_profile(world)
            for row, i in enumerate(active):
                drive = drives[i]
                p_red[drive.scenario.scenario_id].append((t, np.nan if red is None else float(red[row])))
                if not np.isfinite(plan[row]).all():
                    drive.finish(t, "invalid_plan")
                    continue
                points[i], arc[i], speed[i], travelled[i] = world[row], arc_new[row], speed_new[row], 0.0
            active = [i for i in active if drives[i].active]
            if not active:
                continue
        idx = np.array(active)
        xy = np.stack([drives[i].xy[t] for i in active])
        heading = np.array([drives[i].heading[t] for i in active])
        v = np.array([drives[i].v[t] for i in active])
        a_prev = np.array([drives[i].a[t - 1] for i in active])
        a = longitudinal_command(cfg.tracker, v, a_prev, travelled[idx], arc[idx], speed[idx], tau)
        if cfg.lateral == "lane":
            ahead = lookahead(cfg.tracker, v)
            target = np.stack([drives[i].seq.road.at(drives[i].s[t] + ahead[row])[0] for row, i in enumerate(active)])
            kappa = pursuit(cfg.tracker, xy, heading, v, target)
        else:
            kappa = lateral_command(cfg.tracker, xy, heading, v, points[idx], arc[idx])
        xy_next, heading_next, v_next = integrate(xy, heading, v, a, kappa)
        travelled[idx] += 0.5 * (v + v_next) * DT
        for row, i in enumerate(active):
            drive = drives[i]
            drive.record(t + 1, xy_next[row], float(heading_next[row]), float(v_next[row]), float(a[row]),
                         float(kappa[row]))
            drive.step_others(t)
            if abs(drive.offset[t + 1]) > cfg.metrics.off_road_m:
                drive.finish(t + 1, "off_road")
            else:
                # A collision does not end the drive (CARLA's leaderboard): each onset costs its penalty.
                hit = _collided(drive, t + 1, cfg.metrics.collision_lateral_m)
                drive.collisions += int(hit and not drive.colliding)
                drive.colliding = hit
            if drive.failure is None and drive.s[t + 1] > len(drive.seq.road.kappa) * drive.seq.road.ds - 30.0:
                drive.finish(t + 1, "end_of_road")
    rows, traces, frames = [], {}, {}
    for drive in drives:
        rows.append(_score(drive, cfg, p_red[drive.scenario.scenario_id], traces))
        if drive.keep_frames and with_images:
            frames[drive.scenario.scenario_id] = dict(sorted(drive.frames.items()))
    return rows, traces, frames, max((d.peak_frames for d in drives if not d.keep_frames), default=0)


def too_late_at_start(lights: list, log_s: np.ndarray, log_v: np.ndarray, start: int,
                      decel_max: float) -> frozenset[int]:
    """Indices of the ``lights`` that no drive starting at step ``start`` can stop for: red at that step, with
    the stop line closer than the braking distance at ``decel_max`` (m/s², the tracker's hardest braking,
    reached at once: a lower bound on any drive's stopping distance), and crossed on red by the log itself.

    ``log_s`` (m, the front's arc length) and ``log_v`` (m/s) are the log from step ``start`` on, (T,) each;
    every drive starts in their first state. Measured: 2 of the 1,500 test sequences of the main job's world
    start inside such a red, one of them among the 100 it drives (``docs/closed-loop.md``)."""
    excused = set()
    s0, v0 = float(log_s[0]), float(log_v[0])
    for index, inter in enumerate(lights):
        # A dark light has no phase, and a line behind the start is never crossed: neither is excused.
        if inter.phase(start * DT) != PHASE_RED or v0 * v0 <= 2 * decel_max * (inter.s_line - s0):
            continue
        crossed = np.nonzero((log_s[:-1] < inter.s_line) & (log_s[1:] >= inter.s_line))[0]
        if any(inter.phase((start + int(k) + 1) * DT) == PHASE_RED for k in crossed):
            excused.add(index)
    return frozenset(excused)


def _score(drive: Drive, cfg: ClosedLoopConfig, p_red: list, traces: dict) -> dict:
    seq, lo, hi = drive.seq, drive.start, drive.last_step
    span = slice(lo, hi + 1)
    expert_hi = (cfg.end_step or len(seq.ego_s) - 1) + 1
    trace = DriveTrace(
        s=drive.s[span], offset=drive.offset[span], v=drive.v[span], a=drive.a[span], kappa=drive.kappa[span],
        others_s=drive.others_s[:, span], others_v=drive.others_v[:, span],
        expert_s=seq.ego_s[lo:expert_hi], expert_v=seq.ego_v[lo:expert_hi],
        start=lo, lights=seq.intersections, failure=drive.failure, collisions=drive.collisions,
        expert_others_s=logged_others(seq, lo, expert_hi),
        too_late_at_start=too_late_at_start(seq.intersections, seq.ego_s[lo:expert_hi], seq.ego_v[lo:expert_hi], lo,
                                            cfg.tracker.decel_max),
    )
    metrics = drive_metrics(trace, cfg.metrics)
    sid = drive.scenario.scenario_id
    traces[sid] = {"step": np.arange(lo, hi + 1), "xy": drive.xy[span], "heading": drive.heading[span],
                   "v": drive.v[span], "a": drive.a[span], "s": drive.s[span], "offset": drive.offset[span],
                   "others_s": drive.others_s[:, span],
                   "replan_step": np.array([p[0] for p in p_red], dtype=np.int64),
                   "p_red": np.array([p[1] for p in p_red], dtype=np.float64)}
    events = metrics.pop("events")
    return {"scenario_id": sid, "ended": drive.failure or ENDED_OK, "sim_seconds": (hi - lo) * DT,
            **events, "metrics": {k: list(v) for k, v in metrics.items()}}


def logged_red_approaches(scenario: Scenario, cfg: ClosedLoopConfig) -> int:
    """Red approaches of the expert's own log over the closed-loop window: which scenarios are worth keeping
    camera frames of for the report's strip, known before driving (a drive keeps all its frames only when
    chosen in advance; every other drive holds just what its next observation needs)."""
    seq, lo = scenario.seq, cfg.start_step
    hi = (cfg.end_step or len(seq.ego_s) - 1) + 1
    n = hi - lo
    trace = DriveTrace(s=seq.ego_s[lo:hi], offset=np.zeros(n), v=seq.ego_v[lo:hi], a=seq.ego_a[lo:hi],
                       kappa=np.zeros(n), others_s=np.zeros((0, n)), others_v=np.zeros((0, n)),
                       expert_s=seq.ego_s[lo:hi], expert_v=seq.ego_v[lo:hi], start=lo, lights=seq.intersections,
                       failure=None, expert_others_s=logged_others(seq, lo, hi),
                       too_late_at_start=too_late_at_start(seq.intersections, seq.ego_s[lo:hi], seq.ego_v[lo:hi], lo,
                                                           cfg.tracker.decel_max))
    return int(drive_metrics(trace, cfg.metrics)["events"]["red_approaches"])


def policy_needs_images(policy: Policy, scenarios: list[Scenario]) -> bool:
    """Whether frames must be rendered: the policy's ``needs_images`` attribute if it has one, else whether
    the world renders a camera."""
    renders = all(sc.world.render_images for sc in scenarios)
    return bool(getattr(policy, "needs_images", renders)) and renders


def run_closed_loop(policy: Policy, scenarios: list[Scenario], config: ClosedLoopConfig = ClosedLoopConfig(),  # noqa: B008
                    keep_frames: int = 1, recorder=None) -> ClosedLoopResult:
    """Drive ``policy`` through ``scenarios`` (in batches of ``config.batch_size``) and score every drive.

    Args:
        policy: any callable ``policy(batch) -> plan`` (see ``redlight.closed_loop.policies``).
        keep_frames: keep every camera frame of this many scenarios (the first whose logged expert approaches
            a red light, for the report's strip); the others hold only the frames their next observation needs.
        recorder: called at every replan with (the active drives, their observation batch, the step t) before
            the policy plans (DAgger's labeller, ``redlight.dagger``); None records nothing.
    """
    if not scenarios:
        raise ConfigError("closed loop: no scenarios to run")
    with_images = policy_needs_images(policy, scenarios)
    wall = time.perf_counter()
    wanted: set[str] = set()
    if with_images:
        for sc in scenarios:
            if len(wanted) >= keep_frames:
                break
            if logged_red_approaches(sc, config) > 0:
                wanted.add(sc.scenario_id)
    rows, traces, frames, peak = [], {}, {}, 0
    stage = f"closed-loop ({config.lateral})"
    progress.report(stage, 0, len(scenarios), "scenarios")
    for lo in range(0, len(scenarios), config.batch_size):
        chunk = scenarios[lo : lo + config.batch_size]
        r, tr, fr, held = _run_batch(policy, chunk, config, with_images, wanted, recorder)
        rows += r
        progress.report(stage, len(rows), len(scenarios), "scenarios")
        traces.update(tr)
        frames.update(fr)
        peak = max(peak, held)
    summary = summarize_drives([row_metrics(row) for row in rows], config.bootstrap)
    summary["scenarios"] = {"value": len(rows), "n": len(rows)}
    summary["ended"] = {k: sum(r["ended"] == k for r in rows) for k in sorted({r["ended"] for r in rows})}
    sim = float(sum(r["sim_seconds"] for r in rows))
    result = ClosedLoopResult(rows, summary, traces, sim, time.perf_counter() - wall, asdict(config), frames,
                              asdict(scenarios[0].world))
    result.peak_frames_per_drive = peak
    return result
