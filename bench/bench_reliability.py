"""Reliability under hostile and unlucky clients (issue 12), replayed against the real service.

Starts ``mmrnet serve`` (default settings, bundled model) on a free 127.0.0.1 port and runs, one
after the other, each bounded in time:

1. **Slow uploads + normal traffic**: nine clients upload at ~1 KB/s (reconnecting whenever
   they are cut off) while one client sends the sample scene back to back. Goal: normal
   success rate >= 0.95.
2. **Overload**: 30 clients that never back off post the sample scene for ``--overload-s``
   seconds. Goal: no accepted request ends 504 (refusals are 503 + Retry-After at once).
3. **Big uploads**: nine concurrent ~31 MiB uploads (an uncompressed noise PNG). Peak and
   after-burst RSS of the service process against its baseline.
4. **Crafted files**: .npy and image headers that ask for terabytes, truncated and garbage
   files, malformed multipart and HTTP. Goal: no 5xx.

Prints the CPU model and load, each phase's answers by status, and the summary. Loopback only.

    nice -n 15 .venv/bin/python bench/bench_reliability.py [--overload-s 30] [--slow-s 10]
"""

from __future__ import annotations

import argparse
import collections
import os
import socket
import struct
import sys
import threading
import time
import zlib
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import httpx
import numpy as np
from _serving import free_port, service
from _timing import load_average, machine

REPO = Path(__file__).resolve().parent.parent
SAMPLE = REPO / "tests" / "data" / "sample"
BOUNDARY = "bench-boundary"


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


class RssSampler:
    """The service's RSS every 50 ms; ``peak`` since the last ``reset``."""

    def __init__(self, pid: int) -> None:
        self.pid, self.peak, self._stop = pid, 0.0, threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(0.05):
            self.peak = max(self.peak, rss_mb(self.pid))

    def reset(self) -> None:
        self.peak = rss_mb(self.pid)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)


def multipart(files: dict[str, bytes]) -> bytes:
    out = b""
    for name, data in files.items():
        out += (
            (
                f'--{BOUNDARY}\r\nContent-Disposition: form-data; name="{name}"; '
                f'filename="{name}"\r\nContent-Type: application/octet-stream\r\n\r\n'
            ).encode()
            + data
            + b"\r\n"
        )
    return out + f"--{BOUNDARY}--\r\n".encode()


def head(body_len: int) -> bytes:
    return (
        f"POST /v1/segment HTTP/1.1\r\nHost: 127.0.0.1\r\n"
        f"Content-Type: multipart/form-data; boundary={BOUNDARY}\r\n"
        f"Content-Length: {body_len}\r\n\r\n"
    ).encode()


def raw_status(port: int, data: bytes, timeout_s: float = 30, close_after: bool = False) -> int:
    """Send raw bytes, return the answer's status (0: none, e.g. the client hung up)."""
    with socket.create_connection(("127.0.0.1", port), timeout=timeout_s) as s:
        s.sendall(data)
        if close_after:
            return 0
        answer = b""
        while b"\r\n" not in answer:
            chunk = s.recv(4096)
            if not chunk:
                break
            answer += chunk
    return int(answer.split()[1]) if answer.startswith(b"HTTP/") else 0


# --- phase 1 ------------------------------------------------------------------------------
def slow_attacker(port: int, body: bytes, stop: threading.Event, seen: collections.Counter) -> None:
    while not stop.is_set():
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
                s.sendall(head(len(body)))
                s.settimeout(0.25)
                sent = 0
                while not stop.is_set() and sent < len(body):
                    s.sendall(body[sent : sent + 256])  # 256 B per 0.25 s: ~1 KB/s
                    sent += 256
                    try:
                        answer = s.recv(4096)
                    except TimeoutError:
                        continue
                    seen[int(answer.split()[1]) if answer.startswith(b"HTTP/") else 0] += 1
                    break
        except OSError:
            seen["reset"] += 1
            time.sleep(0.1)


