"""Bad values and damaged files: every command that reads a file answers a bad one with
one line and a non-zero exit (or, for a recording cut short, what it could read and
one warning), never a traceback; damaged MCAP recordings give what can be read and say
how much; recordings are never overwritten without --force."""

from __future__ import annotations

import logging
import os
import random
import signal
import struct

import msgpack
import pytest
from mcap.reader import make_reader

from sims import cli, keys
from sims.bridge_dvrk.replay import read_frames
from sims.codec import encode
from sims.errors import InputError
from sims.importer import read_kin
from sims.recording import RecordingReader, RecordingWriter
from sims.runtime import free_port
from tests.conftest import run_cli
from tests.test_recording import NS, sim_frames, write_session

DEPTH = 100_000  # deeper than any parser's recursion limit


def jigsaws_text(frames: int = 40) -> str:
    rng = random.Random(3)
    rows = []
    for _ in range(frames):
        row = []
        for _block in range(4):
            row += [rng.uniform(-0.1, 0.1) for _ in range(3)] + [1, 0, 0, 0, 1, 0, 0, 0, 1]
            row += [rng.uniform(-0.05, 0.05) for _ in range(6)] + [0.3]
        rows.append(" ".join(f"{x:.6f}" for x in row))
    return "\n".join(rows) + "\n"


