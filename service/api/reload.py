"""Loading the model and switching to it: at start-up (``main.lifespan``), on
``POST /v1/model/reload`` and on SIGHUP, all through ``load``.

A load builds a whole ``ServedModel`` beside the one serving (ONNX session, the settings and
provenance checks, warm-up) in a worker thread, then switches by one assignment of
``AppState.served``. A request reads that reference once, so requests in flight finish on the
old model, whose session is freed when the last of them lets go. A load that fails changes
nothing that serves. One load at a time (``AppState.reload_lock``): a reload request during
another answers 409 ``model_reload_in_progress``; a SIGHUP waits for it.
"""

from __future__ import annotations

import asyncio
import logging
import signal
import time
from collections.abc import Callable
from types import FrameType
from typing import Any

from service.api.errors import ModelReloadError, ReloadInProgressError
from service.api.state import AppState, LoadClock, ServedModel
from service.dataplane.model import OwnedOutputs
from service.inference.provenance import (
    check_preprocessing_settings,
    load_card,
    load_risk_model,
    model_sha256,
)
from service.inference.session import ModelLoadError, OnnxModel
from service.settings import Settings

log = logging.getLogger("mmrnet.api")
# What signal.getsignal returns: a handler, SIG_DFL / SIG_IGN, or None (set outside Python).
SignalHandler = Callable[[int, FrameType | None], Any] | int | signal.Handlers | None


def load_served_model(settings: Settings, clock: LoadClock) -> ServedModel:
    """Load ``settings.model_path``, check it (settings against its preprocessing, card and risk
    model against its sha256) and warm it up (first runs allocate and pick kernels); the
    warm-up runs' times go to ``clock``. ``ModelLoadError`` says why a model cannot serve."""
    t0 = time.perf_counter()
    path = settings.model_path
    sha = model_sha256(path)
    m = OnnxModel(
        path,
        intra_op_threads=settings.intra_op_threads,
        inter_op_threads=settings.inter_op_threads,
        providers=settings.providers,
    )
    check_preprocessing_settings(settings, m.info.preprocessing)
    card = load_card(path, sha)
    risk = load_risk_model(settings, sha)
    runs = settings.warmup_runs
    try:
        t_warm = time.perf_counter()
        for done in range(1, runs + 1):
            m.warmup(1)
            clock.warming(runs - done, (time.perf_counter() - t_warm) / done)
    except Exception as exc:  # a model that loads but cannot run is as bad as a missing one
        raise ModelLoadError(f"model {path} failed its warm-up run: {exc}") from exc
    # Hashed before the session read it and again now: the checks above hold for the file
    # that was loaded, not for one half-copied over it meanwhile.
    if (now := model_sha256(path)) != sha:
        raise ModelLoadError(
            f"model file {path} changed while it was loaded (sha256 {sha} -> {now}): reload "
            "again once it is complete (write the new file beside it, then rename it over)"
        )
    served = ServedModel(OwnedOutputs(m), sha, card, risk, time.perf_counter() - t0)
    log.info(
        "model %s %s (%s, %s) loaded from %s and warmed in %.2f s; sha256 %s; input %s; "
        "%d intra-op threads",
        m.info.name,
        m.info.version,
        m.info.variant,
        m.info.precision,
        m.info.path,
        served.load_s,
        sha,
        m.info.input_label,
        settings.intra_op_threads,
    )
    return served


async def load(state: AppState) -> tuple[ServedModel | None, ServedModel]:
    """Load the model beside the one serving and switch to it; returns (the one replaced, None
    at start-up; the new one). The caller holds ``state.reload_lock``. ``ModelLoadError``:
    nothing changed but ``state.load_error``."""
    clock = state.loading = LoadClock()
    try:
        new = await asyncio.to_thread(load_served_model, state.settings, clock)
    except ModelLoadError as exc:
        state.load_error = str(exc)
        raise
    finally:
        state.loading = None
    old, state.served = state.served, new  # the switch
    state.load_error = None
    state.metrics.model_served(new.info, old.info if old is not None else None)
    return old, new


def _describe(served: ServedModel | None) -> str:
    if served is None:
        return "no model"
    return f"{served.info.name} {served.info.version} ({served.info.precision}, {served.sha256})"


async def reload_model(
    state: AppState, *, wait: bool = False
) -> tuple[ServedModel | None, ServedModel]:
    """Reload ``MMRNET_MODEL_PATH`` and the files beside it; returns (old, new).

    ``ReloadInProgressError`` when another load runs (unless ``wait``: then after it);
    ``ModelReloadError`` when the new model cannot serve, the old one serving on."""
    if state.reload_lock.locked() and not wait:
        clock = state.loading
        headers = {"Retry-After": str(clock.retry_after_s())} if clock is not None else {}
        raise ReloadInProgressError(
            "a model reload is already running; retry when it has finished", headers=headers
        )
    async with state.reload_lock:
        outcome = "failed"
        try:
            old, new = await load(state)
            outcome = "success"
        except ModelLoadError as exc:
            serving = (
                f"{_describe(state.served)} serves on"
                if state.served is not None
                else "no model serves"
            )
            log.error("MODEL RELOAD FAILED, %s: %s", serving, exc)
            raise ModelReloadError(f"{exc}; {serving}") from exc
        finally:
            state.metrics.model_reloads.labels(outcome).inc()
    log.info("model reloaded: %s -> %s", _describe(old), _describe(new))
    return old, new


class SighupReload:
    """SIGHUP runs the reload of ``POST /v1/model/reload`` in the background (where the loop
    can handle signals: the main thread on Unix). A SIGHUP during a reload it started asks
    for one more after it (the file may have changed since that one read it)."""

    def __init__(self, state: AppState) -> None:
        self.state = state
        self.task: asyncio.Task[None] | None = None
        self.again = False
        self._installed: tuple[int, SignalHandler] | None = None  # (signal, the one before)

    def install(self) -> None:
        sig = getattr(signal, "SIGHUP", None)
        if sig is None:  # Windows
            return
        previous = signal.getsignal(sig)
        try:
            asyncio.get_running_loop().add_signal_handler(sig, self)
        except (NotImplementedError, RuntimeError, ValueError) as exc:  # not the main thread
            log.info("SIGHUP does not reload the model here: %s", exc)
            return
        self._installed = (sig, previous)

    async def uninstall(self) -> None:
        """Restore the handler before ours, then let a reload it started finish."""
        if self._installed is not None:
            sig, previous = self._installed
            asyncio.get_running_loop().remove_signal_handler(sig)
            if previous is not None:  # None: set outside Python, nothing to restore
                signal.signal(sig, previous)
            self._installed = None
        self.again = False
        if self.task is not None:
            await self.task

    def __call__(self) -> None:
        if self.task is not None and not self.task.done():
            self.again = True
            return
        self.task = asyncio.get_running_loop().create_task(self._run())

    async def _run(self) -> None:
        self.again = True
        while self.again:
            self.again = False
            log.info("SIGHUP: reloading the model")
            try:
                await reload_model(self.state, wait=True)
            except ModelReloadError:
                continue  # reload_model logged why; the old model serves on
            except Exception:  # nobody awaits this task for its errors: the log must have them
                log.exception("SIGHUP: the model reload failed")
