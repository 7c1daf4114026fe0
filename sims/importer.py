"""``sims import jigsaws FILE... --out DIR``: JIGSAWS trials as MCAP recordings;
``sims import rosbag2 BAG --out FILE.mcap`` and ``sims export FILE.mcap --ros2-bag OUT``
(ROS 2 bags in and out, see bridge_dvrk/rosbag.py).

Each kinematics file becomes ``DIR/{stem}.mcap`` with one kinematics channel (and the
viewer channels Foxglove's 3-D panel needs: the four arms' transforms and poses); log and
publish time are both the frame's stamp (the trial's own 30 Hz clock, from 0), so
``sims replay``, ``sims offline``, ``sims report`` and the bridge's replay source read
it like a live recording.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from sims.bridge_dvrk.replay import JIGSAWS_RATE_HZ, read_jigsaws
from sims import keys
from sims.config import Settings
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


def import_rosbag2(bag_path: Path, out: Path, settings: Settings, overwrite: bool = False) -> Imported:
    """``sims import rosbag2 BAG --out FILE.mcap``: a ROS 2 bag of the dVRK's topics as a
    SIMS recording (the kinematics frames the bridge would build, at the bag's own times)."""
    from sims.bridge_dvrk.rosbag import read_bag

    if out.exists() and not overwrite:
        raise InputError(refuse_overwrite(out))
    bag = read_bag(bag_path, settings.dvrk)  # checked before anything is written
    key = keys.kinematics(settings.namespace)
    meta = {"source": str(bag_path), "format": "rosbag2" if bag.has_clutch else "rosbag2 without a clutch topic",
            "rate_hz": str(bag.rate_hz)}
    views = ViewChannels(settings.msf_min, settings.msf_max)
    with RecordingWriter(out, settings.namespace, meta, overwrite=overwrite) as writer:
        for frame in bag.frames:
            for rec in views.records(key, frame, frame.header.stamp_ns):
                writer.write_record(rec, frame.header.stamp_ns)
    return Imported(bag_path, out, len(bag.frames))


def export_rosbag2(recording: Path, out: Path, settings: Settings, storage: str = "mcap",
                   overwrite: bool = False) -> dict[str, int]:
    """``sims export FILE.mcap --ros2-bag OUT``: a SIMS recording as a ROS 2 bag (the
    kinematics on the dVRK's own topics, the MSF, labels and confidences on /sims/...)."""
    from sims.bridge_dvrk.rosbag import write_bag
    from sims.messages import Intent, KinematicsFrame, Scale
    from sims.recording import RecordingReader

    reader = RecordingReader(recording)
    frames: list[KinematicsFrame] = []
    scales: list[Scale] = []
    intents: list[Intent] = []
    for rec in reader.messages():
        m = rec.message
        if isinstance(m, KinematicsFrame):
            frames.append(m)
        elif isinstance(m, Scale):
            scales.append(m)
        elif isinstance(m, Intent) and m.impl == settings.arbiter_estimator:
            intents.append(m)
    if not frames:
        raise InputError(f"{recording}: no kinematics frames in the recording{reader.why()}")
    distro = "humble" if settings.dvrk.ros_distro == "humble" else "jazzy"
    return dict(write_bag(out, frames, scales, intents, settings.dvrk, distro, storage, overwrite))
