"""What the app holds for its lifetime: settings, the model, metrics, limiter, request window."""

from __future__ import annotations

from dataclasses import dataclass

from service.api.limiter import Limiter
from service.api.metrics import Metrics
from service.dataplane.model import SegmentationModel
from service.dataplane.window import RequestWindow
from service.settings import Settings


@dataclass
class AppState:
    settings: Settings
    metrics: Metrics
    limiter: Limiter
    window: RequestWindow
    model: SegmentationModel | None = None
    ready: bool = False  # loaded and warmed
    load_error: str | None = None
