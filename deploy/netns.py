"""One experiment across network namespaces: a hub "host" and edge "hosts" joined by veth pairs.

Topology (``Topology(edges=E, delay_ms=D, jitter_ms=J)``; ``<t>`` is a per-instance tag from
this process's PID, ``B`` a free third octet)::

    root ns (launcher, recorder)
      c<t>r 10.231.B.1/30 ──veth── c<t>h 10.231.B.2/30   ns cdc<t>-hub: cdc router (:7447),
                                                                        world, channel, cloud
      hub: c<t>h<k> 10.231.B.(4k+5)/30 ──veth── c<t>e<k> 10.231.B.(4k+6)/30   ns cdc<t>-e<k>: edge/j, j % E == k

Every process dials the router at one address, ``10.231.B.2:7447`` (the hub's address on the
launcher's link, also in the router certificate's subjectAltName): the hub owns it, the
launcher reaches it over its veth, and each edge namespace routes it over its own veth to the
hub. Link delay: ``tc qdisc ... netem delay D J`` on both ends of every hub–edge veth (D one
way, each direction) where the kernel has ``sch_netem``; where it has not (these test VMs), a
user-space relay (:mod:`deploy.delay_relay`) in each edge namespace holds ``10.231.B.2:7447``
there and forwards across the veth with the same delay. The launcher's link is never delayed.

``run_across_namespaces(cfg, delay_ms=..., tls=True)`` sets it all up, starts ``cdc router`` in
the hub (TLS + access control from :mod:`deploy.security` when ``tls``), runs the experiment
with :func:`services.runner.service.run_service`, and always tears down: router, relays, any
process left in the namespaces (by PID), the namespaces and the veths.

    python -m deploy.netns check
    python -m deploy.netns run --agents 16 --edge-processes 2 --steps 20 --delay-ms 10 --jitter-ms 2

Needs root (``ip netns``). Addresses are 10.231.B.0/24, only on the veths made here.
"""
from __future__ import annotations

import argparse
import itertools
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

ROUTER_PORT = 7447
REPO = Path(__file__).resolve().parent.parent
_counter = itertools.count()


class NetnsError(RuntimeError):
    pass


def _run(args: list[str], check: bool = True, timeout: float = 20) -> subprocess.CompletedProcess:
    p = subprocess.run(args, capture_output=True, text=True, timeout=timeout)
    if check and p.returncode != 0:
        raise NetnsError(f"{' '.join(args)}: {(p.stderr or p.stdout).strip()}")
    return p


