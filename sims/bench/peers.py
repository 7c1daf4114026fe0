"""The peers: the floor's bare relay chain (source, 3 relays, sink: 4 hops, no decoding,
no work) on the systems a lab would build this pipeline on instead of Zenoh, measured
in the same run as the pipeline and the floors, with the same frames (the same encoded
bytes, stamped as they are sent) and the same warm-up.

- ``cyclonedds``: Eclipse Cyclone DDS's Python binding, the DDS under ROS 2 (the stand-in
  for an rclpy pipeline): reliable QoS, keep-all history, loopback only (no multicast,
  the peer named), a domain of its own per run. Each relay takes a sample and writes
  it on from a thread of its own woken by a waitset, on a participant of its own (as
  processes, or the three in one process); the source is a process of its own and the
  sink a listener in the bench's process (see :func:`cyclone` and :func:`cyclone_relays`
  for why not otherwise).
- ``dora``: a dora-rs dataflow of Python nodes (``dora run``, no coordinator), source,
  3 relays, sink; every input with a queue of 1,000 (dora's default of 10 drops the
  oldest silently). dora's nodes are processes; there is no one-process variant.

``missing(system)`` says why a peer cannot run here (its package not installed), so
that the bench records the reason instead of the figure.
"""

from __future__ import annotations

import itertools
import json
import os
import select
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from importlib.util import find_spec
from pathlib import Path

from sims.bench import live
from sims.runtime import stop_processes

SYSTEMS = ("cyclonedds", "dora")
RELAYS = live.HOPS - 1
PROBE = b"probe"
DORA_QUEUE = 1000

# Loopback only: no multicast (discovery by the one peer named), participants indexed
# automatically so that several processes share the host's unicast ports.
CYCLONE_URI = (
    "<CycloneDDS><Domain id='any'><General><Interfaces><NetworkInterface address='127.0.0.1'/></Interfaces>"
    "<AllowMulticast>false</AllowMulticast></General><Discovery><ParticipantIndex>auto</ParticipantIndex>"
    "<MaxAutoParticipantIndex>40</MaxAutoParticipantIndex><Peers><Peer address='127.0.0.1'/></Peers>"
    "</Discovery></Domain></CycloneDDS>"
)


def missing(system: str) -> str | None:
    """Why ``system`` cannot run here, or None."""
    if system == "cyclonedds":
        return (None if find_spec("cyclonedds")
                else "the Python package cyclonedds is not installed (pip install 'sims[bench]')")
    if system == "dora":
        if not find_spec("dora"):
            return "the Python package dora-rs is not installed (pip install 'sims[bench]')"
        return None if _dora_cli() else "the dora command (Python package dora-rs-cli) is not installed"
    raise ValueError(f"not a peer: {system!r} (one of {', '.join(SYSTEMS)})")


def _dora_cli() -> str | None:
    here = Path(sys.executable).parent / "dora"
    return str(here) if here.exists() else shutil.which("dora")


def _domain(port: int) -> int:
    return port % 200 + 1  # a domain of its own per run (0 is ROS 2's default)


# -- Cyclone DDS ---------------------------------------------------------------------

def _cyclone():  # noqa: ANN202 - the binding, imported only when a Cyclone peer runs
    os.environ["CYCLONEDDS_URI"] = CYCLONE_URI
    from cyclonedds.core import Listener, Policy, Qos
    from cyclonedds.domain import DomainParticipant
    from cyclonedds.idl import IdlStruct
    from cyclonedds.idl.types import sequence, uint8
    from cyclonedds.pub import DataWriter
    from cyclonedds.sub import DataReader
    from cyclonedds.topic import Topic
    from cyclonedds.util import duration

    # built so, not with a class statement: this module's annotations are strings, which
    # the binding resolves as names of this module
    # (cyclonedds' sequence is subscripted at run time; its own types say it cannot be)
    fields = {"data": sequence[uint8]}  # type: ignore[misc]
    Blob: type = dataclass(type("Blob", (IdlStruct,), {"__annotations__": fields}, typename="sims_bench::Blob"))

    # a writer blocks (reliable, keep-all) while its readers are behind: as long as 10 s
    # before it fails, so that a slow moment on a shared machine delays, not ends, a run
    qos = Qos(Policy.Reliability.Reliable(duration(seconds=10)), Policy.History.KeepAll,
              Policy.Durability.Volatile)
    return DomainParticipant, Topic, DataReader, DataWriter, Listener, Blob, qos


