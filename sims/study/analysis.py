"""Where and when the simulated trials collide, and what SIMS did in the second before.

Pure functions over a trial's :class:`~sims.study.runner.Trace`: :func:`collision_context`
gives, for each collision event, the goal each involved arm was working on (and its
ground-truth kind), the applied MSF at the event and over the preceding window, and the
share of fine / neutral / coarse labels the arm's estimator gave in that window;
:func:`summarise` pools them per task and condition (study.json's ``collisions``,
docs/study.md's analysis).
"""

from __future__ import annotations

import re
from collections import Counter
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from sims.study.runner import Trace

LABELS = ("fine", "neutral", "coarse")
WINDOW_S = 1.0
BEFORE = tuple(round(-2.0 + 0.1 * i, 1) for i in range(21))  # s relative to the event: the aligned series


def collision_context(trace: Trace, window_s: float = WINDOW_S) -> list[dict[str, Any]]:
    """One dict per collision event of ``trace``, in time order: ``t``, ``arm`` (or
    "both"), ``object``, per involved arm its ``goal`` and ``goal_kind`` at the event and
    its labels' shares over ``(t - window_s, t]`` (None where the arm had no label) and
    its own MSF at the event (the applied one is the larger of the two arms'), how long
    it had been on that goal and the applied MSF when it started it; the
    applied MSF at the event, its mean, min and max over the window and its change
    across it (``msf_rise``: at the event minus at the window's start); the applied MSF
    and the (first) involved arm's label at the times :data:`BEFORE` relative to the
    event (``msf_before``, ``labels_before``: what the collision figure aligns)."""
    out = []
    for t, arm, what in trace.collisions:
        k = min(int(np.searchsorted(trace.t, t)), len(trace.t) - 1)
        lo = int(np.searchsorted(trace.t, t - window_s, side="right"))
        msf = trace.msf[lo:k + 1]
        arms = ("left", "right") if arm == "both" else (arm,)
        per_arm = {}
        for a in arms:
            goal, kind = trace.goals[a][k] if a in trace.goals else ("", "")
            shares = None
            if a in trace.labels:
                window = trace.labels[a][lo:k + 1]
                window = window[window >= 0]
                if len(window):
                    shares = {name: float(np.mean(window == j)) for j, name in enumerate(LABELS)}
            own = float(trace.arm_msf[a][k]) if a in trace.arm_msf else None
            start = k
            if a in trace.goals:
                while start > 0 and trace.goals[a][start - 1] == trace.goals[a][k]:
                    start -= 1
            per_arm[a] = {"goal": goal, "goal_kind": kind, "labels": shares, "own_msf": own,
                          "goal_elapsed_s": float(t - trace.t[start]), "msf_at_goal_start": float(trace.msf[start])}
        at = np.clip(t + np.asarray(BEFORE), trace.t[0], trace.t[-1])
        idx = np.clip(np.searchsorted(trace.t, at), 0, len(trace.t) - 1)
        first = arms[0]
        out.append({
            "t": float(t), "arm": arm, "object": what, "arms": per_arm,
            "msf_before": [round(float(x), 4) for x in trace.msf[idx]],
            "labels_before": [int(x) for x in trace.labels[first][idx]] if first in trace.labels else None,
            "msf": float(trace.msf[k]), "msf_mean": float(msf.mean()), "msf_min": float(msf.min()),
            "msf_max": float(msf.max()), "msf_rise": float(trace.msf[k] - msf[0]),
        })
    return out


def _generic(goal: str) -> str:
    """A goal without its ring, peg or stitch number: 'place ring 2 on peg R1' -> 'place ring on peg'."""
    return re.sub(r"\s+", " ", re.sub(r"\b(?:[LR]?\d+)\b", "", goal)).strip()


def summarise(trials: list[Any], task: str, condition: str) -> dict[str, Any]:
    """The collision contexts of one task and condition pooled over its trials: how many
    events; how many happened per goal (numbers stripped) and per goal kind; the mean
    applied MSF at the events and the mean of its rise over the second before; the
    share of events whose involved arm was labelled coarse for most of that second, and
    the share whose applied MSF was the other arm's (the involved arm's own was lower);
    the median time into the goal and the mean MSF change since the goal began."""
    events = [(e, a, ctx) for tr in trials if tr.task == task and tr.condition == condition
              for e in tr.collision_context for a, ctx in e["arms"].items()]
    n_trials = sum(1 for tr in trials if tr.task == task and tr.condition == condition)
    distinct = {id(e): e for e, _, _ in events}.values()
    by_goal = Counter(_generic(ctx["goal"]) for _, _, ctx in events)
    by_kind = Counter(ctx["goal_kind"] for _, _, ctx in events)
    by_object = Counter(re.sub(r"\s*[LR]\d+$", "", e["object"]) for e in distinct)
    labelled = [ctx["labels"] for _, _, ctx in events if ctx["labels"] is not None]
    mostly_coarse = sum(1 for s in labelled if s["coarse"] > 0.5)
    owned = [(e, ctx) for e, _, ctx in events if ctx.get("own_msf") is not None]
    by_other = sum(1 for e, ctx in owned if ctx["own_msf"] < e["msf"] - 1e-9)
    msfs = [e["msf"] for e in distinct]
    elapsed = [ctx["goal_elapsed_s"] for _, _, ctx in events if "goal_elapsed_s" in ctx]
    gained = [e["msf"] - ctx["msf_at_goal_start"] for e, _, ctx in events if "msf_at_goal_start" in ctx]
    rises = [e["msf_rise"] for e in distinct]
    return {
        "trials": n_trials,
        "events": len(distinct),
        "per_trial": len(distinct) / n_trials if n_trials else None,
        "by_goal": dict(by_goal.most_common()),
        "by_goal_kind": dict(by_kind.most_common()),
        "by_object": dict(by_object.most_common()),
        "msf_at_event": float(np.mean(msfs)) if msfs else None,
        "msf_rise_1s": float(np.mean(rises)) if rises else None,
        "goal_elapsed_s": float(np.median(elapsed)) if elapsed else None,
        "msf_rise_since_goal_start": float(np.mean(gained)) if gained else None,
        "mostly_coarse_1s": mostly_coarse / len(labelled) if labelled else None,
        "msf_set_by_other_arm": by_other / len(owned) if owned else None,
        "mean_label_shares_1s": {name: float(np.mean([s[name] for s in labelled])) for name in LABELS}
        if labelled else None,
    }