def phase_slow(url: str, port: int, files: dict[str, bytes], seconds: float) -> dict:
    stop, slow = threading.Event(), collections.Counter()
    body = multipart(files)
    attackers = [
        threading.Thread(target=slow_attacker, args=(port, body, stop, slow)) for _ in range(9)
    ]
    for t in attackers:
        t.start()
    time.sleep(1.0)  # every attacker connected and trickling
    normal: collections.Counter = collections.Counter()
    end = time.monotonic() + seconds
    with httpx.Client(timeout=30) as c:
        while time.monotonic() < end:
            normal[c.post(f"{url}/v1/segment", files=files).status_code] += 1
    stop.set()
    for t in attackers:
        t.join(timeout=10)
    return {"normal": normal, "slow": slow}


# --- phase 2 ------------------------------------------------------------------------------
def phase_overload(url: str, files: dict[str, bytes], seconds: float, clients: int) -> dict:
    end = time.monotonic() + seconds

    def client(_: int) -> tuple[collections.Counter, list[float]]:
        seen, ok_latency = collections.Counter(), []
        with httpx.Client(timeout=60) as c:
            while time.monotonic() < end:
                t0 = time.monotonic()
                try:
                    r = c.post(f"{url}/v1/segment", files=files)
                except httpx.HTTPError as exc:
                    seen[type(exc).__name__] += 1
                    continue
                seen[r.status_code] += 1
                if r.status_code == 200:
                    ok_latency.append(time.monotonic() - t0)
        return seen, ok_latency

    total, latency = collections.Counter(), []
    with ThreadPoolExecutor(clients) as pool:
        for seen, lat in pool.map(client, range(clients)):
            total += seen
            latency += lat
    return {"answers": total, "ok_latency": sorted(latency), "seconds": seconds}


# --- phase 3 ------------------------------------------------------------------------------
def big_upload(mib: float) -> bytes:
    """The sample scene upscaled to an uncompressed RGB PNG of about ``mib`` MiB: a
    high-resolution camera frame, the costliest upload within the limits."""
    pixels = int(mib * 1024 * 1024 / 3)
    w = int((pixels * 4 / 3) ** 0.5)
    h = pixels // w
    scene = cv2.imread(str(SAMPLE / "rgb.png"), cv2.IMREAD_COLOR)
    frame = cv2.resize(scene, (w, h), interpolation=cv2.INTER_LINEAR)
    ok, png = cv2.imencode(".png", frame, [cv2.IMWRITE_PNG_COMPRESSION, 0])
    assert ok
    return png.tobytes()


def phase_big(url: str, rgb: bytes, n: int) -> collections.Counter:
    def one(_: int) -> int | str:
        try:
            r = httpx.post(f"{url}/v1/segment", files={"rgb": ("big.png", rgb)}, timeout=120)
            return r.status_code
        except httpx.HTTPError as exc:
            return type(exc).__name__

    with ThreadPoolExecutor(n) as pool:
        return collections.Counter(pool.map(one, range(n)))


# --- phase 4 ------------------------------------------------------------------------------
def npy(header: str, payload: bytes = b"") -> bytes:
    header += " " * ((-(len(header) + 11)) % 64) + "\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header.encode() + payload


def png_claiming(width: int, height: int, bit_depth: int = 8, colour: int = 2) -> bytes:
    ihdr = b"IHDR" + struct.pack(">IIBBBBB", width, height, bit_depth, colour, 0, 0, 0)
    idat = zlib.compress(b"\x00" * 64)
    chunks = [ihdr, b"IDAT" + idat, b"IEND"]
    out = b"\x89PNG\r\n\x1a\n"
    for c in chunks:
        out += struct.pack(">I", len(c) - 4) + c + struct.pack(">I", zlib.crc32(c))
    return out


