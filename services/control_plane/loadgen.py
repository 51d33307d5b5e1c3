"""A small closed-loop HTTP/1.1 load generator (asyncio, keep-alive, one connection per client).

Written on raw streams rather than an HTTP client library so that on a small machine the load
generator costs less CPU than the server it measures.
"""
from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass, field

import numpy as np


@dataclass
class LoadResult:
    latencies_s: list[float] = field(default_factory=list)
    statuses: dict[int, int] = field(default_factory=dict)
    errors: list[str] = field(default_factory=list)
    wall_s: float = 0.0

    @property
    def n(self) -> int:
        return len(self.latencies_s)

    def summary(self) -> dict:
        a = np.asarray(self.latencies_s) * 1e3
        pct = (lambda q: round(float(np.percentile(a, q)), 3)) if a.size else (lambda q: None)
        non200 = sum(v for k, v in self.statuses.items() if k != 200)
        return {"requests": self.n, "ok": self.statuses.get(200, 0), "errors": len(self.errors) + non200,
                "statuses": {str(k): v for k, v in sorted(self.statuses.items())},
                "error_samples": self.errors[:5], "wall_s": round(self.wall_s, 3),
                "rps": round(self.n / self.wall_s, 1) if self.wall_s else None,
                "latency_ms": {"p50": pct(50), "p90": pct(90), "p99": pct(99),
                               "max": round(float(a.max()), 3) if a.size else None,
                               "mean": round(float(a.mean()), 3) if a.size else None}}


async def _client(host: str, port: int, path: str, count: int, res: LoadResult, start: asyncio.Event,
                  preconnect: bool) -> None:
    req = (f"GET {path} HTTP/1.1\r\nHost: {host}:{port}\r\nAccept: application/json\r\n"
           f"Connection: keep-alive\r\n\r\n").encode()
    reader = writer = None
    if preconnect:
        try:
            reader, writer = await asyncio.open_connection(host, port)
        except OSError as e:
            res.errors.append(f"connect: {e}")
    await start.wait()
    for _ in range(count):
        t0 = time.perf_counter()
        try:
            if writer is None:
                reader, writer = await asyncio.open_connection(host, port)
            writer.write(req)
            head = await reader.readuntil(b"\r\n\r\n")
            lines = head.split(b"\r\n")
            status = int(lines[0].split()[1])
            length = 0
            close = False
            for ln in lines[1:]:
                k, _, v = ln.partition(b":")
                k = k.strip().lower()
                if k == b"content-length":
                    length = int(v.strip())
                elif k == b"connection" and v.strip().lower() == b"close":
                    close = True
            if length:
                await reader.readexactly(length)
            res.latencies_s.append(time.perf_counter() - t0)
            res.statuses[status] = res.statuses.get(status, 0) + 1
            if close:
                writer.close()
                reader = writer = None
        except (OSError, asyncio.IncompleteReadError, ValueError, IndexError) as e:
            res.latencies_s.append(time.perf_counter() - t0)
            res.errors.append(f"{type(e).__name__}: {e}")
            if writer is not None:
                writer.close()
            reader = writer = None
    if writer is not None:
        writer.close()


async def _run(host: str, port: int, path: str, requests: int, concurrency: int, preconnect: bool) -> LoadResult:
    res = LoadResult()
    start = asyncio.Event()
    per = [requests // concurrency + (1 if i < requests % concurrency else 0) for i in range(concurrency)]
    tasks = [asyncio.create_task(_client(host, port, path, n, res, start, preconnect)) for n in per if n]
    await asyncio.sleep(0.5 if preconnect else 0)
    t0 = time.perf_counter()
    start.set()
    await asyncio.gather(*tasks)
    res.wall_s = time.perf_counter() - t0
    return res


def run_load(url: str, path: str, requests: int = 1000, concurrency: int = 50, preconnect: bool = True) -> LoadResult:
    """``requests`` GETs of ``path`` from ``concurrency`` clients, each on its own keep-alive connection
    (opened before the clock starts when ``preconnect``; else the first request of each pays the connect)."""
    from urllib.parse import urlparse

    u = urlparse(url)
    host, port = u.hostname or "127.0.0.1", u.port or 80
    try:
        import uvloop

        return uvloop.run(_run(host, port, path, requests, concurrency, preconnect))
    except ImportError:
        return asyncio.run(_run(host, port, path, requests, concurrency, preconnect))
