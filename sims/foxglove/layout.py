"""The SIMS layout for Foxglove and Lichtblick (docs/foxglove/sims-layout.json).

Written in the layout file format both apps import (``configById`` + a ``layout``
mosaic tree of panel ids, a panel's title in ``foxglovePanelTitle``, as Foxglove's "Import from file"
and Lichtblick's layout menu take it); the newer format of ``foxglove.layouts`` in Foxglove's SDK is not read by
Lichtblick. Message paths name their topic as the apps do (``sims/default/msf.msf_left``:
a topic of ``[a-zA-Z0-9_/-]`` needs no quotes).

Panels: the MSF (applied and per arm), each arm's label by name over time, the fused
memberships (fine, neutral, coarse) and confidence per arm, the 3-D view (the four arms'
poses and transforms, the follower tools coloured by the applied MSF with their label),
and service health (a table of every service and the step times).

``python -m sims.foxglove.layout`` rewrites the shipped file; ``sims foxglove
--write-layout FILE --namespace NS`` writes one for another namespace.
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path
from typing import Any

from sims import keys
from sims.foxglove.channels import SIDES, WORLD
from sims.messages import ARMS

SHIPPED = Path(__file__).resolve().parents[2] / "docs" / "foxglove" / "sims-layout.json"
COLOURS = {"fine": "#2b83ba", "neutral": "#9e9e9e", "coarse": "#d7191c", "applied": "#000000",
           "left": "#1b9e77", "right": "#7570b3"}


def path(topic: str, field: str) -> str:
    """A message path: the topic as Foxglove and Lichtblick write it (quoted only when it
    has characters beyond ``[a-zA-Z0-9_/-]``, their ``quoteTopicNameIfNeeded``)."""
    if not re.fullmatch(r"[a-zA-Z0-9_/-]+", topic):
        topic = '"' + re.sub(r'([\\"])', r"\\\1", topic) + '"'
    return f"{topic}.{field}"


def _series(value: str, label: str, colour: str | None = None) -> dict[str, Any]:
    s = {"value": value, "enabled": True, "timestampMethod": "receiveTime", "label": label}
    if colour:
        s["color"] = colour
    return s


def _plot(title: str, series: list[dict[str, Any]], lo: float | None = None, hi: float | None = None) -> dict[str, Any]:
    cfg: dict[str, Any] = {"foxglovePanelTitle": title, "paths": series,
                           "showXAxisLabels": True, "showYAxisLabels": True, "showLegend": True,
                           "legendDisplay": "top", "showPlotValuesInLegend": True, "isSynced": True,
                           "xAxisVal": "timestamp", "followingViewWidth": 30}
    if lo is not None:
        cfg["minYValue"] = lo
    if hi is not None:
        cfg["maxYValue"] = hi
    return cfg


def _split(first: object, second: object, direction: str, percent: float = 50) -> dict[str, Any]:
    return {"first": first, "second": second, "direction": direction, "splitPercentage": percent}


def layout(ns: str = "default", impl: str = "fcm") -> dict[str, Any]:
    msf = keys.msf(ns)
    intent = {a: keys.view(ns, "intent", a, impl) for a in ARMS}
    panels: dict[str, Any] = {
        "Plot!msf": _plot("Motion scaling factor", [
            _series(path(msf, "msf"), "applied MSF", COLOURS["applied"]),
            _series(path(msf, "msf_left"), "left arm", COLOURS["left"]),
            _series(path(msf, "msf_right"), "right arm", COLOURS["right"]),
        ]),
        "StateTransitions!labels": {
            "foxglovePanelTitle": "Labels (fine, neutral, coarse)",
            "paths": [{"value": path(intent[a], "label"), "timestampMethod": "receiveTime", "label": f"{a} label"}
                      for a in ARMS],
            "isSynced": True, "showPoints": False,
        },
        **{f"Plot!memberships-{a}": _plot(f"{a} arm: fused memberships and confidence", [
            _series(path(intent[a], "fine"), "fine", COLOURS["fine"]),
            _series(path(intent[a], "neutral"), "neutral", COLOURS["neutral"]),
            _series(path(intent[a], "coarse"), "coarse", COLOURS["coarse"]),
            _series(path(intent[a], "confidence"), "confidence", "#ff7f00"),
        ], 0.0, 1.0) for a in ARMS},
        "3D!arms": {
            "foxglovePanelTitle": "The four arms; tools coloured by the applied MSF",
            "followTf": WORLD, "followMode": "follow-none",
            "cameraState": {"distance": 0.35, "perspective": True, "phi": 55, "thetaOffset": 40, "fovy": 45,
                            "near": 0.001, "far": 100, "target": [0, 0, -0.08], "targetOffset": [0, 0, 0],
                            "targetOrientation": [0, 0, 0, 1]},
            "scene": {"transforms": {"showLabel": True, "axisScale": 0.3, "labelSize": 0.006}},
            "transforms": {f"frame:{a}/{s}": {"visible": True} for a in ARMS for s in SIDES},
            "topics": {
                keys.view(ns, "scene"): {"visible": True},
                **{keys.view(ns, "pose", a, s): {"visible": True, "type": "axis", "axisScale": 0.3,
                                                 "historyLimit": 1}
                   for a in ARMS for s in SIDES},
            },
            "layers": {"grid": {"visible": True, "layerId": "foxglove.Grid", "frameId": WORLD, "size": 0.5,
                                "divisions": 25, "lineWidth": 0.5, "color": "#248eff40",
                                "position": [0, 0, -0.15], "rotation": [0, 0, 0], "order": 1}},
        },
        "Table!health": {"foxglovePanelTitle": "Service health",
                         "topicPath": path(keys.view(ns, "health"), "services")},
        "Plot!steps": _plot("Step time p99 (µs)", [
            _series(path(keys.stats_channel(ns, "feature-extractor", a), "step_us_p99"), f"features {a}")
            for a in ARMS
        ] + [
            _series(path(keys.stats_channel(ns, "intent-estimator", f"{a}-{impl}"), "step_us_p99"), f"intent {a}")
            for a in ARMS
        ] + [_series(path(keys.stats_channel(ns, "msf-arbiter"), "step_us_p99"), "arbiter")]),
    }
    left = _split(_split("Plot!msf", "StateTransitions!labels", "column", 55),
                  _split("Plot!memberships-left", "Plot!memberships-right", "column"), "column", 50)
    right = _split("3D!arms", _split("Table!health", "Plot!steps", "row", 60), "column", 62)
    return {
        "configById": panels,
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1},
        "layout": _split(left, right, "row", 50),
    }


def layout_json(ns: str = "default", impl: str = "fcm") -> str:
    return json.dumps(layout(ns, impl), indent=2, ensure_ascii=False) + "\n"


def write_layout(out: Path, ns: str = "default", impl: str = "fcm") -> None:
    Path(out).write_text(layout_json(ns, impl))


def topics(doc: dict[str, Any]) -> set[str]:
    """Every topic a layout reads (quoted in message paths, or a 3-D panel's topic key)."""
    found: set[str] = set()

    def walk(x: object) -> None:
        if isinstance(x, dict):
            for k, v in x.items():
                if k == "topics" and isinstance(v, dict):
                    found.update(v)
                walk(v)
        elif isinstance(x, list):
            for v in x:
                walk(v)
        elif isinstance(x, str) and x.startswith(keys.ROOT + "/") and "." in x:
            found.add(x.split(".", 1)[0])  # SIMS topics need no quotes (path() above)

    walk(doc["configById"])
    return found


if __name__ == "__main__":
    write_layout(Path(sys.argv[1]) if len(sys.argv) > 1 else SHIPPED)
