"""The reference `cdc bench service` compares against: a bare zenoh fan-out/fan-in round.

The same bus set-up as a service run: an embedded router in this process, ``P`` client processes
started and scheduled like edge processes (``nice``, SCHED_BATCH), one message of the run's
observation size to each per round; each answers with a small message straight from its
callback (no decoding, no controller); the collector (a client, like the world) waits for all
answers. What a round costs here is what the bus and the OS charge for one step's fan-out and
fan-in on this machine, before any emulator work.

``python -m services.experiments.fanout --echo ENDPOINT INDEX`` is the echo process.
"""
from __future__ import annotations

import subprocess
import sys
import threading
import time

import numpy as np

KEY = "cdc-bench-fanout"


def _echo(endpoint: str, index: int) -> int:
    from services.bus.session import BLOCK, client

    session = client(endpoint)
    pub = session.declare_publisher(f"{KEY}/up/{index}", congestion_control=BLOCK)
    done = threading.Event()

    def on_sample(sample):
        data = sample.payload.to_bytes()
        if data[:4] == b"quit":
            done.set()
            return
        pub.put(data[:64])

    session.declare_subscriber(f"{KEY}/down/{index}", on_sample)
    session.declare_subscriber(f"{KEY}/down/all", on_sample)
    session.liveliness().declare_token(f"{KEY}/alive/{index}")
    done.wait(600)
    session.close()
    return 0


def bare_round(processes: int, rounds: int = 200, period_s: float = 0.05, payload_bytes: int = 4096) -> dict:
    """Round-trip percentiles (ms) of ``rounds`` fan-out/fan-in rounds over ``processes`` echoes."""
    from services.bus.session import BLOCK, client, open_router
    from services.runner.service import EDGE_NICE, edge_scheduling

    router, endpoint = open_router()
    session = client(endpoint)
    alive: set[str] = set()
    answers: list[int] = []
    cond = threading.Condition()

    def on_token(sample):
        alive.add(str(sample.key_expr))

    def on_answer(sample):
        with cond:
            answers.append(time.perf_counter_ns())
            cond.notify()

    session.liveliness().declare_subscriber(f"{KEY}/alive/*", on_token, history=True)
    session.declare_subscriber(f"{KEY}/up/*", on_answer)
    pubs = [session.declare_publisher(f"{KEY}/down/{k}", congestion_control=BLOCK) for k in range(processes)]
    procs = []
    try:
        for k in range(processes):
            p = subprocess.Popen(["nice", "-n", str(EDGE_NICE), sys.executable, "-m", "services.experiments.fanout", "--echo",
                                  endpoint, str(k)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            edge_scheduling(p.pid)
            procs.append(p)
        deadline = time.monotonic() + 60
        while len(alive) < processes and time.monotonic() < deadline:
            time.sleep(0.05)
        if len(alive) < processes:
            raise RuntimeError(f"bare round: only {len(alive)} of {processes} echo processes came up")
        time.sleep(1.0)
        payload = bytes(payload_bytes)
        lat, lost = [], 0
        start = time.perf_counter()
        for r in range(rounds):
            t0 = start + r * period_s
            while time.perf_counter() < t0:
                time.sleep(min(0.001, max(0.0, t0 - time.perf_counter())))
            with cond:
                answers.clear()
            a = time.perf_counter_ns()
            for pub in pubs:
                pub.put(payload)
            with cond:
                ok = cond.wait_for(lambda: len(answers) >= processes, timeout=1.0)
                last = answers[-1] if answers else a
            if not ok:
                lost += 1
                continue
            lat.append((last - a) / 1e6)
    finally:
        try:
            session.put(f"{KEY}/down/all", b"quit")
        except Exception:
            pass
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5)
        session.close()
        router.close()
    out = {"processes": processes, "rounds": rounds, "payload_bytes": payload_bytes, "timed_out_rounds": lost}
    if lat:
        q = np.percentile(lat, [50, 90, 99])
        out.update(p50=round(float(q[0]), 3), p90=round(float(q[1]), 3), p99=round(float(q[2]), 3),
                   max=round(max(lat), 3))
    return out


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "--echo":
        sys.exit(_echo(sys.argv[2], int(sys.argv[3])))
    print("usage: python -m services.experiments.fanout --echo ENDPOINT INDEX", file=sys.stderr)
    sys.exit(2)
