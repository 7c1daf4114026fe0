"""The study's table: mean +- sd per task and condition, beside what was found of the
paper's published values; as text (table.txt) and JSON (study.json).

Aggregation, as for a within-subject study: each participant's repetitions are averaged
first, then mean and sample sd (n - 1) are taken over the participants.

The paper's per-task values: NOT FOUND. What was found (by searching for the SIMS paper)
is its abstract and a summary, which give the study design and one number for
collisions, quoted in :data:`PAPER` and printed under the table; every cell of the
paper's column says "not found" rather than a number we do not have.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from sims.errors import InputError

METRICS: tuple[tuple[str, str, str], ...] = (
    ("collisions", "collisions", "count"),
    ("clutches", "clutch count", "count"),
    ("time_s", "completion time", "s"),
    ("path_length_m", "path length", "m"),
    ("msj", "mean squared jerk", "m^2/s^6"),
)
TASK_TITLES = {"peg_transfer": "Peg transfer", "knot_tying": "Knot tying", "suturing": "Suturing (stitching)"}

PAPER: dict[str, Any] = {
    "citation": "J. Yoon, S. Park, H. Park, C. Kim, M. C. Yip, M. Hwang, \"SIMS: Surgeon-Intention-driven "
                "Motion Scaling for Efficient and Precise Teleoperation\", arXiv:2503.01216 (2025)",
    "found_at": "https://www.sciencestack.ai/paper/2503.01216 (title, authors, abstract and a summary; "
                "the results section and its table were not in the text found)",
    "table_values": None,
    "table_values_note": "not found: the per-task, per-condition means and sds of the paper's table were not "
                         "available to us, so none are shown; nothing here is a guess at them",
    "claims": [
        "user study with n = 10 participants, three surgical training tasks, on the da Vinci Research Kit",
        "SIMS significantly reduced collisions (\"mean reduction of 83%\"; the baseline condition of that "
        "figure is not stated in the text found)",
        "SIMS lowered mental and physical workload (subjective; not simulated here)",
        "SIMS \"maintained task completion\" time; the summary says \"comparable efficiency to larger fixed "
        "scaling\"",
    ],
}

SIMULATION_NOTE = ("SIMULATION: a virtual user study with simulated participants (docs/study.md); "
                   "not the paper's data and not tuned to reproduce it")


def _stat(values: list[float]) -> dict[str, float | int | None]:
    v = [x for x in values if x is not None and math.isfinite(x)]
    if not v:
        return {"mean": None, "sd": None, "n": 0}
    a = np.asarray(v, dtype=float)
    return {"mean": float(a.mean()), "sd": float(a.std(ddof=1)) if len(a) > 1 else 0.0, "n": len(a)}


def aggregate(result) -> dict[str, dict[str, dict[str, dict[str, Any]]]]:  # noqa: ANN001
    """{task: {condition: {metric: {mean, sd, n}}}}, sd over participants' means."""
    out: dict[str, dict[str, dict[str, dict[str, Any]]]] = {}
    for task in result.config.study.tasks:
        out[task] = {}
        for cond in result.conditions:
            cell: dict[str, dict[str, Any]] = {}
            for key, _, _ in (*METRICS, ("msf_mean", "", "")):
                means = []
                for person in result.participants:
                    vals = [getattr(t, key) for t in result.trials
                            if t.task == task and t.condition == cond.name and t.participant == person.index]
                    vals = [v for v in vals if v is not None]
                    if vals:
                        means.append(float(np.mean(vals)))
                cell[key] = _stat(means)
            done = [t.completed for t in result.trials if t.task == task and t.condition == cond.name]
            cell["completed"] = {"trials": len(done), "completed": int(sum(done))}
            out[task][cond.name] = cell
    return out


def collision_change(result, table: dict) -> dict[str, dict[str, dict[str, float | None]]]:  # noqa: ANN001
    """Per task, each MSF-moving condition's mean collisions relative to each fixed one, in %."""
    fixed = [c.name for c in result.conditions if c.fixed_msf is not None]
    moving = [c.name for c in result.conditions if c.fixed_msf is None]
    out: dict[str, dict[str, dict[str, float | None]]] = {}
    for task, cells in table.items():
        out[task] = {}
        for m in moving:
            out[task][m] = {}
            for f in fixed:
                a, b = cells[m]["collisions"]["mean"], cells[f]["collisions"]["mean"]
                out[task][m][f] = None if a is None or not b else 100.0 * (a - b) / b
    return out


