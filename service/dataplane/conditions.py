"""Which condition a request runs in, from its modalities' sensor health.

A modality counts when its sensor health is ``ok`` and preprocessing accepted it: a depth map
can pass its checks on the health subsample and still be refused by ``preprocess_depth`` at the
model size (too many invalid pixels there: ``DepthUnusableError``); it then counts as failed with
reason ``depth_unusable``.
"""

from __future__ import annotations

from collections.abc import Mapping

from service.contract import Condition, Modality
from service.dataplane.errors import NoUsableModalityError
from service.perception.sensor_health import Health

DEPTH_UNUSABLE = "depth_unusable"


def depth_refused(detail: str | None = None) -> Health:
    """The health of a depth map that passed its checks but that preprocessing refused."""
    return Health(Modality.DEPTH, "failed", DEPTH_UNUSABLE, detail)


def decide_condition(health: Mapping[Modality, Health], depth_usable: bool = True) -> Condition:
    """The condition (``fused``, ``rgb_only``, ``depth_only``) that ``health`` allows.

    The one implementation of the health -> mode decision, used by the service, the evaluation
    and the study's fault sweep. ``health`` holds each modality's sensor-health verdict (a
    modality not in it is missing); ``depth_usable`` False says preprocessing refused a depth
    map whose checks passed (``DepthUnusableError``), which then counts as failed with reason
    ``depth_unusable`` (the service records that verdict, with its detail, through
    :func:`depth_refused` itself). Raises :class:`NoUsableModalityError` (code
    ``no_usable_modality``, carrying the verdicts for the modality metrics) when neither
    modality is usable.
    """
    verdicts = {m: health.get(m) or Health.missing(m) for m in Modality}
    if not depth_usable and verdicts[Modality.DEPTH].ok:
        verdicts[Modality.DEPTH] = depth_refused()
    rgb, depth = verdicts[Modality.RGB].ok, verdicts[Modality.DEPTH].ok
    if not (rgb or depth):
        raise NoUsableModalityError(verdicts)
    return Condition.of(rgb, depth)
