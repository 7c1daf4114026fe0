"""``sims import jigsaws FILE... --out DIR``: JIGSAWS trials as MCAP recordings.

Each kinematics file becomes ``DIR/{stem}.mcap`` with one kinematics channel (and the
viewer channels Foxglove's 3-D panel needs: the four arms' transforms and poses); log and
publish time are both the frame's stamp (the trial's own 30 Hz clock, from 0), so
``sims replay``, ``sims offline``, ``sims report`` and the bridge's replay source read
it like a live recording.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from bridge_dvrk.replay import JIGSAWS_RATE_HZ, read_jigsaws
from sims import keys
from sims.errors import InputError
from sims.foxglove.channels import ViewChannels
from sims.recording import RecordingWriter, refuse_overwrite


@dataclass(frozen=True)
class Imported:
    source: Path
    out: Path
    frames: int


def import_jigsaws(files: list[Path], out_dir: Path, namespace: str, overwrite: bool = False) -> list[Imported]:
    stems = [f.stem for f in files]
    if len(set(stems)) != len(stems):
        raise InputError("two input files have the same name: their recordings would overwrite each other")
    existing = [out_dir / f"{s}.mcap" for s in stems if (out_dir / f"{s}.mcap").exists()]
    if existing and not overwrite:  # before any is written: all or nothing
        raise InputError(refuse_overwrite(existing[0], len(existing)))
    done = []
    key = keys.kinematics(namespace)
    for path in files:
        frames = read_jigsaws(path)  # every file is checked before its recording is written
        out = out_dir / f"{path.stem}.mcap"
        meta = {"source": str(path), "format": "jigsaws", "rate_hz": str(JIGSAWS_RATE_HZ)}
        views = ViewChannels(0.0, 1.0)  # no MSF in a trial: the 3-D scene's tools stay grey
        with RecordingWriter(out, namespace, meta, overwrite=overwrite) as writer:
            for frame in frames:  # the kinematics and the arms' transforms and poses for Foxglove
                for rec in views.records(key, frame, frame.header.stamp_ns):
                    writer.write_record(rec, frame.header.stamp_ns)
        done.append(Imported(path, out, len(frames)))
    return done
