"""The FCM model store: the model type, its one validation, loading a model file.

Every user of a model (the estimators, the trainer, calibration, the offline pipeline,
the study, the bench) takes it from here: a model is valid when m > 1 and finite; each
weight lies in [0, 1000] and they are not all zero; each feature's three centres lie in
[0, 1], are finite, distinct and sorted fine < neutral < coarse (the field checks are
:class:`~sims.messages.FcmModel`'s). The defaults a fit starts from are here too.
"""

from __future__ import annotations

import json
import math
from importlib import resources
from pathlib import Path
from typing import Literal

from pydantic import ValidationError

from sims.config import Settings
from sims.errors import InputError, ModelRejected, first_error
from sims.messages import FcmModel

__all__ = ["FEATURES", "FIT_M", "FIT_WEIGHTS", "FcmModel", "fit_defaults", "load_model", "validate_model"]

FEATURES: tuple[Literal["f1", "f2", "f3"], ...] = ("f1", "f2", "f3")
FIT_M = 2.0  # the paper's fuzzifier
FIT_WEIGHTS = (1.0, 1.0, 1.0)  # the paper's fusion weights


def fit_defaults(settings: Settings) -> tuple[float, tuple[float, float, float]]:
    """(m, weights) a fit uses: the settings' overrides, else the paper's."""
    m = FIT_M if settings.m is None else settings.m
    weights = FIT_WEIGHTS if settings.weights is None else settings.weights
    return m, weights


def validate_model(data: dict | FcmModel) -> FcmModel:
    """Shape, finite, ordered, distinct centres; else ModelRejected with the reason."""
    if isinstance(data, FcmModel):
        data = dict(data)  # fields as they are: a model built unvalidated must be checked, not trusted
    try:
        model = FcmModel.model_validate(data)
    except ValidationError as exc:
        raise ModelRejected(first_error(exc, "model")) from None
    for name in FEATURES:
        if not all(math.isfinite(c) for c in model.centers[name]):
            raise ModelRejected(f"centers.{name}: not finite")
    return model


def load_model(path: Path | str | None = None) -> FcmModel:
    """A model file (format in docs/architecture.md), or the one shipped in the package."""
    try:
        if path is None:
            text = resources.files("sims").joinpath("data/default_model.json").read_text()
        else:
            text = Path(path).read_text()
    except OSError as exc:
        raise InputError(f"cannot read model file {path}: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise InputError(f"model file {path}: not JSON (byte {exc.start} is not UTF-8)") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"model file {path}: not JSON ({exc.msg}, line {exc.lineno})") from None
    except RecursionError:
        raise InputError(f"model file {path}: nested too deeply to be a model") from None
    except ValueError as exc:  # a number of more digits than Python converts
        raise InputError(f"model file {path}: not a model ({exc})") from None
    try:
        return validate_model(data)
    except ModelRejected as exc:
        raise InputError(f"model file {path}: {exc}") from None
