"""The capture's dataset on disk: the layout ``mmrnet eval`` and training read (no HTTP).

``DIR/annotations.json`` (COCO, images only until someone labels them), ``rgb/NNNNNN.png``,
``depth/NNNNNN.png`` (docs/contracts.md section 1) and, beside them, ``responses/NNNNNN.json``
(what the service answered, with its masks: a draft for the labeller).

Why the care with files: the directory is written by a service that can be killed at any moment
and read by people and tools while it runs. Every file is written under a temporary name, synced
and renamed into place, so nobody reads half a PNG; ``annotations.json`` is rewritten the same
way, only after the files it names exist, and files of evicted scenes are deleted only once an
``annotations.json`` that no longer names them is in place. So ``annotations.json`` never names
a missing file; a crash leaves at most files nobody names, which ``open`` deletes.

The store refuses a directory whose ``annotations.json`` it did not write: eviction deletes the
oldest scenes, and it must never delete a dataset someone pointed it at by mistake.

With ``--workers N`` every worker process has its own writer on the same directory: each
operation holds an exclusive ``flock`` on ``DIR/.lock`` and re-reads the index under it, so
writers never interleave, lose each other's scenes or share an id.
"""

from __future__ import annotations

import fcntl
import json
import os
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

GENERATOR = "mmrnet service capture"
SUBDIRS = ("rgb", "depth", "responses")
ANNOTATIONS = "annotations.json"
LOCK = ".lock"
CATEGORIES = [{"id": 1, "name": "object"}]
TMP_SUFFIX = ".tmp"


class CaptureDirError(RuntimeError):
    """The directory cannot be used for capture (not ours, unreadable index)."""


@dataclass(frozen=True)
class PreparedCapture:
    """One scene ready to write: PNG bytes of both inputs, the response JSON and what the COCO
    image entry says about it (``capture`` metadata, intrinsics when known)."""

    rgb_png: bytes
    depth_png: bytes
    response_json: bytes
    width: int
    height: int
    depth_unit_m: float
    capture: dict[str, Any]  # request id, time, reasons, model, mode
    intrinsics: dict[str, float] | None = None

    @property
    def nbytes(self) -> int:
        return len(self.rgb_png) + len(self.depth_png) + len(self.response_json)


