"""``sims bench --compare OLD.json``: the change from an earlier bench to this one, in
ratios measured inside each run (the pipeline's p99 over its floors' and peers', the
offline pipeline over the naive one, N pipelines over one), never in absolute times,
since machines (and one machine's hours) differ. ``python -m sims.bench.compare OLD NEW``
compares two files without running anything.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from rich.console import Console
from rich.table import Table


def ratios(result: dict) -> dict[str, float]:
    """Every within-run ratio of a bench.json, by a name that says what it is."""
    out: dict[str, float] = {}
    if "offline" in result:
        out["offline, frames/s over naive"] = result["offline"]["ratio"]
    for e in result.get("live", []):
        where = f"live {e['rate_hz']:g} Hz {e['mode']}"
        for key, label in (("p99_ratio", "zenoh chain"), ("p99_ratio_shaped", "shaped floor"),
                           ("p99_ratio_cyclonedds", "cyclonedds chain"), ("p99_ratio_dora", "dora chain")):
            if key in e:
                out[f"{where}, p99 over {label}"] = e[key]
        for p in result.get("peers", []):
            if p.get("mode") == e["mode"] and p["rate_hz"] == e["rate_hz"] and "p99_us" in p:
                out[f"{where}, {p['system']} chain p99 over zenoh chain"] = round(p["p99_us"] / e["floor_p99_us"], 2)
    one = {s["via"]: s for s in result.get("scale", []) if s["pipelines"] == 1}
    for s in result.get("scale", []):
        base = one.get(s["via"])
        if s["pipelines"] > 1 and base and base.get("p99_us"):
            out[f"scale via {s['via']}, p99 of {s['pipelines']} over 1"] = round(s["p99_us"] / base["p99_us"], 2)
    return out


def losses(result: dict) -> dict[str, int]:
    out = {}
    for e in result.get("live", []):
        out[f"live {e['rate_hz']:g} Hz {e['mode']}, lost"] = e["sent"] - e["received"]
    for s in result.get("scale", []):
        out[f"scale {s['pipelines']} via {s['via']}, lost"] = s["sent"] - s["received"]
    return out


def table(old: dict, new: dict) -> Table:
    t = Table(title=f"change from the bench of {old.get('machine', {}).get('date', '?')} "
                    f"to {new.get('machine', {}).get('date', '?')} (ratios within each run; "
                    "change = now / earlier: below 1 is better, but for offline above 1)")
    for c in ("what", "earlier", "now", "change"):
        t.add_column(c, justify="left" if c == "what" else "right")
    a, b = ratios(old), ratios(new)
    for name in [n for n in b if n in a]:
        change = b[name] / a[name] if a[name] else float("nan")
        t.add_row(name, f"{a[name]}x", f"{b[name]}x", f"{change:.2f}")
    la, lb = losses(old), losses(new)
    for name in [n for n in lb if n in la]:
        t.add_row(name, str(la[name]), str(lb[name]), "" if la[name] == lb[name] else f"{lb[name] - la[name]:+d}")
    for name in [n for n in b if n not in a]:
        t.add_row(name, "", f"{b[name]}x", "new")
    return t


def main(argv: list[str]) -> int:
    old, new = (json.loads(Path(p).read_text()) for p in argv)
    Console(width=170).print(table(old, new))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