def cyclone_relays(domain: int, hops: list[str], stop: threading.Event) -> list:
    """A relay for each consecutive pair of ``hops`` (topic names): take every sample and
    write it on, each relay on a participant and a thread of its own that waits on a
    waitset (as an rclpy executor takes on a thread of its own, never on DDS's).

    Not from a listener on Cyclone's receive thread: the binding's ``write`` holds the
    interpreter lock while a reliable writer is throttled waiting for acks, and from the
    receive thread it also holds the one thread that would process them. As processes
    at 1 kHz on the loaded machine that stalled a chain (984 of 4,000 frames arrived,
    the relays idle); from a thread the receive thread never waits for Python."""
    DomainParticipant, Topic, DataReader, DataWriter, _, Blob, qos = _cyclone()
    from cyclonedds.core import InstanceState, ReadCondition, SampleState, ViewState, WaitSet
    from cyclonedds.util import duration

    keep: list = []
    for a, b in itertools.pairwise(hops):
        dp = DomainParticipant(domain)
        writer = DataWriter(dp, Topic(dp, b, Blob, qos=qos), qos=qos)
        reader = DataReader(dp, Topic(dp, a, Blob, qos=qos), qos=qos)
        ready = ReadCondition(reader, SampleState.NotRead | ViewState.Any | InstanceState.Any)
        waitset = WaitSet(dp)
        waitset.attach(ready)

        def pump(reader=reader, writer=writer, waitset=waitset) -> None:  # noqa: ANN001 - Cyclone's, imported only for a Cyclone peer
            while not stop.is_set():
                waitset.wait(duration(milliseconds=200))  # the lock released while it waits
                for s in reader.take(N=64):
                    if isinstance(s, Blob):  # not an instance's end (a writer gone)
                        writer.write(s)

        keep += [dp, writer, reader, ready, waitset, threading.Thread(target=pump, daemon=True)]
        keep[-1].start()
    return keep


