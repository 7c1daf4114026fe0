"""The project's exceptions, one small tree.

    SimsError                 anything SIMS raises on purpose
    ├── ConfigError           a setting is invalid (names the setting)
    ├── DecodeError           a message on the wire could not be decoded (has .reason)
    ├── InputError            an input file is missing, unreadable or malformed
    └── ModelRejected         a model failed validation; the last good one stays

The CLI turns each into a one-line message and a non-zero exit, never a traceback.
"""


from __future__ import annotations

from pydantic import ValidationError


class SimsError(Exception):
    """Base class of every error SIMS raises on purpose."""


class ConfigError(SimsError):
    """A setting is invalid; the message names the setting."""


class DecodeError(SimsError):
    """A payload could not be decoded into its message type.

    ``reason`` is a short, stable word used as a stats counter key
    (``msgpack``, ``schema``, ``version``, ``type``).
    """

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


class InputError(SimsError):
    """An input file is missing, unreadable or malformed."""


class ModelRejected(SimsError):
    """A model failed validation (shape, finite, ordered, distinct centres)."""


class ServicesError(SimsError):
    """Services this command drives did not come up, stopped, or did not answer in time."""


def validation_errors(exc: ValidationError, indexes: bool = True) -> list[tuple[str, str, object]]:
    """A pydantic ValidationError as (where, message, input) per error: where is the
    dotted field path (list indexes left out unless ``indexes``), the message without
    pydantic's "Value error, " prefix. The one formatting of pydantic's errors."""
    out = []
    for err in exc.errors():
        where = ".".join(str(p) for p in err["loc"] if indexes or not isinstance(p, int))
        out.append((where, err["msg"].removeprefix("Value error, "), err.get("input")))
    return out


def first_error(exc: ValidationError, default: str) -> str:
    """``where: message`` of a ValidationError's first error (``default`` for where, at the top)."""
    where, msg, _ = validation_errors(exc)[0]
    return f"{where or default}: {msg}"
