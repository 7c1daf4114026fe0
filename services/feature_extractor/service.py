"""Feature extractor service: kinematics in, one arm's features out."""

from __future__ import annotations

import logging

from services.feature_extractor.features import FeatureExtractor
from sims import keys
from sims.config import Settings
from sims.messages import Features, KinematicsFrame
from sims.runtime import Composition, Node, instance_name
from sims.streams import announce_second_source

log = logging.getLogger("sims.extractor")


def main(settings: Settings, arm: str, duration_s: float | None = None, composition: Composition | None = None) -> None:
    extractor = FeatureExtractor.from_settings(arm, settings)
    with Node(settings, "feature-extractor", instance_name(arm), composition, inline=True) as node:

        def on_frame(frame: KinematicsFrame) -> Features | None:
            if frame.stale:
                node.drop("stale")  # stale input must not look like fresh features
                return None
            refused = extractor.admit(frame, node.rx_ns)  # by arrival, as the arbiter
            if refused is not None:
                node.drop(refused)
                announce_second_source(log, "feature-extractor", node.ns, extractor.gate.sources, frame.header.source)
                return None
            return extractor.step(frame)

        node.subscribe(keys.kinematics(node.ns), KinematicsFrame, on_frame, keys.features(node.ns, arm))
        node.spin(duration_s)