def cyclone(mode: str, rate_hz: float, seconds: float, port: int) -> live.Result:
    """The chain on Cyclone DDS: the relays as processes (``processes``) or all in one
    (``in_process``); this process the sink, the source a process of its own.

    Why the source is not in this process (as it is for the zenoh floor): the binding's
    ``write`` holds the interpreter lock while a reliable writer waits for acks (Cyclone
    throttles a writer once its unacknowledged samples pass the write-history cache's
    high-water mark), and the sink's listener needs that lock on Cyclone's receive
    thread, which is the thread that would process those acks. Once the writer was
    throttled the process deadlocked until the write timed out (py-spy: the main thread
    in ``throttle_writer`` under ``ddspy_write``, the receive thread in the listener
    waiting for the lock): at 1 kHz with the relays in one process that happened in
    every run, after about 1,700 frames (as processes, so far, it did not). Apart, the
    source's writes never block the sink's receive thread; the sink still stamps on
    Cyclone's own thread. (That gives the Cyclone chain one interpreter lock fewer to
    share than the zenoh floor's source and sink: if anything, a stricter peer.)"""
    domain = _domain(port)
    hops = [f"sims_bench_{port}_hop{i}" for i in range(live.HOPS)]
    DomainParticipant, Topic, DataReader, _, Listener, Blob, qos = _cyclone()
    argv = [sys.executable, "-m", "sims.bench.peers", "cyclone-relay", str(domain)]
    if mode == "processes":
        argvs = {f"cyclonedds relay {i + 1}": [*argv, hops[i], hops[i + 1]] for i in range(RELAYS)}
    else:
        argvs = {"cyclonedds relays, one process": [*argv, *hops]}
    env = {**os.environ, "CYCLONEDDS_URI": CYCLONE_URI}
    procs = [subprocess.Popen(a, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env) for a in argvs.values()]
    pids = json.dumps({name: p.pid for name, p in zip(argvs, procs)})
    source = subprocess.Popen([sys.executable, "-m", "sims.bench.peers", "cyclone-source", str(domain), hops[0],
                               str(rate_hz), str(seconds), pids],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env=env,
                              text=True)
    try:
        dp = DomainParticipant(domain)
        got: list[tuple[int, bytes]] = []
        arrived = threading.Event()

        def on_data(reader) -> None:  # noqa: ANN001 - stamped on Cyclone's thread as it arrives
            for s in reader.take(N=64):
                if isinstance(s, Blob):
                    got.append((time.time_ns(), bytes(s.data)))
            arrived.set()

        sink = DataReader(dp, Topic(dp, hops[-1], Blob, qos=qos), qos=qos, listener=Listener(on_data_available=on_data))
        # the source probes until one has gone all the way (every hop matched), then runs
        if not arrived.wait(60):
            raise RuntimeError("the Cyclone DDS relays did not come up")
        assert source.stdin is not None
        source.stdin.write("go\n")
        source.stdin.flush()
        try:
            out, _ = source.communicate(timeout=30 + 2 * (seconds + live.WARMUP_S))
        except subprocess.TimeoutExpired as e:
            raise RuntimeError("the Cyclone DDS source did not finish") from e
        if source.returncode != 0:
            raise RuntimeError(f"the Cyclone DDS source failed (exit {source.returncode}): {out.strip()[-300:]}")
        ran = json.loads(out.strip().splitlines()[-1])
        time.sleep(0.5)
        latencies, received = live.collect(list(got), int(live.WARMUP_S * rate_hz))
        del sink
        return live.Result(rate_hz, mode, latencies, ran["sent"], received, ran["cpu"])
    finally:
        stop_processes([source, *procs])


def _cyclone_source(domain: int, topic: str, rate_hz: float, seconds: float, pids: dict[str, int]) -> None:
    """The source of the Cyclone chain: probes every 0.1 s until told to go (a line on
    stdin), then the frames (live.drive); prints what was sent and the relays' CPU."""
    DomainParticipant, Topic, _, DataWriter, _, Blob, qos = _cyclone()
    dp = DomainParticipant(domain)
    writer = DataWriter(dp, Topic(dp, topic, Blob, qos=qos), qos=qos)
    while not select.select([sys.stdin], [], [], 0.1)[0]:
        writer.write(Blob(PROBE))
    sys.stdin.readline()
    time.sleep(0.5)
    sent, cpu = live.drive(lambda payload: writer.write(Blob(payload)), rate_hz, seconds, pids)
    print(json.dumps({"sent": sent, "cpu": cpu}), flush=True)
    time.sleep(0.5)  # the last frames acknowledged before the writer goes


# -- dora-rs -------------------------------------------------------------------------

def dataflow(directory: Path, rate_hz: float, seconds: float) -> Path:
    """The dataflow file: source -> relay1 -> relay2 -> relay3 -> sink, Python nodes of
    this module, every input with a queue of DORA_QUEUE."""
    def node(nid: str, role: str, inputs: dict[str, str]) -> dict[str, object]:
        n: dict[str, object] = {"id": nid, "path": sys.executable,
             "args": f"-m sims.bench.peers dora-{role} {directory} {rate_hz} {seconds}"}
        if inputs:
            n["inputs"] = {k: {"source": v, "queue_size": DORA_QUEUE} for k, v in inputs.items()}
        if role != "sink":
            n["outputs"] = ["out"]
        return n

    chain = ["source", *(f"relay{i + 1}" for i in range(RELAYS))]
    nodes = [node("source", "source", {})]
    nodes += [node(f"relay{i + 1}", "relay", {"in": f"{chain[i]}/out"}) for i in range(RELAYS)]
    nodes.append(node("sink", "sink", {"in": f"{chain[-1]}/out"}))
    path = directory / "dataflow.yml"
    path.write_text(json.dumps({"nodes": nodes}, indent=1))  # JSON is YAML
    return path


