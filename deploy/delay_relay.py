"""A TCP relay that adds one-way delay (and jitter) in each direction: netem in user space.

Used by ``deploy/netns.py`` when the kernel has no ``sch_netem`` (``tc qdisc add ... netem``
answers "Specified qdisc kind is unknown", as in the Firecracker VMs these tests run in).
It runs inside an edge namespace, listens on the router's address there, and forwards every
connection across the veth to the router in the hub. Bytes are passed through untouched (TLS
stays end to end: the client still verifies the router's certificate); each chunk read is held
until ``arrival + delay ± jitter`` and never overtakes an earlier one (TCP order is kept, so
jitter only ever stretches gaps, like netem with a rate or a pfifo child).

    python -m deploy.delay_relay --listen 10.231.7.2:7447 --to 10.231.7.5:7447 --delay-ms 10 --jitter-ms 2

Prints one ready line; SIGTERM or SIGINT stops it.
"""
from __future__ import annotations

import argparse
import asyncio
import random
import signal
import sys
import time


def _split(hostport: str) -> tuple[str, int]:
    host, _, port = hostport.rpartition(":")
    return host.strip("[]"), int(port)


class Relay:
    def __init__(self, to: tuple[str, int], delay_s: float, jitter_s: float, seed: int | None = None):
        self.to = to
        self.delay_s = delay_s
        self.jitter_s = jitter_s
        self.rng = random.Random(seed)
        self.connections = 0

    def _due(self, last: float) -> float:
        d = self.delay_s + (self.rng.uniform(-self.jitter_s, self.jitter_s) if self.jitter_s > 0 else 0.0)
        return max(last, time.monotonic() + max(0.0, d))

    async def _pump(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        q: asyncio.Queue = asyncio.Queue()

        async def read():
            last = 0.0
            try:
                while True:
                    data = await reader.read(65536)
                    if not data:
                        break
                    last = self._due(last)
                    q.put_nowait((last, data))
            except (ConnectionError, OSError):
                pass
            finally:
                q.put_nowait((self._due(last), b""))

        async def write():
            try:
                while True:
                    due, data = await q.get()
                    wait = due - time.monotonic()
                    if wait > 0:
                        await asyncio.sleep(wait)
                    if not data:
                        break
                    writer.write(data)
                    await writer.drain()
            except (ConnectionError, OSError):
                pass
            finally:
                try:
                    writer.close()
                except Exception:
                    pass

        await asyncio.gather(read(), write())

    async def handle(self, down_r: asyncio.StreamReader, down_w: asyncio.StreamWriter) -> None:
        self.connections += 1
        try:
            up_r, up_w = await asyncio.wait_for(asyncio.open_connection(*self.to), timeout=5)
        except (OSError, asyncio.TimeoutError):
            down_w.close()  # the router is down: the client sees a refused link and retries
            return
        await asyncio.gather(self._pump(down_r, up_w), self._pump(up_r, down_w))


async def serve(listen: str, to: str, delay_ms: float, jitter_ms: float, seed: int | None) -> None:
    relay = Relay(_split(to), delay_ms / 1e3, jitter_ms / 1e3, seed)
    host, port = _split(listen)
    server = await asyncio.start_server(relay.handle, host, port, reuse_address=True)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    print(f"delay-relay: ready listen={listen} to={to} delay_ms={delay_ms} jitter_ms={jitter_ms}", flush=True)
    async with server:
        await stop.wait()
    print(f"delay-relay: closed after {relay.connections} connections", file=sys.stderr, flush=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deploy.delay_relay", description=__doc__.splitlines()[0])
    p.add_argument("--listen", required=True, help="HOST:PORT to accept on")
    p.add_argument("--to", required=True, help="HOST:PORT to forward to")
    p.add_argument("--delay-ms", type=float, default=0.0, help="one-way delay added in each direction")
    p.add_argument("--jitter-ms", type=float, default=0.0, help="uniform ± jitter on the delay")
    p.add_argument("--seed", type=int, default=None)
    a = p.parse_args(argv)
    asyncio.run(serve(a.listen, a.to, a.delay_ms, a.jitter_ms, a.seed))
    return 0


if __name__ == "__main__":
    sys.exit(main())
