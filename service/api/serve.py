"""Run the HTTP inference service (FastAPI on uvicorn) with the bundled model by default.

Command-line options override the ``MMRNET_*`` environment settings.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import tempfile
from typing import Any

from service.settings import Settings


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--model",
        default=None,
        help="ONNX model (default: MMRNET_MODEL_PATH or models/mmrnet_default.onnx)",
    )
    parser.add_argument("--host", default=None, help="bind address (default: MMRNET_HOST, 0.0.0.0)")
    parser.add_argument("--port", type=int, default=None, help="port (default: MMRNET_PORT, 8000)")
    parser.add_argument(
        "--workers",
        type=int,
        default=None,
        help="uvicorn worker processes (default 1: run one per container and scale with "
        "replicas; >1 switches metrics to prometheus multiprocess mode)",
    )
    parser.add_argument(
        "--threads",
        type=int,
        default=None,
        help="onnxruntime intra-op threads (default: MMRNET_INTRA_OP_THREADS, 2)",
    )


def run(args: argparse.Namespace) -> int:
    # Lazy: the `mmrnet` CLI imports every subcommand's module to build its help, and
    # `mmrnet sim/train/...` need not pay for the HTTP server's import (~80 ms).
    import uvicorn

    overrides = {
        k: v
        for k, v in {
            "model_path": args.model,
            "host": args.host,
            "port": args.port,
            "workers": args.workers,
            "intra_op_threads": args.threads,
        }.items()
        if v is not None
    }
    # Workers are separate processes: hand the overrides over through the environment.
    for key, value in overrides.items():
        os.environ[f"MMRNET_{key.upper()}"] = str(value)
    settings = Settings()
    # The service's own loggers (model load, errors) in uvicorn's style.
    logging.basicConfig(
        level=settings.log_level.upper(), format="%(levelname)s:     %(name)s: %(message)s"
    )
    if not settings.model_path.is_file():
        print(
            f"mmrnet serve: model file not found: {settings.model_path} "
            "(the service will start but never be ready)",
            file=sys.stderr,
        )
    if settings.workers > 1 and not os.environ.get("PROMETHEUS_MULTIPROC_DIR"):
        os.environ["PROMETHEUS_MULTIPROC_DIR"] = tempfile.mkdtemp(prefix="mmrnet-prom-")
        print(
            "mmrnet serve: several workers -> prometheus multiprocess mode in "
            f"{os.environ['PROMETHEUS_MULTIPROC_DIR']}; /v1/requests is per worker",
            file=sys.stderr,
        )
    uvicorn.run(
        "service.api.main:create_app",
        factory=True,
        host=settings.host,
        port=settings.port,
        workers=settings.workers,
        log_level=settings.log_level,
        **uvicorn_options(settings),
    )
    return 0


def uvicorn_options(settings: Settings) -> dict[str, Any]:
    """The uvicorn options every server of the service runs with (``mmrnet serve``, the
    tests' and benchmarks' loopback servers), so what is tested is what is deployed.

    The protocol class adds the header timeout, JSON protocol errors and the connection
    limit (``service/api/protocol.py``); its limits come from ``get_settings()`` in each
    worker process, or from ``settings`` when they differ from it (in-process servers)."""
    from service.api.protocol import MAX_HEAD_BYTES, ConnectionLimits, GuardedH11Protocol
    from service.settings import get_settings

    limits = ConnectionLimits.of(settings)
    protocol = (
        GuardedH11Protocol
        if limits == ConnectionLimits.of(get_settings())
        else GuardedH11Protocol.configured(limits)
    )
    return {
        "http": protocol,
        "timeout_keep_alive": settings.keepalive_timeout_s,
        "timeout_graceful_shutdown": int(settings.shutdown_grace_s),
        # h11's own bound on an incomplete request line + headers; larger is a JSON 400
        # (HeadSizeMiddleware bounds a complete one).
        "h11_max_incomplete_event_size": MAX_HEAD_BYTES,
    }