def write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that a reader sees the old file or the whole new one."""
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}{TMP_SUFFIX}")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())  # the rename must not reach the disk before the data
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _files_of(image: dict[str, Any]) -> list[str]:
    return [
        image["file_name"],
        image["depth_file_name"],
        image.get("capture", {}).get("response_file", ""),
    ]


class CaptureStore:
    """The captured scenes under ``root``, at most ``max_count`` of them and ``max_bytes`` of
    image and response files (``annotations.json`` itself is not counted); the oldest go first.

    Not thread-safe: one writer (the capture thread) owns it.
    """

    def __init__(self, root: Path, max_count: int, max_bytes: int) -> None:
        self.root = Path(root)
        self.max_count = max_count
        self.max_bytes = max_bytes
        self._images: list[dict[str, Any]] = []  # oldest first
        self._annotations: list[dict[str, Any]] = []  # kept if someone labels in place
        self._next_id = 0

    @property
    def count(self) -> int:
        return len(self._images)

    @property
    def nbytes(self) -> int:
        return sum(int(im["capture"]["bytes"]) for im in self._images)

    @contextmanager
    def _locked(self) -> Iterator[None]:
        """Exclusive access to the directory among processes (the lock file is never deleted:
        deleting it would let two processes hold "the" lock at once)."""
        with open(self.root / LOCK, "a+b") as f:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(f.fileno(), fcntl.LOCK_UN)

    def open(self) -> None:
        """Create the layout or take up an earlier capture: drop index entries whose files are
        gone, delete temporary and unnamed files. Raises ``CaptureDirError`` for a directory
        whose ``annotations.json`` is not a capture's."""
        self.root.mkdir(parents=True, exist_ok=True)
        with self._locked():
            for sub in SUBDIRS:
                (self.root / sub).mkdir(exist_ok=True)
            if (self.root / ANNOTATIONS).exists():
                self._load(check_files=True)
            else:
                self._write_index()
            self._delete_unnamed()

    def _load(self, check_files: bool = False) -> None:
        """Read the index (another process may have added to it since); with ``check_files``
        drop entries whose files are gone and write the index back."""
        index = self.root / ANNOTATIONS
        try:
            data = json.loads(index.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise CaptureDirError(f"{index}: unreadable ({exc})") from exc
        if not isinstance(data, dict) or data.get("info", {}).get("generator") != GENERATOR:
            raise CaptureDirError(
                f"{index} was not written by the capture; refusing to evict from it "
                "(point MMRNET_CAPTURE_DIR at an empty or capture-only directory)"
            )
        images = sorted(data.get("images", []), key=lambda im: int(im["id"]))
        self._images = images
        if check_files:
            self._images = [
                im for im in images if all((self.root / f).is_file() for f in _files_of(im))
            ]
        kept = {im["id"] for im in self._images}
        self._annotations = [a for a in data.get("annotations", []) if a["image_id"] in kept]
        last = max((int(im["id"]) for im in images), default=-1)
        self._next_id = max(self._next_id, last + 1)
        if len(self._images) != len(images):
            self._write_index()

    def add(self, scene: PreparedCapture) -> tuple[int, int]:
        """Store ``scene``, evicting the oldest scenes first if the bounds need it. Returns the
        new image id and how many scenes were evicted. Raises ``ValueError`` for a scene larger
        than ``max_bytes`` on its own (nothing is evicted for it)."""
        if scene.nbytes > self.max_bytes:
            raise ValueError(f"capture of {scene.nbytes} bytes exceeds {self.max_bytes}")
        with self._locked():
            self._load()
            return self._add(scene)

    def _add(self, scene: PreparedCapture) -> tuple[int, int]:
        evicted: list[dict[str, Any]] = []
        total = self.nbytes
        while self._images and (
            len(self._images) + 1 > self.max_count or total + scene.nbytes > self.max_bytes
        ):
            old = self._images.pop(0)
            total -= int(old["capture"]["bytes"])
            evicted.append(old)
        image_id = self._next_id
        self._next_id += 1
        name = f"{image_id:06d}"
        files = {
            f"rgb/{name}.png": scene.rgb_png,
            f"depth/{name}.png": scene.depth_png,
            f"responses/{name}.json": scene.response_json,
        }
        for rel, data in files.items():
            write_atomic(self.root / rel, data)
        image: dict[str, Any] = {
            "id": image_id,
            "file_name": f"rgb/{name}.png",
            "depth_file_name": f"depth/{name}.png",
            "width": scene.width,
            "height": scene.height,
            "depth_unit_m": scene.depth_unit_m,
        }
        if scene.intrinsics is not None:
            image["intrinsics"] = scene.intrinsics
        image["capture"] = {
            **scene.capture,
            "response_file": f"responses/{name}.json",
            "bytes": scene.nbytes,
        }
        self._images.append(image)
        if evicted:
            gone = {im["id"] for im in evicted}
            self._annotations = [a for a in self._annotations if a["image_id"] not in gone]
        self._write_index()  # names the new files, no longer the evicted ones
        for old in evicted:
            for rel in _files_of(old):
                if rel:
                    (self.root / rel).unlink(missing_ok=True)
        return image_id, len(evicted)

    def _write_index(self) -> None:
        info: dict[str, Any] = {
            "split": "capture",
            "generator": GENERATOR,
            "num_scenes": len(self._images),
            "labelled": bool(self._annotations),
            "description": "requests the service captured (MMRNET_CAPTURE_DIR); no annotations "
            "until labelled. Copy the directory before labelling: the service evicts the oldest.",
        }
        if self._images:
            info["height"] = self._images[0]["height"]
            info["width"] = self._images[0]["width"]
        data = {
            "info": info,
            "images": self._images,
            "annotations": self._annotations,
            "categories": CATEGORIES,
        }
        write_atomic(self.root / ANNOTATIONS, json.dumps(data, indent=1).encode("utf-8"))

    def _delete_unnamed(self) -> None:
        named = {rel for im in self._images for rel in _files_of(im)}
        for path in self.root.iterdir():
            if path.is_file() and path.name.endswith(TMP_SUFFIX):  # never the lock file
                path.unlink(missing_ok=True)
        for sub in SUBDIRS:
            for path in (self.root / sub).iterdir():
                if path.is_file() and f"{sub}/{path.name}" not in named:
                    path.unlink(missing_ok=True)