def _fmt(stat: dict[str, Any], unit: str) -> str:
    if stat["mean"] is None:
        return "-"
    mean, sd = stat["mean"], stat["sd"]
    if unit == "count":
        return f"{mean:.2f} ± {sd:.2f}"
    if unit == "m^2/s^6":
        return f"{mean:.3g} ± {sd:.2g}"
    return f"{mean:.2f} ± {sd:.2f}"


def format_table(result, table: dict) -> str:  # noqa: ANN001
    s = result.config.study
    names = [c.name for c in result.conditions]
    width = max(18, *(len(n) + 2 for n in names))
    lines = [SIMULATION_NOTE,
             f"{s.participants} simulated participants x {s.repetitions} repetitions x {len(s.tasks)} tasks x "
             f"{len(names)} conditions = {len(result.trials)} trials, seed {s.seed}, "
             f"{result.runtime_s:.1f} s; mean ± sd over participants", ""]
    for task in s.tasks:
        lines.append(TASK_TITLES[task])
        lines.append("  " + f"{'':30}" + "".join(f"{n:>{width}}" for n in names) + f"{'paper':>14}")
        for key, label, unit in METRICS:
            shown = f"{label} ({unit})" if unit != "count" else label
            row = "".join(f"{_fmt(table[task][n][key], unit):>{width}}" for n in names)
            lines.append(f"  {shown:30}{row}{'not found':>14}")
        row = "".join(f"{_fmt(table[task][n]['msf_mean'], 'msf'):>{width}}" for n in names)
        lines.append(f"  {'mean MSF':30}{row}{'':>14}")
        incomplete = [f"{n}: {c['trials'] - c['completed']}" for n in names
                      if (c := table[task][n]["completed"])["completed"] < c["trials"]]
        if incomplete:
            lines.append(f"  incomplete trials: {', '.join(incomplete)}")
        lines.append("")
    change = collision_change(result, table)
    if any(change[t] for t in change):
        lines.append("Collisions relative to the fixed conditions (simulation):")
        for task, per in change.items():
            for m, vs in per.items():
                parts = [f"vs {f}: {'n/a' if v is None else f'{v:+.0f}%'}" for f, v in vs.items()]
                lines.append(f"  {TASK_TITLES[task]:22} {m}: " + ", ".join(parts))
        lines.append("")
    lines.append("The paper (for reference; its table's values were not found, so none are shown):")
    lines.append(f"  {PAPER['citation']}")
    lines.append(f"  found: {PAPER['found_at']}")
    for claim in PAPER["claims"]:
        lines.append(f"  - {claim}")
    rejected = [c for c in result.calibrations if c.rejected]
    if rejected:
        lines.append("")
        lines.append("Calibration rejected (these participants used the settings' model): "
                     + "; ".join(f"participant {c.participant}: {c.rejected}" for c in rejected))
    return "\n".join(lines) + "\n"


def to_json(result, table: dict) -> dict[str, Any]:  # noqa: ANN001
    return {
        "simulation": True,
        "note": SIMULATION_NOTE,
        "runtime_s": result.runtime_s,
        "pipeline": "live services over Zenoh" if result.live else "pure classes",
        "metrics": {key: {"label": label, "unit": unit} for key, label, unit in METRICS},
        "table": table,
        "collision_change_pct": collision_change(result, table),
        "paper": PAPER,
        "conditions": [
            {"name": c.name, "fixed_msf": c.fixed_msf,
             "settings": c.settings.model_dump(mode="json", include={
                 "arbiter_estimator", "msf_min", "msf_max", "msf_init", "w_min", "w_max", "msf_rate_limit",
                 "rate_hz", "v_ref", "window", "velocity_source", "model_file", "m", "weights"})}
            for c in result.conditions
        ],
        "study_config": result.config.model_dump(mode="json"),
        "participants": [p.as_dict() for p in result.participants],
        "calibrations": [c.as_dict() for c in result.calibrations],
        "trials": [t.as_dict() for t in result.trials],
    }


def write(result, out: Path) -> dict[str, Path]:  # noqa: ANN001
    table = aggregate(result)
    try:
        out.mkdir(parents=True, exist_ok=True)
        paths = {"json": out / "study.json", "table": out / "table.txt"}
        paths["json"].write_text(json.dumps(to_json(result, table), indent=2) + "\n")
        paths["table"].write_text(format_table(result, table))
    except OSError as exc:
        raise InputError(f"cannot write the study to {out}: {exc.strerror or exc}") from None
    return paths