def crafted(files: dict[str, bytes]) -> list[tuple[str, Callable[[str, int], int]]]:
    """(name, send) pairs; ``send(url, port)`` returns the status (0: no answer expected)."""

    def form(**parts: bytes) -> Callable[[str, int], int]:
        return lambda url, _: (
            httpx.post(
                f"{url}/v1/segment", files={k: (k, v) for k, v in parts.items()}, timeout=60
            ).status_code
        )

    f4 = "'descr': '<f4', 'fortran_order': False"
    rgb = files["rgb"]
    tiff = b"II*\x00" + struct.pack("<I", 8) + struct.pack("<H", 2)
    tiff += struct.pack("<HHII", 256, 4, 1, 200_000) + struct.pack("<HHII", 257, 4, 1, 200_000)
    return [
        (
            "npy shape (100, 100, 1e9)",
            form(depth=npy(f"{{{f4}, 'shape': (100, 100, 1000000000)}}")),
        ),
        (
            "npy dtype V1000000000",
            form(depth=npy("{'descr': '|V1000000000', 'fortran_order': False, 'shape': (10, 10)}")),
        ),
        ("npy shape (1e6, 1e6)", form(depth=npy(f"{{{f4}, 'shape': (1000000, 1000000)}}"))),
        ("npy truncated data", form(depth=npy(f"{{{f4}, 'shape': (480, 640)}}", b"\x00" * 999))),
        ("npy broken header", form(depth=npy("{'descr': '<f4', 'shape': (4"))),
        (
            "npy object dtype",
            form(depth=npy("{'descr': '|O', 'fortran_order': False, 'shape': (4, 4)}")),
        ),
        ("PNG header 100000x100000", form(rgb=png_claiming(100_000, 100_000))),
        ("PNG 16-bit depth header 65535x65535", form(depth=png_claiming(65535, 65535, 16, 0))),
        ("TIFF header 200000x200000", form(depth=tiff)),
        ("PNG truncated", form(rgb=rgb[: len(rgb) // 2])),
        ("JPEG without frame header", form(rgb=b"\xff\xd8\xff\xe0" + b"\x00" * 64 + b"\xff\xd9")),
        ("garbage rgb", form(rgb=os.urandom(4096))),
        ("garbage depth", form(depth=os.urandom(4096))),
        (
            "1x1 greyscale PNG",
            form(rgb=cv2.imencode(".png", np.zeros((1, 1), np.uint8))[1].tobytes()),
        ),
        ("empty part", form(rgb=b"")),
        ("unknown field", form(rgb=rgb, ir=b"x")),
        (
            "urlencoded",
            lambda url, _: httpx.post(f"{url}/v1/segment", data={"rgb": "x"}).status_code,
        ),
        (
            "multipart without boundary",
            lambda url, _: (
                httpx.post(
                    f"{url}/v1/segment",
                    content=b"x",
                    headers={"content-type": "multipart/form-data"},
                ).status_code
            ),
        ),
        (
            "multipart garbage",
            lambda url, _: (
                httpx.post(
                    f"{url}/v1/segment",
                    content=os.urandom(2048),
                    headers={"content-type": "multipart/form-data; boundary=x"},
                ).status_code
            ),
        ),
        ("Content-Length 10 GB", lambda _, port: raw_status(port, head(10 * 1024**3))),
        ("HTTP garbage", lambda _, port: raw_status(port, b"\x16\x03\x01\x00\xa5\x01\x00\r\n\r\n")),
        (
            "header line of 64 KiB",
            lambda _, port: raw_status(
                port, b"GET /healthz HTTP/1.1\r\nX-Big: " + b"a" * 65536 + b"\r\n\r\n"
            ),
        ),
        (
            "disconnect mid-upload",
            lambda _, port: raw_status(
                port, head(len(multipart(files))) + multipart(files)[:5000], close_after=True
            ),
        ),
    ]


def metric_5xx(url: str) -> dict[str, float]:
    out: dict[str, float] = collections.defaultdict(float)
    for line in httpx.get(f"{url}/metrics", timeout=10).text.splitlines():
        if line.startswith("mmrnet_requests_total{") and 'code="5' in line:
            code = line.split('code="')[1][:3]
            out[code] += float(line.rsplit(" ", 1)[1])
    return dict(out)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", type=Path, default=REPO / "models" / "mmrnet_default.onnx")
    p.add_argument("--slow-s", type=float, default=10.0, help="phase 1 duration")
    p.add_argument("--overload-s", type=float, default=30.0, help="phase 2 duration")
    p.add_argument("--clients", type=int, default=30, help="phase 2 clients")
    p.add_argument("--big", type=int, default=9, help="phase 3 concurrent uploads")
    p.add_argument("--big-mib", type=float, default=31.0, help="phase 3 upload size")
    args = p.parse_args()

    print(f"{machine()} at start")
    files = {"rgb": (SAMPLE / "rgb.png").read_bytes(), "depth": (SAMPLE / "depth.png").read_bytes()}
    big = big_upload(args.big_mib)
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    with service(args.model, port) as (proc, log):
        sampler = RssSampler(proc.pid)
        with httpx.Client(timeout=30) as c:
            for _ in range(3):
                assert c.post(f"{url}/v1/segment", files=files).status_code == 200
        time.sleep(1.0)
        baseline = rss_mb(proc.pid)
        print(f"service pid {proc.pid} on {url}; baseline RSS {baseline:.0f} MB")

        slow = phase_slow(url, port, files, args.slow_s)
        n = slow["normal"]
        rate = n[200] / max(sum(n.values()), 1)
        print(f"\n1. slow uploads ({args.slow_s:g} s, 9 attackers at ~1 KB/s + 1 normal client)")
        print(f"   normal answers {dict(n)}; attackers cut off with {dict(slow['slow'])}")

        over = phase_overload(url, files, args.overload_s, args.clients)
        a, lat = over["answers"], over["ok_latency"]
        p50 = lat[len(lat) // 2] if lat else float("nan")
        p99 = lat[int(len(lat) * 0.99)] if lat else float("nan")
        print(f"\n2. overload ({args.clients} clients without backoff, {args.overload_s:g} s)")
        print(
            f"   answers {dict(a)}; {a[200] / args.overload_s:.2f} ok/s, "
            f"ok latency p50 {p50:.2f} s, p99 {p99:.2f} s"
        )

        time.sleep(2.0)
        before_big = rss_mb(proc.pid)
        sampler.reset()
        big_answers = phase_big(url, big, args.big)
        peak = sampler.peak
        time.sleep(3.0)
        after = rss_mb(proc.pid)
        print(f"\n3. {args.big} concurrent uploads of {len(big) / 2**20:.1f} MiB")
        print(
            f"   answers {dict(big_answers)}; RSS before {before_big:.0f} MB, peak {peak:.0f} MB "
            f"(+{peak - before_big:.0f}), 3 s after {after:.0f} MB (+{after - before_big:.0f})"
        )

        print("\n4. crafted files")
        crafted_answers = collections.Counter()
        for name, send in crafted(files):
            status = send(url, port)
            crafted_answers[status] += 1
            print(f"   {status:3d}  {name}")
        time.sleep(0.5)
        server_5xx = metric_5xx(url)
        sampler.stop()
        alive = proc.poll() is None and httpx.get(f"{url}/healthz", timeout=5).status_code == 200

    client_5xx = sum(
        v
        for d in (n, a, big_answers, crafted_answers)
        for k, v in d.items()
        if isinstance(k, int) and k >= 500 and k != 503
    )
    print(f"\nload average {load_average()} at the end")
    print("\nsummary")
    print(f"  normal-traffic success rate during the slow-upload attack: {rate:.3f} (goal >= 0.95)")
    print(
        f"  accepted requests that hit 504 under overload: {a[504]} (goal 0); "
        f"refused at once with 503: {a[503]}"
    )
    print(
        f"  RSS: baseline {baseline:.0f} MB; big-upload burst peak {peak:.0f} MB "
        f"(+{peak - baseline:.0f}), after it {after:.0f} MB (+{after - baseline:.0f})"
    )
    print(
        f"  5xx other than 503 seen by clients: {client_5xx} (goal 0); the service's own "
        f"count by code: {server_5xx or 'none'} (503 = refusals with Retry-After)"
    )
    print(f"  service alive at the end: {alive}; its log: {log}")
    ok = rate >= 0.95 and a[504] == 0 and client_5xx == 0 and alive
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