def kinematics_variants(good_kin: bytes, good_mcap: bytes) -> dict[str, bytes]:
    """Bad versions of every kinematics input format, by name (the suffix picks the reader)."""
    rnd = random.Random(7).randbytes
    text = jigsaws_text().encode()
    nested_msgpack = b"\x91" * DEPTH + b"\xc0"  # arrays of one array of ... nil
    return {
        "empty.txt": b"", "empty.kin": b"", "empty.mcap": b"",
        "binary.txt": rnd(4096), "binary.kin": rnd(4096), "binary.mcap": rnd(4096),
        "magic-then-binary.mcap": b"\x89MCAP0\r\n" + rnd(4096),
        "nonutf8.txt": text[:300] + b"\xff\xfe\x80" + text[300:],
        "nonutf8.kin": b"\xa4\xff\xfe\x80\x81" * 10,  # msgpack strings that are not UTF-8
        "truncated.txt": text[: len(text) // 2],
        "truncated.kin": good_kin[: len(good_kin) // 2 + 7],
        "truncated.mcap": good_mcap[: len(good_mcap) // 2],
        "header-only.mcap": good_mcap[:40],
        "nested.txt": b"[" * DEPTH + b"]" * DEPTH,
        "nested.kin": nested_msgpack,
        "nan.txt": (" ".join(["nan"] * 76) + "\n").encode(),
        "nan.kin": msgpack.packb({"header": {"seq": 0, "stamp_ns": 0, "schema_version": 1}, "left": float("nan")}),
        "huge.txt": (" ".join(["1e400"] * 76) + "\n").encode(),
        "huge-line.txt": b"1" * 3_000_000,
        "huge.kin": b"\xdb\xff\xff\xff\xff",  # a str that claims 4 GB
        "huge.mcap": b"\x89MCAP0\r\n" + b"\x01" + struct.pack("<Q", 2**63) + b"x" * 64,
    }


def json_variants() -> dict[str, bytes]:
    """Bad model or settings files."""
    return {
        "empty.json": b"",
        "binary.json": random.Random(8).randbytes(2048),
        "nonutf8.json": b'{"version": 1, "m": "\xff\xfe"}',
        "truncated.json": b'{"version": 1, "m": 2.0, "weights": [1, 1',
        "nested.json": b"[" * DEPTH + b"]" * DEPTH,
        "nan.json": b'{"version": 1, "m": NaN, "weights": [1, 1, 1], '
                    b'"centers": {"f1": [0.1, 0.5, 0.9], "f2": [0.1, 0.5, 0.9], "f3": [0.1, 0.5, 0.9]}}',
        "huge-int.json": b'{"version": 1' + b"0" * 5000 + b'}',
        "huge.json": b'{"version": 1e999, "m": 1e999, "weights": [1e999, 1, 1], '
                     b'"centers": {"f1": [0.1, 0.5, 0.9], "f2": [0.1, 0.5, 0.9], "f3": [0.1, 0.5, 0.9]}}',
    }


def toml_variants() -> dict[str, bytes]:
    return {
        "empty.toml": b"",  # empty settings are the defaults: fine
        "binary.toml": random.Random(9).randbytes(2048),
        "nonutf8.toml": b'namespace = "\xff\xfe"\n',
        "truncated.toml": b'msf_max = 0.4\nweights = [1, 1',
        "nested.toml": b"weights = " + b"[" * DEPTH + b"]" * DEPTH + b"\n",
        "nan.toml": b"msf_max = nan\n",
        "huge.toml": b"rate_hz = 1e999\n",
    }


def outcome(argv: list[str], capsys, caplog) -> tuple[int, list[str]]:
    """Run the CLI in this process; its return code and every line it wrote to stderr
    (warnings on the ``sims`` logger included). An exception that escapes is a bug: it
    comes back as a line starting with "Traceback"."""
    caplog.clear()
    capsys.readouterr()
    escaped = []
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}  # commands install their own
    with caplog.at_level(logging.WARNING):
        try:
            rc = cli.main(argv)
        except SystemExit as exc:  # argparse
            rc = exc.code if isinstance(exc.code, int) else 2
        except BaseException as exc:  # noqa: BLE001 - that is what the test looks for
            rc, escaped = -1, [f"Traceback: {type(exc).__name__}: {str(exc)[:200]}"]
        finally:
            for s, h in handlers.items():
                signal.signal(s, h)
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    lines += [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    return rc, lines + escaped


def problem(argv: list[str], rc: int, lines: list[str], may_succeed: bool) -> str | None:
    """What is wrong with how the CLI answered a bad input, if anything."""
    where = f"sims {' '.join(argv)}"
    if any("Traceback" in line for line in lines):
        return f"{where}: {lines}"
    if may_succeed:
        # a recording cut short: what it held and one warning that says so (and, if
        # what it held is not enough for the command, one error)
        errors = [line for line in lines if line.startswith("sims: error: ")]
        if len(lines) > 2 or len(errors) != (rc != 0) or rc not in (0, 2):
            return f"{where}: exit {rc}: {lines}"
        return None
    if rc == 0:
        return f"{where}: accepted a bad file: {lines}"
    if rc != 2 or len(lines) != 1 or not lines[0].startswith("sims: error: "):
        return f"{where}: exit {rc}: {lines}"
    return None


def assert_one_line(argv: list[str], rc: int, lines: list[str], may_succeed: bool) -> None:
    bad = problem(argv, rc, lines, may_succeed)
    assert bad is None, bad


@pytest.fixture
def good(tmp_path):
    frames = sim_frames(3.0)
    kin = tmp_path / "good.kin"  # the retired format: what sims sim wrote before MCAP
    kin.write_bytes(b"".join(encode(f) for f in frames))
    mcap = tmp_path / "good.mcap"
    write_session(mcap, frames, chunk_size=16 * 1024)
    txt = tmp_path / "good.txt"
    txt.write_text(jigsaws_text())
    return {"kin": kin, "mcap": mcap, "txt": txt}


def test_every_file_reading_command_answers_a_bad_file_with_one_line(tmp_path, good, capsys, caplog) -> None:
    bad = tmp_path / "bad"
    bad.mkdir()
    out = tmp_path / "out"
    out.mkdir()
    bus = ["--connect", f"tcp/127.0.0.1:{free_port()}", "--namespace", f"fz{os.getpid()}"]
    profiles = ["--set", f"profiles_dir={tmp_path / 'profiles'}"]
    checked = 0
    problems: list[str] = []

    def check(argv: list[str], may_succeed: bool) -> None:
        nonlocal checked
        rc, lines = outcome(argv, capsys, caplog)
        bad = problem(argv, rc, lines, may_succeed)
        if bad:
            problems.append(bad)
        checked += 1

    for name, data in kinematics_variants(good["kin"].read_bytes(), good["mcap"].read_bytes()).items():
        path = bad / name
        path.write_bytes(data)
        cut = name.startswith("truncated")  # a recording cut short gives what it holds
        commands = [
            ["offline", str(path), "--out", str(out / f"{name}.csv")],
            ["train", str(path), "--user", "fuzz", *profiles],
            ["report", str(path), "--out", str(out / f"report-{name}")],
        ]
        if name.endswith(".txt"):
            commands.append(["import", "jigsaws", str(path), "--out", str(out / f"import-{name}")])
        if name.endswith(".kin"):  # every other command refuses a .kin in one line; this one reads it
            commands.append(["import", "kin", str(path), "--out", str(out / f"import-{name}")])
        if name.endswith(".mcap"):
            commands.append(["replay", str(path), "--as-fast-as-possible", *bus])
            commands.append(["recover", str(path), str(out / f"recovered-{name}")])
        if not cut:  # the bridge reads its whole input before it goes live
            commands.append(["run", "bridge", "--source", "replay", "--input", str(path), *bus])
        for argv in commands:
            # train may find too little in what a cut file holds: an error is fine there too
            reads = ("import",) if name.endswith(".kin") else ("offline", "report", "replay", "train", "recover")
            check(argv, may_succeed=cut and argv[0] in reads)
    for name, data in json_variants().items():
        path = bad / name
        path.write_bytes(data)
        check(["offline", str(good["txt"]), "--out", str(out / "m.csv"), "--model", str(path)], False)
        check(["config", "show", "--config", str(path)], name == "empty.json")  # no settings: the defaults
        user = tmp_path / "users" / name / "fz"  # a user's profile holding a bad model
        user.mkdir(parents=True)
        (user / "both-v0001.json").write_bytes(data)
        check(["offline", str(good["txt"]), "--out", str(out / "u.csv"), "--set", "user=fz",
               "--set", f"profiles_dir={user.parent}"], False)
    for name, data in json_variants().items():  # a zenoh config file is JSON5
        path = bad / f"{name}5"
        path.write_bytes(data)
        check(["health", "msf-arbiter", "--timeout", "0.2", "--zenoh-config", str(path), *bus], False)
    for name, data in toml_variants().items():
        path = bad / name
        path.write_bytes(data)
        for argv in (["config", "show", "--config", str(path)],
                     ["study", "--out", str(out / "study"), "--study-config", str(path), "--participants", "1"]):
            if argv[0] == "study" and name == "empty.toml":
                continue  # an empty study config is the shipped study: it would run
            check(argv, may_succeed=name == "empty.toml")
    assert not problems, "\n".join(problems)
    assert checked > 60


@pytest.mark.parametrize("argv, needle", [
    (["sim", "--duration", "nan", "--out", "{tmp}/x.kin"], "duration"),
    (["sim", "--duration", "-1", "--out", "{tmp}/x.kin"], "duration"),
    (["calibrate", "--user", "u", "--duration", "nan", "--set", "profiles_dir={tmp}", "{bus}"], "duration"),
    (["health", "msf-arbiter", "--timeout", "-1", "{bus}"], "timeout"),
    (["health", "msf-arbiter", "--timeout", "nan", "{bus}"], "timeout"),
    (["topics", "hz", "kinematics", "--duration", "inf", "{bus}"], "duration"),
    (["topics", "echo", "kinematics", "--count", "0", "{bus}"], "count"),
    (["bench", "--runs", "0", "--out", "{tmp}/b.json"], "runs"),
    (["replay", "{tmp}/x.mcap", "--rate", "nan"], "rate"),
    (["report", "{good}", "--out", "{tmp}/r", "--max-gap", "0"], "max-gap"),
    (["report", "{good}", "--out", "{tmp}/r", "--max-gap", "nan"], "max-gap"),
])
def test_bad_numbers_on_the_command_line_are_one_line(tmp_path, good, capsys, caplog, argv, needle) -> None:
    bus = f"--connect tcp/127.0.0.1:{free_port()} --namespace n{os.getpid()}"  # never the default bus
    argv = [w for a in argv for w in a.format(tmp=tmp_path, good=good["mcap"], bus=bus).split()]
    rc, lines = outcome(argv, capsys, caplog)
    assert_one_line(argv, rc, lines, may_succeed=False)
    assert needle in lines[0], lines


def test_report_on_one_frame(tmp_path, capsys, caplog) -> None:
    one = tmp_path / "one.mcap"
    write_session(one, sim_frames(3.0)[:1])
    rc, lines = outcome(["report", str(one), "--out", str(tmp_path / "r")], capsys, caplog)
    assert_one_line(["report"], rc, lines, may_succeed=False)
    assert "one kinematics frame" in lines[0] or "frames" in lines[0], lines


def test_a_truncated_kin_does_not_import_silently(tmp_path, caplog) -> None:
    frames = sim_frames(2.0)
    kin = tmp_path / "r.kin"
    kin.write_bytes(b"".join(encode(f) for f in frames))
    data = kin.read_bytes()
    cut = tmp_path / "cut.kin"
    cut.write_bytes(data[: len(data) // 2 + 7])
    with caplog.at_level(logging.WARNING, logger="sims"):
        got = read_kin(cut)
    assert 0 < len(got) < len(frames) and got == frames[: len(got)]
    assert [m for m in caplog.messages if f"truncated after {len(got)} frames" in m], caplog.messages
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="sims"):
        assert read_kin(kin) == frames  # a whole file: no warning
    assert not caplog.messages


def test_a_kin_is_refused_in_one_line_by_every_reader_and_imported_as_the_same_frames(tmp_path, capsys,
                                                                                      caplog) -> None:
    frames = sim_frames(2.0)
    kin = tmp_path / "old.kin"
    kin.write_bytes(b"".join(encode(f) for f in frames))
    bus = ["--connect", f"tcp/127.0.0.1:{free_port()}", "--namespace", f"kin{os.getpid()}"]
    for argv in (["offline", str(kin), "--out", str(tmp_path / "o.csv")], ["report", str(kin), "--out", str(tmp_path)],
                 ["replay", str(kin), *bus], ["train", str(kin), "--user", "u"],
                 ["run", "bridge", "--source", "replay", "--input", str(kin), *bus],
                 ["sim", "--duration", "1", "--out", str(tmp_path / "new.kin")]):
        rc, lines = outcome(argv, capsys, caplog)
        assert_one_line(argv, rc, lines, may_succeed=False)
        assert "retired" in lines[0] and ("sims import kin" in lines[0] or ".mcap" in lines[0]), lines
    argv = ["import", "kin", str(kin), "--out", str(tmp_path / "imported")]
    assert outcome(argv, capsys, caplog)[0] == 0
    assert read_frames(tmp_path / "imported" / "old.mcap") == frames


def test_a_corrupt_first_chunk_loses_only_that_chunk(tmp_path, caplog) -> None:
    """The channels are in the first chunk and again in the summary at the end: the
    summary's channels let every later chunk be read."""
    frames = sim_frames(4.0)
    path = tmp_path / "s.mcap"
    write_session(path, frames, chunk_size=16 * 1024)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    total = summary.statistics.message_count
    first = chunks[0]
    data = bytearray(path.read_bytes())
    data[first.chunk_start_offset + first.chunk_length // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    r = RecordingReader(path)
    got = list(r.messages())
    assert len(got) >= total * 0.8, (len(got), total)  # one chunk of many lost, not three quarters
    kin = [m.message for m in got if m.topic == keys.kinematics(NS)]
    assert kin[-1] == frames[-1]
    assert any(f"recovered {len(got)} of {total} messages" in w for w in r.warnings), r.warnings


def test_a_recording_cut_by_kill_has_no_index_and_reads_with_a_count(tmp_path) -> None:
    frames = sim_frames(3.0)
    path = tmp_path / "s.mcap"
    write_session(path, frames, chunk_size=16 * 1024)
    data = path.read_bytes()
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    last = max(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    # what kill -9 leaves: every chunk written so far, no summary, no footer
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: last.chunk_start_offset + last.chunk_length + 10])
    r = RecordingReader(cut)
    got = list(r.messages())
    assert len(got) > 0.9 * summary.statistics.message_count
    assert not r.complete
    assert any(f"recovered {len(got)} messages" in w and "no index" in w for w in r.warnings), r.warnings


def test_sims_recover_makes_a_cut_recording_readable_by_any_mcap_reader(tmp_path, capsys, caplog) -> None:
    frames = sim_frames(3.0)
    path = tmp_path / "s.mcap"
    write_session(path, frames, chunk_size=16 * 1024)
    data = path.read_bytes()
    with open(path, "rb") as f:
        chunks = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    cut = tmp_path / "cut.mcap"  # kill -9 in the middle of the third chunk
    cut.write_bytes(data[: chunks[2].chunk_start_offset + chunks[2].chunk_length // 2])
    with open(cut, "rb") as f, pytest.raises(Exception):  # noqa: B017 - whatever mcap's seeking reader raises
        list(make_reader(f).iter_messages())
    out = tmp_path / "fixed.mcap"
    rc, lines = outcome(["recover", str(cut), str(out)], capsys, caplog)
    assert rc == 0 and len(lines) == 2 and "recovered" in lines[-1], lines
    expected = [(m.topic, m.log_time_ns, m.message) for m in RecordingReader(cut).messages(decode=False)]
    with open(out, "rb") as f:
        reader = make_reader(f)
        got = [(c.topic, m.log_time, m.data) for _, c, m in reader.iter_messages(log_time_order=False)]
        assert reader.get_summary().statistics.message_count == len(got)
    assert got == expected and len(got) > 0
    again = RecordingReader(out)
    kin = [r.message for r in again.messages() if r.topic == keys.kinematics(NS)]
    assert again.complete and not again.warnings and kin == frames[: len(kin)]
    assert again.metadata["sims.recovered"]["recovered"] == str(len(got))
    rc, lines = outcome(["recover", str(cut), str(out)], capsys, caplog)
    assert rc == 2 and "never overwritten" in lines[-1], lines


def test_recordings_are_never_overwritten_without_force(tmp_path, good, capsys, caplog) -> None:
    txt = tmp_path / "trial.txt"
    txt.write_text(jigsaws_text())
    out = tmp_path / "rec"
    argv = ["import", "jigsaws", str(txt), "--out", str(out)]
    assert outcome(argv, capsys, caplog)[0] == 0
    target = out / "trial.mcap"
    before = target.read_bytes()
    txt.write_text(jigsaws_text(20))
    rc, lines = outcome(argv, capsys, caplog)
    assert_one_line(argv, rc, lines, may_succeed=False)
    assert "exists" in lines[0] and "--force" in lines[0]
    assert target.read_bytes() == before
    assert outcome([*argv, "--force"], capsys, caplog)[0] == 0
    assert len(read_frames(target)) == 20
    # sims sim's recording and the writer itself
    kin = tmp_path / "s.mcap"
    kin.write_bytes(b"keep")
    argv = ["sim", "--duration", "0.5", "--out", str(kin)]
    rc, lines = outcome(argv, capsys, caplog)
    assert_one_line(argv, rc, lines, may_succeed=False)
    assert kin.read_bytes() == b"keep"
    assert outcome([*argv, "--force"], capsys, caplog)[0] == 0 and len(read_frames(kin)) == 30
    with pytest.raises(InputError, match="exists"):
        RecordingWriter(good["mcap"], NS)
    # sims demo's --record, before anything starts
    argv = ["demo", "--duration", "1", "--quiet", "--record", str(good["mcap"]),
            "--connect", f"tcp/127.0.0.1:{free_port()}", "--namespace", f"ow{os.getpid()}"]
    rc, lines = outcome(argv, capsys, caplog)
    assert_one_line(argv, rc, lines, may_succeed=False)
    assert "never overwritten" in lines[0]


def test_record_refuses_an_existing_file_in_one_line(tmp_path) -> None:
    existing = tmp_path / "r.mcap"
    existing.write_bytes(b"keep")
    r = run_cli("record", str(existing), "--duration", "0.2", "--connect", f"tcp/127.0.0.1:{free_port()}",
                "--namespace", "norec")
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "exists" in lines[0] and "--force" in lines[0], lines
    assert existing.read_bytes() == b"keep"


def test_a_bad_file_in_a_real_process_is_one_line(tmp_path) -> None:
    """The same as the in-process fuzz, through the real entry point, for the two
    reported ones (a non-UTF-8 input, a deeply nested model)."""
    bad = tmp_path / "bad.txt"
    bad.write_bytes(b"0.1 \xff 0.2\n")
    nested = tmp_path / "nested.json"
    nested.write_bytes(b"[" * DEPTH + b"]" * DEPTH)
    good = tmp_path / "good.txt"
    good.write_text(jigsaws_text())
    for argv in (["offline", str(bad), "--out", str(tmp_path / "o.csv")],
                 ["offline", str(good), "--out", str(tmp_path / "o.csv"), "--model", str(nested)]):
        r = run_cli(*argv)
        lines = [line for line in r.stderr.splitlines() if line.strip()]
        assert r.returncode == 2 and len(lines) == 1 and lines[0].startswith("sims: error: "), (argv, r.stderr)
