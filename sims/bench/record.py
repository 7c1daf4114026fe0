"""The recorder at 1 kHz for a minute: messages published vs written, file size.

Two runs, each with ``sims record`` as its own process:

- ``synthetic``: this process publishes two-arm kinematics, both arms' features and the
  scale at 1 kHz (4000 messages a second), blocking on congestion, so the count measures
  the recorder alone.
- ``pipeline``: ``sims up --rate-hz 1000`` (bridge on the simulator, the extractors,
  estimators and arbiter), the services' own counts (their stats) against the file.

    .venv/bin/python -m sims.bench.record [--seconds 60] [--only synthetic|pipeline]
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
import time
import uuid
from collections import Counter
from pathlib import Path

import zenoh

from sims import keys
from sims.bridge_dvrk.sim import SimSurgeon
from sims.codec import encode
from sims.config import Settings, load_settings
from sims.messages import Features, Scale, Stats
from sims.recording import RecordingReader
from sims.runtime import Node, free_port

RATE_HZ = 1000


def _start(argv: list[str], endpoint: str, ns: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "sims", *argv, "--connect", endpoint, "--namespace", ns],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _wait_service(node: Node, seen: dict[str, Stats], service: str, timeout: float = 30) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end and not any(s.service == service for s in seen.values()):
        node.serve_until(time.time_ns() + 50_000_000)
    if not any(s.service == service for s in seen.values()):
        raise RuntimeError(f"{service} did not come up")


def _stop(p: subprocess.Popen) -> str:
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=60)
    return (err or "").strip().splitlines()[-1] if (err or "").strip() else ""


def _private_bus() -> tuple[str, str, Settings]:
    endpoint, ns = f"tcp/127.0.0.1:{free_port()}", f"bench{uuid.uuid4().hex[:6]}"
    return endpoint, ns, load_settings(namespace=ns, zenoh={"connect": [endpoint]})


def _start_recorder(node: Node, out: Path, endpoint: str, ns: str, seen: dict[str, Stats]) -> subprocess.Popen:
    """``sims record`` on the bus, once its stats show it is up; ``seen`` keeps every
    service's latest stats."""
    node.subscribe(keys.stats_all(ns), Stats, lambda s: seen.__setitem__(f"{s.service}/{s.instance}", s))
    rec = _start(["record", str(out)], endpoint, ns)
    _wait_service(node, seen, "recorder")
    return rec


def _file_counts(path: Path) -> Counter[str]:
    reader = RecordingReader(path)
    for _ in reader.messages(decode=False):
        pass
    return reader.counts


def synthetic(seconds: float, tmp: Path) -> dict:
    endpoint, ns, settings = _private_bus()
    out = tmp / "synthetic.mcap"
    seen: dict[str, Stats] = {}
    with Node(settings, "bench", "publisher") as node:
        rec = _start_recorder(node, out, endpoint, ns, seen)
        node.serve_until(time.time_ns() + 300_000_000)
        ks = [keys.kinematics(ns), keys.msf(ns), keys.features(ns, "left"), keys.features(ns, "right")]
        assert node.session is not None
        pubs = [node.session.declare_publisher(k, express=True, congestion_control=zenoh.CongestionControl.BLOCK)
                for k in ks]
        sim = SimSurgeon(seed=1, rate_hz=RATE_HZ)
        published: Counter[str] = Counter()
        start = time.time_ns()
        for seq in range(int(seconds * RATE_HZ)):
            due = start + seq * 1_000_000
            frame = sim.step(0.3, seq, due)
            h = frame.header
            payloads = [encode(frame), encode(Scale(header=h, msf=0.3, msf_left=0.3, msf_right=0.3)),
                        encode(Features(header=h, arm="left", f1=0.1, f2=0.2, f3=0.3)),
                        encode(Features(header=h, arm="right", f1=0.1, f2=0.2, f3=0.3))]
            wait = (due - time.time_ns()) * 1e-9
            if wait > 0:
                time.sleep(wait)
            for key, pub, payload in zip(ks, pubs, payloads):
                pub.put(payload)
                published[key] += 1
        elapsed = (time.time_ns() - start) * 1e-9
        node.serve_until(time.time_ns() + 500_000_000)
        for pub in pubs:
            pub.undeclare()
        line = _stop(rec)
    written = _file_counts(out)
    return {
        "published": sum(published.values()),
        "written": sum(written[k] for k in ks),
        "per_key": {k: [published[k], written[k]] for k in ks},
        "publish_seconds": round(elapsed, 2),
        "file_mb": round(out.stat().st_size / 1e6, 2),
        "recorder": line,
    }


def pipeline(seconds: float, tmp: Path) -> dict:
    endpoint, ns, settings = _private_bus()
    out = tmp / "pipeline.mcap"
    seen: dict[str, Stats] = {}
    with Node(settings, "bench", "watch") as node:
        rec = _start_recorder(node, out, endpoint, ns, seen)
        up = _start(["up", "--rate-hz", str(RATE_HZ), "--no-trainer", "--duration", str(seconds)], endpoint, ns)
        up.wait(timeout=seconds + 60)
        node.serve_until(time.time_ns() + 1_500_000_000)  # the services' last stats
        line = _stop(rec)
    written = _file_counts(out)
    by_service = {name: s.published for name, s in seen.items() if s.service not in ("recorder", "bench")}
    data_written = sum(n for k, n in written.items() if "/stats/" not in k)
    return {
        "published_by_services": sum(by_service.values()),
        "written_excluding_stats": data_written,
        "per_service": by_service,  # from each service's last stats: up to a second before it stopped
        "written_per_key": dict(written),
        "dropped": {name: dict(s.dropped) for name, s in seen.items() if s.dropped},
        "file_mb": round(out.stat().st_size / 1e6, 2),
        "recorder": line,
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--only", choices=("synthetic", "pipeline"))
    args = ap.parse_args()
    result = {}
    with tempfile.TemporaryDirectory() as tmp:
        if args.only in (None, "synthetic"):
            result["synthetic"] = synthetic(args.seconds, Path(tmp))
        if args.only in (None, "pipeline"):
            result["pipeline"] = pipeline(args.seconds, Path(tmp))
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
