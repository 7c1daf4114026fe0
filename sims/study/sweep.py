"""``sims study --sweep KEY=V1,V2,...``: the SIMS condition over a grid of settings, on the
study's participants and draws, before booking the robot.

Every grid point (the product of the ``--sweep`` lists) runs the SIMS condition of the
study: the same participants, their calibration, the same trials in the same positions
of each participant's schedule, the same noise per (participant, task, repetition):
common random numbers, so a point whose settings equal the study's reproduces the
study's SIMS trials bit for bit, and two points differ only by their settings. The
two fixed conditions are run once, as the reference. Each point is summarised by mean
collisions and mean completion time per trial over every task; the Pareto front is the
points no other beats on both; the pick is the rule of study.toml's [sweep].
"""

from __future__ import annotations

import itertools
import json
import sys
import textwrap
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from sims.config import Settings, load_settings, parse_assignment
from sims.errors import ConfigError, InputError
from sims.study import runner
from sims.study.config import TASK_NAMES, StudyConfig
from sims.study.plots import _pyplot
from sims.study.tasks import Task


def parse_sweep(texts: list[str]) -> dict[str, list[Any]]:
    """``KEY=V1,V2,...`` per text; each value JSON when it parses (``weights=[1,1,0],[1,1,1]``:
    commas inside brackets do not split), else a string."""
    out: dict[str, list[Any]] = {}
    for text in texts:
        key, _, raw = text.partition("=")
        key = key.strip()
        if not key or not raw:
            raise ConfigError(f"--sweep expects KEY=V1,V2,..., got {text!r}")
        parts, depth, cur = [], 0, ""
        for ch in raw:
            depth += (ch in "[{") - (ch in "]}")
            if ch == "," and depth == 0:
                parts.append(cur)
                cur = ""
            else:
                cur += ch
        parts.append(cur)
        if any(not p.strip() for p in parts):
            raise ConfigError(f"--sweep {key}: an empty value in {raw!r}")
        if key in out:
            raise ConfigError(f"--sweep {key} given twice")
        out[key] = [parse_assignment(f"{key}={p.strip()}")[1] for p in parts]
    return out


def _nested(key: str, value: object) -> dict[str, Any]:
    head, _, rest = key.partition(".")
    return {head: _nested(rest, value) if rest else value}


