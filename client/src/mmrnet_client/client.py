"""The client: one ``httpx.Client`` (kept-alive connections), bounded retries, typed answers.

Retries: a 503 (``queue_full``, ``would_time_out``, ``uploads_busy``, ``model_not_ready``, ...)
is retried after the ``Retry-After`` the service sent (capped by ``max_retry_wait_s``; 0.5 s,
1 s, 2 s, ... without one), at most ``max_retries`` times, and so is a refused connection (a
service restarting). A timeout is not retried: the service may still be running that request,
and sending it again would only add to the queue that made it slow.
"""

from __future__ import annotations

import email.utils
import json
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from datetime import UTC, datetime
from typing import Any

import httpx

from mmrnet_client.encoding import ImageInput, upload_bytes
from mmrnet_client.errors import (
    MMRNetError,
    ServiceTimeout,
    ServiceUnavailable,
    error_for_status,
)
from mmrnet_client.types import SegmentResult

Intrinsics = Mapping[str, float] | Sequence[float]
Matrix = Sequence[Sequence[float]]


def retry_after_s(value: str | None) -> float | None:
    """``Retry-After`` in seconds: delta-seconds or an HTTP date; None when absent or bad."""
    if not value:
        return None
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    return max(0.0, (when - datetime.now(UTC)).total_seconds())


