"""Feature extractor service: kinematics in, one arm's features out."""

from __future__ import annotations

from services.feature_extractor.features import FeatureExtractor
from sims import keys
from sims.config import Settings
from sims.messages import Features, KinematicsFrame
from sims.runtime import Composition, Node, instance_name


def main(settings: Settings, arm: str, duration_s: float | None = None, composition: Composition | None = None) -> None:
    extractor = FeatureExtractor.from_settings(arm, settings)
    with Node(settings, "feature-extractor", instance_name(arm), composition, inline=True) as node:

        def on_frame(frame: KinematicsFrame) -> Features | None:
            if frame.stale:
                node.drop("stale")  # stale input must not look like fresh features
                return None
            return extractor.step(frame)

        node.subscribe(keys.kinematics(node.ns), KinematicsFrame, on_frame, keys.features(node.ns, arm))
        node.spin(duration_s)
