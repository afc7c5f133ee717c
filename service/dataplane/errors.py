"""The dataplane's errors: what is wrong with a request's input, in domain terms.

Every error carries a stable machine-readable ``code`` (``rgb_corrupt``, ``size_mismatch``,
``no_usable_modality``, ...) and a message that says exactly what was wrong. The dataplane
knows nothing of HTTP: ``service/api/errors.py`` maps these classes to status codes, once.
"""

from __future__ import annotations

from collections.abc import Mapping

from service.contract import Modality
from service.perception.sensor_health import Health


class DataplaneError(Exception):
    """Base of every error the dataplane raises about a request."""

    code: str = "dataplane_error"

    def __init__(self, message: str, *, code: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        if code is not None:
            self.code = code


class InputError(DataplaneError):
    """The request's input cannot be used."""

    code = "bad_input"


class CorruptInputError(InputError):
    """The upload is damaged: truncated, undecodable, its header disagrees with its data."""

    code = "corrupt_input"


class InputTooLargeError(InputError):
    """The image has more pixels than allowed (read from its header: decompression bombs)."""

    code = "too_many_pixels"


class UnsupportedFormatError(InputError):
    """Not an image of a supported format."""

    code = "unsupported_format"


class UnusableInputError(InputError):
    """Well formed, but not usable: bit depth, channels, sizes, NaN or negative depth."""

    code = "unusable_input"


class NoUsableModalityError(UnusableInputError):
    """Neither modality passed its sensor health checks; ``health`` says why, per modality."""

    code = "no_usable_modality"

    def __init__(self, health: Mapping[Modality, Health]) -> None:
        reasons = "; ".join(
            f"{m}: {h.reason}" + (f" ({h.detail})" if h.detail and h.status == "failed" else "")
            for m, h in health.items()
        )
        super().__init__(f"no usable modality: {reasons}")
        self.health = dict(health)


class CalibrationError(UnusableInputError):
    """The camera intrinsics or the camera-to-robot transform cannot be used: malformed,
    impossible (a non-rigid transform, a principal point outside the image), or calibrated at
    another aspect ratio. ``field`` names the form field or setting at fault; ``code`` is
    ``invalid_<field>``."""

    code = "invalid_calibration"

    def __init__(self, field: str, problem: str) -> None:
        super().__init__(f"{field}: {problem}", code=f"invalid_{field}")
        self.field = field