class Client:
    """``Client("http://127.0.0.1:8000", api_key=...)``; use as a context manager or
    ``close()`` it. ``timeout`` is per attempt (seconds to read the answer; the connection
    gets ``connect_timeout``)."""

    def __init__(
        self,
        base_url: str = "http://127.0.0.1:8000",
        *,
        api_key: str | None = None,
        timeout: float = 30.0,
        connect_timeout: float = 5.0,
        max_retries: int = 3,
        max_retry_wait_s: float = 10.0,
        transport: httpx.BaseTransport | None = None,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        headers = {"X-API-Key": api_key} if api_key else {}
        self._http = httpx.Client(
            base_url=base_url.rstrip("/"),
            headers=headers,
            timeout=httpx.Timeout(timeout, connect=connect_timeout),
            transport=transport,
        )
        self.max_retries = max_retries
        self.max_retry_wait_s = max_retry_wait_s
        self._sleep = sleep

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    # --- endpoints -------------------------------------------------------------------------

    def segment(
        self,
        rgb: ImageInput | None = None,
        depth: ImageInput | None = None,
        *,
        intrinsics: Intrinsics | None = None,
        camera_to_robot: Matrix | None = None,
        score_threshold: float | None = None,
        mc_mask_threshold: float | None = None,
        mc_box_threshold: float | None = None,
        depth_scale: float | None = None,
        include_unimodal: bool = False,
        request_id: str | None = None,
        mc_threshold: float | None = None,
    ) -> SegmentResult:
        """``POST /v1/segment``: every object with its mask (numpy), verdict and 3D, and the
        pick order. ``intrinsics``: ``{"fx", "fy", "cx", "cy"}`` in pixels of the uploaded
        image (or four numbers); without them the service's default, if any, is used.
        ``mc_threshold`` is the deprecated name of ``mc_mask_threshold``."""
        if mc_threshold is not None:
            if mc_mask_threshold is not None:
                raise ValueError("mc_threshold is the deprecated name of mc_mask_threshold")
            warnings.warn(
                "mc_threshold is deprecated: use mc_mask_threshold", DeprecationWarning, 2
            )
            mc_mask_threshold = mc_threshold
        files, data = self._form(
            rgb, depth, intrinsics, camera_to_robot, score_threshold, mc_mask_threshold,
            mc_box_threshold, depth_scale, include_unimodal,
        )  # fmt: skip
        response = self._request("POST", "/v1/segment", files, data, request_id)
        return SegmentResult.of(response.json())

    def overlay(
        self,
        rgb: ImageInput | None = None,
        depth: ImageInput | None = None,
        *,
        intrinsics: Intrinsics | None = None,
        camera_to_robot: Matrix | None = None,
        request_id: str | None = None,
    ) -> bytes:
        """``POST /v1/segment/overlay``: the PNG a cell operator looks at."""
        files, data = self._form(
            rgb, depth, intrinsics, camera_to_robot, None, None, None, None, False
        )
        return self._request("POST", "/v1/segment/overlay", files, data, request_id).content

    def ready(self) -> bool:
        """``GET /readyz``: the model is loaded and warmed (no retries)."""
        try:
            return self._http.get("/readyz").status_code == 200
        except httpx.HTTPError:
            return False

    def model(self) -> dict[str, Any]:
        """``GET /v1/model``: name, version, input size, default thresholds."""
        return self._request("GET", "/v1/model").json()

    # --- plumbing --------------------------------------------------------------------------

    @staticmethod
    def _form(
        rgb: ImageInput | None,
        depth: ImageInput | None,
        intrinsics: Intrinsics | None,
        camera_to_robot: Matrix | None,
        score_threshold: float | None,
        mc_mask_threshold: float | None,
        mc_box_threshold: float | None,
        depth_scale: float | None,
        include_unimodal: bool,
    ) -> tuple[dict[str, tuple[str, bytes, str]], dict[str, str]]:
        if rgb is None and depth is None:
            raise ValueError("send at least one of rgb and depth")
        files = {}
        if rgb is not None:
            files["rgb"] = ("rgb", upload_bytes(rgb, "rgb"), "application/octet-stream")
        if depth is not None:
            files["depth"] = ("depth", upload_bytes(depth, "depth"), "application/octet-stream")
        data: dict[str, str] = {}
        if intrinsics is not None:
            data["intrinsics"] = json.dumps(
                dict(intrinsics) if isinstance(intrinsics, Mapping) else list(intrinsics)
            )
        if camera_to_robot is not None:
            data["camera_to_robot"] = json.dumps(
                [[float(v) for v in row] for row in camera_to_robot]
            )
        for name, value in (
            ("score_threshold", score_threshold),
            ("mc_mask_threshold", mc_mask_threshold),
            ("mc_box_threshold", mc_box_threshold),
            ("depth_scale", depth_scale),
        ):
            if value is not None:
                data[name] = repr(float(value))
        if include_unimodal:
            data["include_unimodal"] = "true"
        return files, data

    def _request(
        self,
        method: str,
        path: str,
        files: dict[str, tuple[str, bytes, str]] | None = None,
        data: dict[str, str] | None = None,
        request_id: str | None = None,
    ) -> httpx.Response:
        headers = {"X-Request-Id": request_id} if request_id else {}
        attempt = 0
        while True:
            try:
                response = self._http.request(method, path, files=files, data=data, headers=headers)
            except httpx.TimeoutException as exc:
                raise ServiceTimeout("client_timeout", f"no answer in time: {exc}") from exc
            except httpx.TransportError as exc:
                if attempt >= self.max_retries:
                    raise ServiceUnavailable("connection_failed", str(exc)) from exc
                self._sleep(min(self.max_retry_wait_s, 0.5 * 2**attempt))
                attempt += 1
                continue
            if response.status_code < 400:
                return response
            wait = retry_after_s(response.headers.get("retry-after"))
            if response.status_code == 503 and attempt < self.max_retries:
                self._sleep(
                    min(self.max_retry_wait_s, wait if wait is not None else 0.5 * 2**attempt)
                )
                attempt += 1
                continue
            raise self._error(response, wait)

    @staticmethod
    def _error(response: httpx.Response, wait: float | None) -> MMRNetError:
        code, message = f"http_{response.status_code}", response.text[:300]
        try:
            body = response.json()["error"]
            code, message = str(body["code"]), str(body["message"])
        except (ValueError, KeyError, TypeError):
            pass
        cls = error_for_status(response.status_code)
        return cls(code, message, response.status_code, response.headers.get("x-request-id"), wait)