def _ns(ns: str, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    return _run(["ip", "netns", "exec", ns, *args], check=check)


def netns_support() -> str | None:
    """``None`` if network namespaces can be made here, else why not (for a test's skip)."""
    if os.name != "posix" or not hasattr(os, "geteuid"):
        return "network namespaces need Linux"
    if os.geteuid() != 0:
        return "network namespaces need root (ip netns add)"
    if shutil.which("ip") is None:
        return "the `ip` command (iproute2) is missing"
    name = f"cdcprobe{os.getpid()}{next(_counter)}"
    try:
        p = _run(["ip", "netns", "add", name], check=False)
        if p.returncode != 0:
            return f"`ip netns add` failed: {p.stderr.strip()}"
        p = _run(["ip", "link", "add", f"{name[:11]}a", "netns", name, "type", "veth", "peer", "name",
                  f"{name[:11]}b", "netns", name], check=False)
        if p.returncode != 0:
            return f"veth pairs unavailable: {p.stderr.strip()}"
        return None
    except (OSError, subprocess.TimeoutExpired) as e:
        return f"`ip netns` unusable: {e}"
    finally:
        _run(["ip", "netns", "del", name], check=False)


_NETEM: bool | None = None


def netem_support() -> bool:
    """Whether ``tc qdisc add ... netem`` works (the kernel has sch_netem). Probed once."""
    global _NETEM
    if _NETEM is None:
        _NETEM = False
        if shutil.which("tc") is not None and netns_support() is None:
            name = f"cdcnetem{os.getpid()}{next(_counter)}"
            try:
                _run(["ip", "netns", "add", name])
                _run(["ip", "link", "add", "nta", "netns", name, "type", "veth", "peer", "name", "ntb",
                      "netns", name])
                _NETEM = _ns(name, "tc", "qdisc", "add", "dev", "nta", "root", "netem", "delay", "1ms",
                             check=False).returncode == 0
            except (NetnsError, OSError, subprocess.TimeoutExpired):
                _NETEM = False
            finally:
                _run(["ip", "netns", "del", name], check=False)
    return _NETEM


def _used_octets() -> set[int]:
    out = _run(["ip", "-o", "-4", "addr", "show"], check=False).stdout
    return {int(m.group(1)) for m in re.finditer(r"inet 10\.231\.(\d+)\.", out)}


@dataclass
class EdgeLink:
    ns: str
    hub_if: str
    edge_if: str
    hub_addr: str
    edge_addr: str
    relay: subprocess.Popen | None = None


@dataclass
class Topology:
    """Namespaces + veths; a context manager that always tears down what it made."""
    edges: int = 2
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    use_netem: bool | None = None  # None: netem where the kernel has it, else the user-space relay
    log_dir: str | Path | None = None
    tag: str = field(default_factory=lambda: f"{os.getpid()}{chr(97 + next(_counter) % 26)}")
    octet: int = -1
    hub: str = ""
    links: list[EdgeLink] = field(default_factory=list)
    delay_method: str = "none"
    _made_ns: list[str] = field(default_factory=list)
    _made_links: list[str] = field(default_factory=list)

    # ------------------------------------------------------------------ addresses
    @property
    def router_addr(self) -> str:
        return f"10.231.{self.octet}.2"

    @property
    def launcher_addr(self) -> str:
        return f"10.231.{self.octet}.1"

    @property
    def namespaces(self) -> list[str]:
        return [self.hub, *(l.ns for l in self.links)]

    def prefix(self, ns: str) -> list[str]:
        return ["ip", "netns", "exec", ns]

    def wrap(self, name: str) -> list[str]:
        """Launch's ``wrap``: world/channel/cloud in the hub, edge/k in edge namespace k % E."""
        if name.startswith("edge/"):
            return self.prefix(self.links[int(name.split("/", 1)[1]) % len(self.links)].ns)
        return self.prefix(self.hub)

    # ------------------------------------------------------------------ set up / tear down
    def __enter__(self) -> "Topology":
        try:
            self.up()
        except BaseException:
            self.down()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.down()

    def _add_ns(self, name: str) -> None:
        _run(["ip", "netns", "add", name])
        self._made_ns.append(name)
        _ns(name, "ip", "link", "set", "lo", "up")

    def up(self) -> None:
        if not 1 <= self.edges <= 62:
            raise ValueError(f"edges: 1-62 edge namespaces, got {self.edges}")
        why = netns_support()
        if why:
            raise NetnsError(why)
        used = _used_octets()
        start = os.getpid() % 250
        self.octet = next((o for o in ((start + i) % 250 + 1 for i in range(250)) if o not in used), -1)
        if self.octet < 0:
            raise NetnsError("no free 10.231.B.0/24 for the topology")
        t, b = self.tag, self.octet
        self.hub = f"cdc{t}-hub"
        self._add_ns(self.hub)
        # Launcher (root ns) <-> hub.
        r_if, h_if = f"c{t}r", f"c{t}h"
        _run(["ip", "link", "add", r_if, "type", "veth", "peer", "name", h_if, "netns", self.hub])
        self._made_links.append(r_if)
        _run(["ip", "addr", "add", f"{self.launcher_addr}/30", "dev", r_if])
        _run(["ip", "link", "set", r_if, "up"])
        _ns(self.hub, "ip", "addr", "add", f"{self.router_addr}/30", "dev", h_if)
        _ns(self.hub, "ip", "link", "set", h_if, "up")
        netem = False
        if self.delay_ms > 0 or self.jitter_ms > 0:
            netem = netem_support() if self.use_netem is None else self.use_netem
            self.delay_method = "netem" if netem else "relay"
        for k in range(self.edges):
            ns = f"cdc{t}-e{k}"
            self._add_ns(ns)
            link = EdgeLink(ns, f"c{t}h{k}", f"c{t}e{k}", f"10.231.{b}.{4 * k + 5}", f"10.231.{b}.{4 * k + 6}")
            self.links.append(link)
            _run(["ip", "link", "add", link.hub_if, "netns", self.hub, "type", "veth", "peer", "name",
                  link.edge_if, "netns", ns])
            _ns(self.hub, "ip", "addr", "add", f"{link.hub_addr}/30", "dev", link.hub_if)
            _ns(self.hub, "ip", "link", "set", link.hub_if, "up")
            _ns(ns, "ip", "addr", "add", f"{link.edge_addr}/30", "dev", link.edge_if)
            _ns(ns, "ip", "link", "set", link.edge_if, "up")
            if self.delay_method == "relay":
                # The router's address is local here: the relay holds it and forwards over the veth.
                _ns(ns, "ip", "addr", "add", f"{self.router_addr}/32", "dev", "lo")
                link.relay = self._start_relay(link)
            else:
                _ns(ns, "ip", "route", "add", f"{self.router_addr}/32", "via", link.hub_addr)
                if netem:
                    d = [f"{self.delay_ms:g}ms"] + ([f"{self.jitter_ms:g}ms"] if self.jitter_ms > 0 else [])
                    _ns(self.hub, "tc", "qdisc", "add", "dev", link.hub_if, "root", "netem", "delay", *d)
                    _ns(ns, "tc", "qdisc", "add", "dev", link.edge_if, "root", "netem", "delay", *d)
        for link in self.links:
            if link.relay is not None:
                _wait_ready(link.relay, 20, f"delay relay in {link.ns}")

    def _start_relay(self, link: EdgeLink) -> subprocess.Popen:
        log = open(Path(self.log_dir) / f"relay-{link.ns}.log", "ab") if self.log_dir else subprocess.DEVNULL
        try:
            return subprocess.Popen(
                [*self.prefix(link.ns), sys.executable, "-m", "deploy.delay_relay",
                 "--listen", f"{self.router_addr}:{ROUTER_PORT}", "--to", f"{link.hub_addr}:{ROUTER_PORT}",
                 "--delay-ms", str(self.delay_ms), "--jitter-ms", str(self.jitter_ms)],
                stdout=subprocess.PIPE, stderr=log, cwd=str(REPO), start_new_session=True)
        finally:
            if log is not subprocess.DEVNULL:
                log.close()

    def pids(self) -> list[int]:
        """PIDs of every process now running in this topology's namespaces."""
        out = []
        for ns in self._made_ns:
            p = _run(["ip", "netns", "pids", ns], check=False)
            out += [int(x) for x in p.stdout.split() if x.isdigit()]
        return out

    def down(self) -> None:
        for link in self.links:
            p = link.relay
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(timeout=3)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(timeout=5)
            if p is not None and p.stdout:
                p.stdout.close()
        # Anything still running in our namespaces was started by us: end it by PID.
        for sig in (signal.SIGTERM, signal.SIGKILL):
            left = self.pids()
            if not left:
                break
            for pid in left:
                try:
                    os.kill(pid, sig)
                except ProcessLookupError:
                    pass
            deadline = time.monotonic() + 3
            while self.pids() and time.monotonic() < deadline:
                time.sleep(0.05)
        for ns in reversed(self._made_ns):
            _run(["ip", "netns", "del", ns], check=False)
        for ifname in self._made_links:  # gone with its peer's namespace; make sure
            if _run(["ip", "link", "show", ifname], check=False).returncode == 0:
                _run(["ip", "link", "del", ifname], check=False)
        self._made_ns.clear()
        self._made_links.clear()

    def describe(self) -> dict:
        return {"hub": self.hub, "edges": [l.ns for l in self.links], "router": f"{self.router_addr}:{ROUTER_PORT}",
                "launcher_addr": self.launcher_addr, "links": [{"ns": l.ns, "hub": l.hub_addr, "edge": l.edge_addr}
                                                               for l in self.links],
                "delay_ms": self.delay_ms, "jitter_ms": self.jitter_ms, "delay_method": self.delay_method}


def _wait_ready(proc: subprocess.Popen, timeout: float, what: str) -> str:
    from deploy.router_proc import _readline

    line = _readline(proc, timeout)
    if "ready" not in line:
        raise NetnsError(f"{what}: not ready within {timeout:.0f}s (exit {proc.poll()}, got {line.strip()!r})")
    return line


_OURS = re.compile(r"^cdc(\d+)[a-z]-(hub|e\d+)$")


def cleanup_stale() -> list[str]:
    """Delete namespaces this module made in a process that has died (a SIGKILLed test, say):
    names ``cdc<pid><letter>-hub`` / ``-e<k>`` whose ``<pid>`` no longer runs. Returns them."""
    removed = []
    out = _run(["ip", "netns", "list"], check=False).stdout
    for line in out.splitlines():
        name = line.split()[0] if line.split() else ""
        m = _OURS.match(name)
        if not m or Path(f"/proc/{m.group(1)}").exists():
            continue
        for pid in (int(x) for x in _run(["ip", "netns", "pids", name], check=False).stdout.split() if x.isdigit()):
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        _run(["ip", "netns", "del", name], check=False)
        removed.append(name)
    return removed


# ---------------------------------------------------------------------- one experiment
def run_across_namespaces(cfg, delay_ms: float = 10.0, jitter_ms: float = 0.0, tls: bool = True,
                          edge_namespaces: int = 2, run_dir: str | Path | None = None, run_id: str | None = None,
                          router_restart_at: int | None = None, restart_down_s: float = 0.5,
                          faults=None, use_netem: bool | None = None, on_topology=None, **kwargs) -> dict:
    """Run ``cfg`` (service mode) with the router, world, channel and cloud in the hub namespace
    and edge process k in edge namespace ``k % edge_namespaces``; returns the run summary plus
    ``summary["deploy"]`` (topology, delay method, security, router restarts, PIDs used).

    ``router_restart_at``: SIGKILL the router at that step and restart it ``restart_down_s`` later.
    ``on_topology(topo)`` is called once the namespaces are up (tests record PIDs there).
    The run's CA and keys live in a private temp dir that is removed afterwards; the rendered
    profiles (paths only, no keys) are copied to ``<run_dir>/deploy/`` for the record."""
    import tempfile

    run_id = run_id or uuid.uuid4().hex[:12]
    run_dir = Path(run_dir or Path("runs") / run_id)
    work = run_dir / "deploy"  # logs and, afterwards, the rendered profiles (no keys)
    work.mkdir(parents=True, exist_ok=True)
    secrets = Path(tempfile.mkdtemp(prefix=f"cdc-bus-{run_id}-"))  # CA, keys: removed after the run
    try:
        return _run_in_namespaces(cfg, delay_ms, jitter_ms, tls, edge_namespaces, run_dir, run_id, work, secrets,
                                  router_restart_at, restart_down_s, faults, use_netem, on_topology, kwargs)
    finally:
        for name in ("router.json5", "client.json5", "client-tcp.json5"):
            if (secrets / name).exists():
                shutil.copy(secrets / name, work / name)
        shutil.rmtree(secrets, ignore_errors=True)


def _run_in_namespaces(cfg, delay_ms, jitter_ms, tls, edge_namespaces, run_dir, run_id, work, secrets,
                       router_restart_at, restart_down_s, faults, use_netem, on_topology, kwargs) -> dict:
    from deploy.router_proc import RouterProcess, router_restart
    from deploy.security import make_tls_profiles, plain_client_profile
    from services.runner.service import run_service

    proto = "tls" if tls else "tcp"
    listen = f"{proto}/0.0.0.0:{ROUTER_PORT}"
    info: dict = {"tls": tls, "access_control": tls, "run_id": run_id}
    with Topology(edges=edge_namespaces, delay_ms=delay_ms, jitter_ms=jitter_ms, use_netem=use_netem,
                  log_dir=work) as topo:
        endpoint = f"{proto}/{topo.router_addr}:{ROUTER_PORT}"
        if tls:
            prof = make_tls_profiles(secrets, run_id, listen=listen, hosts=[topo.router_addr])
            router_cfg, client_cfg = prof.router, prof.client
            info["client_cn"] = prof.certs.client_cn
        else:
            router_cfg, client_cfg = None, plain_client_profile(secrets)
        router = RouterProcess(listen, router_cfg, wrap=topo.prefix(topo.hub), log=work / "router.log")
        if on_topology is not None:
            on_topology(topo)
        router.start()
        hooks = [faults] if faults is not None else []
        restart = None
        if router_restart_at is not None:
            restart = router_restart(router, router_restart_at, restart_down_s)
            hooks.append(restart)
        t_start = time.perf_counter()
        try:
            summary = run_service(cfg, run_dir=run_dir, run_id=run_id, endpoint=endpoint, child_endpoint=endpoint,
                                  wrap=topo.wrap, bus_config=str(client_cfg),
                                  faults=(lambda launch, t: [h(launch, t) for h in hooks]) if hooks else None,
                                  **kwargs)
        finally:
            router.stop()
        info.update(topology=topo.describe(), endpoint=endpoint, router_pids=list(router.pids),
                    relay_pids=[l.relay.pid for l in topo.links if l.relay is not None],
                    router_restarts=list(restart.notes) if restart else [],
                    wall_in_namespaces_s=round(time.perf_counter() - t_start, 3))
    summary["deploy"] = info
    if info["router_restarts"]:
        summary.setdefault("notes", []).append(
            f"router restarted at step {info['router_restarts'][0]['at_step']} "
            f"(down {info['router_restarts'][0]['down_s']} s); processes reconnected")
    (Path(summary["run_dir"]) / "summary.json").write_text(json.dumps(summary))
    return summary


# ---------------------------------------------------------------------- command line
def main(argv: list[str] | None = None) -> int:
    from services.cli.run import add_run_flags, config_from_args

    p = argparse.ArgumentParser(prog="python -m deploy.netns", description="CDC-MAPF across network namespaces")
    sub = p.add_subparsers(dest="cmd", required=True)
    sub.add_parser("check", help="can namespaces / netem be used here?")
    sub.add_parser("cleanup", help="delete namespaces left by a deploy.netns process that died")
    r = sub.add_parser("run", help="one service-mode experiment across namespaces")
    add_run_flags(r, mode_default="service")
    r.add_argument("--edge-ns", type=int, default=2, help="edge namespaces (edge process k goes to k %% E)")
    r.add_argument("--delay-ms", type=float, default=10.0, help="one-way hub<->edge delay, each direction")
    r.add_argument("--jitter-ms", type=float, default=0.0)
    r.add_argument("--no-tls", action="store_true", help="plain TCP, no access control")
    r.add_argument("--relay", action="store_true", help="user-space delay relay even where netem exists")
    r.add_argument("--router-restart-at", type=int, default=None, metavar="STEP")
    r.add_argument("--run-dir", default=None)
    r.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    if a.cmd == "check":
        why = netns_support()
        print(json.dumps({"netns": why is None, "reason": why, "netem": netem_support() if why is None else False,
                          "openssl": shutil.which("openssl") is not None}))
        return 0 if why is None else 1
    if a.cmd == "cleanup":
        print(json.dumps({"removed": cleanup_stale()}))
        return 0
    a.mode = "service"
    cfg = config_from_args(a)
    s = run_across_namespaces(cfg, delay_ms=a.delay_ms, jitter_ms=a.jitter_ms, tls=not a.no_tls,
                              edge_namespaces=a.edge_ns, run_dir=a.run_dir, router_restart_at=a.router_restart_at,
                              use_netem=False if a.relay else None)
    if a.json:
        print(json.dumps(s))
    else:
        from services.runner.summary import format_summary

        print(format_summary(s))
        d = s["deploy"]
        print(f"deploy: hub {d['topology']['hub']} + {len(d['topology']['edges'])} edge namespaces, "
              f"router {d['endpoint']}, delay {d['topology']['delay_ms']} ms ± {d['topology']['jitter_ms']} "
              f"({d['topology']['delay_method']}), tls={d['tls']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