def _merge(base: dict[str, Any], top: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in top.items():
        out[k] = _merge(base[k], v) if isinstance(v, dict) and isinstance(base.get(k), dict) else v
    return out


def points(settings: Settings, grid: dict[str, list[Any]]) -> list[tuple[dict[str, Any], Settings]]:
    """Every combination of the grid, each as (its values, the settings with them on top);
    a bad value is a one-line error naming the setting."""
    base = settings.model_dump()
    out = []
    for combo in itertools.product(*grid.values()):
        values = dict(zip(grid, combo))
        data = base
        for key, value in values.items():
            if key.split(".")[0] not in base:
                raise ConfigError(f"--sweep: unknown setting '{key}'")
            data = _merge(data, _nested(key, value))
        out.append((values, load_settings(**data)))
    return out


def pareto(xy: list[tuple[float, float]]) -> list[bool]:
    """Which points no other point is at least as good as on both and better on one
    (both minimised)."""
    return [not any(b[0] <= a[0] and b[1] <= a[1] and b != a for b in xy) for a in xy]


def pick(rows: list[dict[str, Any]], fixed: dict[str, dict[str, float]], budget: float) -> int | None:
    """The rule: fewest collisions among the points whose mean completion time is at most
    the fixed large MSF's plus ``budget`` x the gap to the fixed small MSF's; ties go to
    the faster. None if no point meets the time budget."""
    small, large = fixed["small"]["time_s"], fixed["large"]["time_s"]
    limit = large + budget * (small - large)
    ok = [i for i, r in enumerate(rows) if r["time_s"] <= limit]
    return min(ok, key=lambda i: (rows[i]["collisions"], rows[i]["time_s"])) if ok else None


@dataclass(frozen=True)
class _Job:
    config: StudyConfig
    settings: Settings
    person: int
    condition: str  # "SIMS" or a fixed one


def _run(job: _Job) -> list[dict[str, Any]]:
    """One participant's trials of one condition, as the study gives them (its calibration,
    schedule positions and draws)."""
    config, settings = job.config, job.settings
    conditions = runner.default_conditions(settings, config)
    cond = next(c for c in conditions if c.name == job.condition or (job.condition == "SIMS" and c.fixed_msf is None))
    person = runner.participants(config)[job.person]
    model = None
    if config.study.calibration_trials and cond.fixed_msf is None:
        model = runner.calibrate(person, settings, config, runner.build_task("peg_transfer", config)).model
    tasks: dict[str, Task] = {name: runner.build_task(name, config) for name in config.study.tasks}
    practice = config.study.calibration_trials
    out = []
    for index, (task, name, rep) in enumerate(runner.schedule(config, conditions, person.index)):
        if name != cond.name:
            continue
        rng = np.random.default_rng([config.study.seed, 3, person.index, TASK_NAMES.index(task), rep])
        trial, _ = runner.run_trial(tasks[task], person, cond, config, rng, practice + index, model=model)
        trial.repetition = rep
        out.append(trial.as_dict())
    return out


def _summary(trials: list[dict[str, Any]]) -> dict[str, Any]:
    return {"collisions": float(np.mean([t["collisions"] for t in trials])),
            "time_s": float(np.mean([t["time_s"] for t in trials])),
            "clutches": float(np.mean([t["clutches"] for t in trials])),
            "msf_mean": float(np.mean([t["msf_mean"] for t in trials if t["msf_mean"] is not None])),
            "trials": len(trials)}


def run_sweep(settings: Settings, config: StudyConfig, grid: dict[str, list[Any]], workers: int = 2,
              progress: bool = True) -> dict[str, Any]:
    """Every point's SIMS trials and the fixed references, in parallel over ``workers``."""

    grid_points = points(settings, grid)
    conds = runner.default_conditions(settings, config)
    fixed_names = {"small": conds[0].name, "large": conds[1].name}
    jobs: dict[tuple[str, int, int], _Job] = {}
    for p in range(config.study.participants):
        for tag, name in fixed_names.items():
            jobs[(tag, -1, p)] = _Job(config, settings, p, name)
        for i, (_, s) in enumerate(grid_points):
            jobs[("point", i, p)] = _Job(config, s, p, "SIMS")
    results: dict[tuple[str, int, int], list[dict[str, Any]]] = {}
    with ProcessPoolExecutor(workers) as pool:
        futures = {pool.submit(_run, job): key for key, job in jobs.items()}
        for fut in tqdm(as_completed(futures), total=len(futures), desc="sweep", unit="block",
                        disable=not progress, file=sys.stderr):
            results[futures[fut]] = fut.result()
    people = range(config.study.participants)
    fixed = {tag: _summary([t for p in people for t in results[(tag, -1, p)]]) for tag in fixed_names}
    rows = []
    for i, (values, _) in enumerate(grid_points):
        trials = [t for p in people for t in results[("point", i, p)]]
        rows.append({"values": values, **_summary(trials), "trial_list": trials})
    front = pareto([(r["collisions"], r["time_s"]) for r in rows])
    for r, f in zip(rows, front):
        r["pareto"] = f
    budget = config.sweep.time_budget
    chosen = pick(rows, fixed, budget)
    limit = fixed["large"]["time_s"] + budget * (fixed["small"]["time_s"] - fixed["large"]["time_s"])
    return {"grid": grid, "fixed": {fixed_names[k]: v for k, v in fixed.items()}, "points": rows,
            "chosen": chosen, "rule": rule_text(fixed_names, budget), "time_limit_s": limit}


def rule_text(fixed_names: dict[str, str], budget: float) -> str:
    return (f"fewest collisions per trial among the settings whose mean completion time is at most "
            f"{fixed_names['large']}'s + {budget:g} x ({fixed_names['small']}'s - {fixed_names['large']}'s); "
            "ties: the faster")


def format_sweep(sweep: dict[str, Any]) -> str:
    keys = list(sweep["grid"])
    lines = ["SIMULATION: SIMS over a grid of settings on the study's simulated participants and draws", ""]
    head = "  ".join(f"{k:>14}" for k in keys)
    lines.append(f"{head}  {'collisions':>10}  {'time (s)':>8}  {'clutches':>8}  {'mean MSF':>8}  pareto")
    for i, r in enumerate(sweep["points"]):
        vals = "  ".join(f"{json.dumps(r['values'][k]):>14}" for k in keys)
        mark = " <- picked" if i == sweep["chosen"] else ""
        lines.append(f"{vals}  {r['collisions']:>10.2f}  {r['time_s']:>8.1f}  {r['clutches']:>8.2f}  "
                     f"{r['msf_mean']:>8.3f}  {'yes' if r['pareto'] else '':>6}{mark}")
    for name, r in sweep["fixed"].items():
        lines.append(f"{name + ' (reference)':>{max(14, len(head))}}  {r['collisions']:>10.2f}  {r['time_s']:>8.1f}  "
                     f"{r['clutches']:>8.2f}  {r['msf_mean']:>8.3f}")
    lines.append("")
    lines.append(f"rule: {sweep['rule']}")
    lines.append("picked: " + ("none meets the time budget" if sweep["chosen"] is None
                               else json.dumps(sweep["points"][sweep["chosen"]]["values"])))
    return "\n".join(lines) + "\n"


def pareto_figure(sweep: dict[str, Any], path: Path) -> None:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7.5, 5.5))
    rows = sweep["points"]
    xs = [r["time_s"] for r in rows]
    ys = [r["collisions"] for r in rows]
    ax.scatter(xs, ys, color="#4575b4", label="SIMS, one setting each", zorder=3)
    front = sorted((r["time_s"], r["collisions"]) for r in rows if r["pareto"])
    ax.plot([f[0] for f in front], [f[1] for f in front], color="#4575b4", lw=1, ls="--", marker="o", ms=11,
            mfc="none", label="Pareto front (no setting beats it on both)")
    for r in rows:
        ax.annotate(", ".join(f"{k.split('.')[-1]}={json.dumps(v)}" for k, v in r["values"].items()),
                    (r["time_s"], r["collisions"]), fontsize=7, xytext=(4, 3), textcoords="offset points")
    for (name, r), colour in zip(sweep["fixed"].items(), ("#1a9850", "#d73027")):
        ax.scatter([r["time_s"]], [r["collisions"]], marker="s", color=colour, s=60, label=name, zorder=3)
    if sweep["chosen"] is not None:
        c = rows[sweep["chosen"]]
        ax.scatter([c["time_s"]], [c["collisions"]], s=200, facecolors="none", edgecolors="black", lw=2,
                   label="picked", zorder=4)
    ax.set_xlabel("mean completion time per trial (s)")
    ax.set_ylabel("mean collisions per trial")
    ax.axvline(sweep["time_limit_s"], color="grey", lw=1, ls=":", label="the rule's time limit")
    ax.set_title("SIMULATION: collisions against completion time per setting, every task pooled\n"
                 + textwrap.fill("rule: " + sweep["rule"], 100), fontsize=8)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def sweep_command(settings: Settings, config: StudyConfig, out: Path, texts: list[str], plots: bool = True) -> int:
    grid = parse_sweep(texts)
    sweep = run_sweep(settings, config, grid)
    text = format_sweep(sweep)
    try:
        out.mkdir(parents=True, exist_ok=True)
        (out / "sweep.txt").write_text(text)
        (out / "sweep.json").write_text(json.dumps(sweep, indent=2) + "\n")
        if plots:
            pareto_figure(sweep, out / "pareto.png")
    except OSError as exc:
        raise InputError(f"cannot write the sweep to {out}: {exc.strerror or exc}") from None
    print(text, end="")
    print(f"sweep: {len(sweep['points'])} settings x {config.study.participants} participants -> {out}",
          file=sys.stderr)
    return 0