def dora(rate_hz: float, seconds: float, port: int) -> live.Result:
    with tempfile.TemporaryDirectory(prefix="sims-bench-dora-") as d:
        directory = Path(d)
        flow = dataflow(directory, rate_hz, seconds)
        try:
            cli = _dora_cli()
            if cli is None:
                raise RuntimeError("the dora command (Python package dora-rs-cli) is not installed")
            subprocess.run([cli, "run", str(flow)], cwd=d, stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL, timeout=60 + 3 * (seconds + live.WARMUP_S), check=False)
        except subprocess.TimeoutExpired as e:
            raise RuntimeError("the dora dataflow did not finish") from e
        try:
            src = json.loads((directory / "source.json").read_text())
            sink = json.loads((directory / "sink.json").read_text())
        except FileNotFoundError as e:
            raise RuntimeError(f"the dora dataflow did not run: {e.filename} missing") from e
    return live.Result(rate_hz, "processes", sink["latency_us"], src["sent"], sink["received"], src["cpu"])


def _dora_source(directory: Path, rate_hz: float, seconds: float) -> None:
    import pyarrow as pa
    from dora import Node

    node = Node()
    end = time.monotonic() + 30
    while len(list(directory.glob("relay*.pid"))) < RELAYS or not (directory / "sink.pid").exists():
        if time.monotonic() > end:
            raise RuntimeError("the dora relays did not start")
        time.sleep(0.05)
    time.sleep(0.5)
    pids = {f"dora relay {i + 1}": int(p.read_text()) for i, p in enumerate(sorted(directory.glob("relay*.pid")))}
    sent, cpu = live.drive(lambda payload: node.send_output("out", pa.array(memoryview(payload), type=pa.uint8())),
                           rate_hz, seconds, pids)
    (directory / "source.json").write_text(json.dumps({"sent": sent, "cpu": cpu}))
    time.sleep(0.5)
    node.send_output("out", pa.array(memoryview(b"end"), type=pa.uint8()))


def _dora_relay(directory: Path) -> None:
    from dora import Node

    node = Node()
    (directory / f"relay{os.getpid()}.pid").write_text(str(os.getpid()))
    for event in node:
        if event["type"] == "INPUT":
            node.send_output("out", event["value"])
        elif event["type"] == "STOP":
            break


def _dora_sink(directory: Path, rate_hz: float) -> None:
    from dora import Node

    node = Node()
    (directory / "sink.pid").write_text(str(os.getpid()))
    got: list[tuple[int, bytes]] = []
    for event in node:
        if event["type"] == "INPUT":
            t = time.time_ns()
            payload = event["value"].to_numpy(zero_copy_only=False).tobytes()
            if payload == b"end":
                break
            got.append((t, payload))
        elif event["type"] == "STOP":
            break
    latencies, received = live.collect(got, int(live.WARMUP_S * rate_hz))
    (directory / "sink.json").write_text(json.dumps({"latency_us": latencies, "received": received}))


def run(system: str, mode: str, rate_hz: float, seconds: float, port: int) -> live.Result:
    if system == "cyclonedds":
        return cyclone(mode, rate_hz, seconds, port)
    if system == "dora":
        return dora(rate_hz, seconds, port)
    raise ValueError(f"not a peer: {system!r}")


def main(argv: list[str]) -> None:
    role, *rest = argv
    if role == "cyclone-relay":
        stop = threading.Event()
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
        signal.signal(signal.SIGINT, lambda *_: stop.set())
        keep = cyclone_relays(int(rest[0]), rest[1:], stop)
        stop.wait()
        del keep
    elif role == "cyclone-source":
        _cyclone_source(int(rest[0]), rest[1], float(rest[2]), float(rest[3]), json.loads(rest[4]))
    elif role == "dora-source":
        _dora_source(Path(rest[0]), float(rest[1]), float(rest[2]))
    elif role == "dora-relay":
        _dora_relay(Path(rest[0]))
    elif role == "dora-sink":
        _dora_sink(Path(rest[0]), float(rest[1]))
    else:
        raise SystemExit(f"not a role: {role!r}")


if __name__ == "__main__":
    main(sys.argv[1:])
