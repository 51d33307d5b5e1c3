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

Router mesh (``Topology(..., mesh=True)``, ``run --mesh``; the layout rmw_zenoh uses): one
``cdc router`` per host. Each edge namespace runs its own router on its own address
``10.231.B.(4k+6):7447`` (own certificate, SAN = that address); the edges there dial it, and it
dials the hub router at ``10.231.B.2:7447`` across the veth (through the delay relay when there
is one), so only router-router traffic crosses the link. World, channel, cloud and launcher
still use the hub router.

``run_across_namespaces(cfg, delay_ms=..., tls=True, mesh=False)`` sets it all up, starts the
routers (TLS + access control from :mod:`deploy.security` on every listener and on the
router-router links when ``tls``), runs the experiment with
:func:`services.runner.service.run_service`, and always tears down: every router and relay by
PID, any process left in the namespaces (by PID), the namespaces and the veths.

    python -m deploy.netns check
    python -m deploy.netns run --agents 16 --edge-processes 2 --steps 20 --delay-ms 10 --jitter-ms 2 [--mesh]
    python -m deploy.netns bench-mesh --agents 64 --edge-processes 16 --edge-ns 4 --steps 300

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


def _check_edges(edges: int, mesh: bool) -> None:
    if not 1 <= edges <= 62:
        raise ValueError(f"edge namespaces: 1-62{' (a mesh needs at least one edge host)' if mesh else ''}, got {edges}")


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
    mesh: bool = False  # one router per edge namespace too (start_routers)
    tag: str = field(default_factory=lambda: f"{os.getpid()}{chr(97 + next(_counter) % 26)}")
    octet: int = -1
    hub: str = ""
    links: list[EdgeLink] = field(default_factory=list)
    delay_method: str = "none"
    routers: list = field(default_factory=list)  # RouterProcess: the hub's first, then one per edge host
    proto: str = "tls"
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

    def host_of(self, name: str) -> int | None:
        """The edge namespace process ``name`` runs in (edge/j: j % E), None for the hub."""
        return int(name.split("/", 1)[1]) % len(self.links) if name.startswith("edge/") else None

    def wrap(self, name: str) -> list[str]:
        """ServiceRun's ``wrap``: world/channel/cloud in the hub, edge/k in edge namespace k % E."""
        k = self.host_of(name)
        return self.prefix(self.hub if k is None else self.links[k].ns)

    def hub_endpoint(self) -> str:
        return f"{self.proto}/{self.router_addr}:{ROUTER_PORT}"

    def host_endpoint(self, k: int) -> str:
        """Edge host k's own router (mesh): on that namespace's own veth address."""
        return f"{self.proto}/{self.links[k].edge_addr}:{ROUTER_PORT}"

    def endpoint_for(self, name: str) -> str:
        """ServiceRun's ``child_endpoint``: in a mesh an edge dials its own host's router, else the hub's."""
        k = self.host_of(name)
        return self.hub_endpoint() if k is None or not self.mesh else self.host_endpoint(k)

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
        _check_edges(self.edges, self.mesh)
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

    def start_routers(self, proto: str = "tls", hub_config: str | Path | None = None,
                      host_configs: list[str | Path] | None = None, connect_timeout_s: float = 10.0) -> list:
        """Start the hub's ``cdc router`` and, with ``mesh``, one per edge namespace that peers
        with the hub's; returns them (also ``self.routers``, stopped by :meth:`down`).
        ``host_configs[k]``: edge host k's router profile (TLS) or None (plain TCP)."""
        from concurrent.futures import ThreadPoolExecutor

        from deploy.router_proc import RouterProcess

        self.proto = proto
        log = (lambda name: Path(self.log_dir) / f"{name}.log") if self.log_dir else (lambda name: None)
        hub = RouterProcess(f"{proto}/0.0.0.0:{ROUTER_PORT}", hub_config, wrap=self.prefix(self.hub),
                            log=log("router"), name="router")
        self.routers.append(hub)
        hub.start()
        if self.mesh:
            hosts = [RouterProcess(self.host_endpoint(k), (host_configs or [None] * len(self.links))[k],
                                   wrap=self.prefix(link.ns), log=log(f"router-e{k}"), name=f"router/e{k}",
                                   connect=[self.hub_endpoint()], connect_timeout_s=connect_timeout_s)
                     for k, link in enumerate(self.links)]
            self.routers += hosts
            # Each start is mostly Python + zenoh start-up (~0.5 s); in parallel, E hosts cost one.
            with ThreadPoolExecutor(len(hosts)) as pool:
                for f in [pool.submit(r.start) for r in hosts]:
                    f.result()
        return self.routers

    def describe_routers(self) -> list[dict]:
        """Each router: where it runs, the endpoint its clients dial, whom it dials, every PID it had."""
        out = []
        for r in self.routers:
            k = int(r.name.rsplit("/e", 1)[1]) if r.name.startswith("router/e") else None
            out.append({"name": r.name, "ns": self.hub if k is None else self.links[k].ns,
                        "endpoint": self.hub_endpoint() if k is None else self.host_endpoint(k), "listen": r.listen,
                        "connect": list(r.connect), "zid": r.zid, "pids": list(r.pids)})
        return out

    def pids(self) -> list[int]:
        """PIDs of every process now running in this topology's namespaces."""
        out = []
        for ns in self._made_ns:
            p = _run(["ip", "netns", "pids", ns], check=False)
            out += [int(x) for x in p.stdout.split() if x.isdigit()]
        return out

    def down(self) -> None:
        for r in reversed(self.routers):  # host routers first: their hub link closes cleanly
            r.stop()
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
                "delay_ms": self.delay_ms, "jitter_ms": self.jitter_ms, "delay_method": self.delay_method,
                "mesh": self.mesh}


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
                          faults=None, use_netem: bool | None = None, on_topology=None, mesh: bool = False,
                          host_router_restart_at: int | None = None, restart_host: int = 0, **kwargs) -> dict:
    """Run ``cfg`` (service mode) with the router, world, channel and cloud in the hub namespace
    and edge process k in edge namespace ``k % edge_namespaces``; returns the run summary plus
    ``summary["deploy"]`` (topology, delay method, security, routers, router restarts, PIDs used).

    ``mesh``: one router per edge namespace as well, peered with the hub's (module docstring).
    ``router_restart_at``: SIGKILL the hub router at that step and restart it ``restart_down_s`` later.
    ``host_router_restart_at`` (mesh): the same for edge host ``restart_host``'s router; only that
    host's processes lose the bus meanwhile.
    ``on_topology(topo)`` is called once the namespaces are up (tests record PIDs there).
    The run's CA and keys live in a private temp dir that is removed afterwards; the rendered
    profiles (paths only, no keys) are copied to ``<run_dir>/deploy/`` for the record."""
    import tempfile

    _check_edges(edge_namespaces, mesh)  # before anything is made, the run directory included
    if host_router_restart_at is not None:
        if not mesh:
            raise ValueError("host router restart: only in a mesh (there are no host routers otherwise)")
        if not 0 <= restart_host < edge_namespaces:
            raise ValueError(f"host router restart: edge host {restart_host} does not exist "
                             f"(0-{edge_namespaces - 1})")
    run_id = run_id or uuid.uuid4().hex[:12]
    run_dir = Path(run_dir or Path("runs") / run_id)
    work = run_dir / "deploy"  # logs and, afterwards, the rendered profiles (no keys)
    work.mkdir(parents=True, exist_ok=True)
    secrets = Path(tempfile.mkdtemp(prefix=f"cdc-bus-{run_id}-"))  # CA, keys: removed after the run
    try:
        return _run_in_namespaces(cfg, delay_ms, jitter_ms, tls, edge_namespaces, run_dir, run_id, work, secrets,
                                  router_restart_at, restart_down_s, faults, use_netem, on_topology, mesh,
                                  host_router_restart_at, restart_host, kwargs)
    finally:
        for prof in secrets.glob("*.json5"):
            shutil.copy(prof, work / prof.name)
        shutil.rmtree(secrets, ignore_errors=True)


def _run_in_namespaces(cfg, delay_ms, jitter_ms, tls, edge_namespaces, run_dir, run_id, work, secrets,
                       router_restart_at, restart_down_s, faults, use_netem, on_topology, mesh,
                       host_router_restart_at, restart_host, kwargs) -> dict:
    from deploy.router_proc import edges_rejoined, router_restart
    from deploy.security import make_tls_profiles, plain_client_profile
    from services.runner.service import run_service

    proto = "tls" if tls else "tcp"
    info: dict = {"tls": tls, "access_control": tls, "run_id": run_id, "mesh": mesh}
    with Topology(edges=edge_namespaces, delay_ms=delay_ms, jitter_ms=jitter_ms, use_netem=use_netem,
                  log_dir=work, mesh=mesh) as topo:
        topo.proto = proto
        host_cfgs = None
        if tls:
            hosts = {f"e{k}": (topo.host_endpoint(k), [l.edge_addr]) for k, l in enumerate(topo.links)} if mesh else None
            prof = make_tls_profiles(secrets, run_id, listen=f"tls/0.0.0.0:{ROUTER_PORT}", hosts=[topo.router_addr],
                                     host_routers=hosts)
            router_cfg, client_cfg = prof.router, prof.client
            host_cfgs = [prof.host_routers[f"e{k}"] for k in range(len(topo.links))] if mesh else None
            info["client_cn"] = prof.certs.client_cn
            info["acl_subjects"] = prof.subjects
        else:
            router_cfg, client_cfg = None, plain_client_profile(secrets)
        if on_topology is not None:
            on_topology(topo)
        topo.start_routers(proto, router_cfg, host_cfgs)
        hooks = [faults] if faults is not None else []
        restarts = []
        if router_restart_at is not None:
            restarts.append(router_restart(topo.routers[0], router_restart_at, restart_down_s))
        if host_router_restart_at is not None:
            names = {f"edge/{j}" for j in range(cfg.edge_processes) if j % edge_namespaces == restart_host}
            restarts.append(router_restart(topo.routers[1 + restart_host], host_router_restart_at, restart_down_s,
                                           reconnected=edges_rejoined(names)))
        hooks += restarts
        t_start = time.perf_counter()
        try:
            summary = run_service(cfg, run_dir=run_dir, run_id=run_id, endpoint=topo.hub_endpoint(),
                                  child_endpoint=topo.endpoint_for, wrap=topo.wrap, bus_config=str(client_cfg),
                                  faults=(lambda launch, t: [h(launch, t) for h in hooks]) if hooks else None,
                                  **kwargs)
        finally:
            for r in reversed(topo.routers):
                r.stop()
        routers = topo.describe_routers()
        info.update(topology=topo.describe(), endpoint=topo.hub_endpoint(), routers=routers,
                    router_pids=[pid for r in routers for pid in r["pids"]],
                    relay_pids=[l.relay.pid for l in topo.links if l.relay is not None],
                    router_restarts=[n for r in restarts for n in r.notes],
                    wall_in_namespaces_s=round(time.perf_counter() - t_start, 3))
    summary["deploy"] = info
    for n in info["router_restarts"]:
        summary.setdefault("notes", []).append(
            f"{n['process']} restarted at step {n['at_step']} (down {n['down_s']} s); "
            f"{'processes' if n['process'] == 'router' else 'its host' + chr(39) + 's processes'} reconnected")
    (Path(summary["run_dir"]) / "summary.json").write_text(json.dumps(summary))
    return summary


# ---------------------------------------------------------------------- router mesh benchmark
def bench_mesh(cfg, edge_namespaces: int = 4, delay_ms: float = 0.0, tls: bool = True,
               run_dir: str | Path | None = None) -> dict:
    """The same service-mode run twice, one router then the mesh, on the same topology size:
    step latency p50/p99 and the share of steps that met every deadline, for each."""
    from services.experiments.service_bench import on_time

    out: dict = {"agents": cfg.agents, "edge_processes": cfg.edge_processes, "edge_hosts": edge_namespaces,
                 "steps": cfg.steps, "tpkt_s": cfg.tpkt, "controller": cfg.controller, "delay_ms": delay_ms,
                 "tls": tls, "cpus": os.cpu_count()}
    base = Path(run_dir) if run_dir else None
    for name, mesh in (("single", False), ("mesh", True)):
        load0 = os.getloadavg()[0]
        s = run_across_namespaces(cfg, delay_ms=delay_ms, tls=tls, edge_namespaces=edge_namespaces, mesh=mesh,
                                  run_dir=base / name if base else None)
        out[name] = {"step_ms": s["latency"]["step"], "steps_on_time": on_time(s),
                     "deadline_misses": s["deadline_misses"],
                     "missing_intents": s["deadline_breakdown"]["missing_intents"],
                     "clock_slips": s["deadline_breakdown"]["clock_slips"],
                     "routers": len(s["deploy"]["routers"]), "wall_s": s["wall_s"],
                     "loadavg_1m": [round(load0, 2), round(os.getloadavg()[0], 2)], "run_dir": s["run_dir"]}
    p50 = out["single"]["step_ms"]["p50"]
    out["mesh_over_single_p50"] = round(out["mesh"]["step_ms"]["p50"] / p50, 3) if p50 else None
    return out


# ---------------------------------------------------------------------- command line
def main(argv: list[str] | None = None) -> int:
    try:
        return _main(argv)
    except (ValueError, RuntimeError, OSError, subprocess.TimeoutExpired) as e:
        # NetnsError, RouterError, ServiceError, ConfigError and bad input: one line, no traceback.
        print(f"deploy.netns: error: {str(e).splitlines()[0] if str(e) else type(e).__name__}", file=sys.stderr)
        return 2


def _main(argv: list[str] | None) -> int:
    from services.runner.config import RunConfig
    from services.runner.flags import add_run_flags, config_from_args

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
    r.add_argument("--mesh", action="store_true", help="one router per edge namespace, peered with the hub's")
    r.add_argument("--router-restart-at", type=int, default=None, metavar="STEP", help="restart the hub router")
    r.add_argument("--host-router-restart-at", type=int, default=None, metavar="STEP",
                   help="with --mesh: restart edge host --restart-host's router at STEP")
    r.add_argument("--restart-host", type=int, default=0, metavar="K")
    r.add_argument("--restart-down-s", type=float, default=0.5)
    r.add_argument("--run-dir", default=None)
    r.add_argument("--json", action="store_true")
    b = sub.add_parser("bench-mesh", help="one router vs the router mesh: step latency and steps on time")
    b.add_argument("--agents", type=int, default=64)
    b.add_argument("--edge-processes", type=int, default=16)
    b.add_argument("--edge-ns", type=int, default=4)
    b.add_argument("--steps", type=int, default=300)
    b.add_argument("--tpkt", type=float, default=0.1)
    b.add_argument("--controller", default="stay")
    b.add_argument("--map", default=RunConfig().map)
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--delay-ms", type=float, default=0.0)
    b.add_argument("--no-tls", action="store_true")
    b.add_argument("--run-dir", default=None)
    b.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    if a.cmd == "check":
        why = netns_support()
        print(json.dumps({"netns": why is None, "reason": why, "netem": netem_support() if why is None else False,
                          "openssl": shutil.which("openssl") is not None}))
        return 0 if why is None else 1
    if a.cmd == "cleanup":
        print(json.dumps({"removed": cleanup_stale()}))
        return 0
    if a.cmd == "bench-mesh":
        cfg = RunConfig(mode="service", map=a.map, agents=a.agents, steps=a.steps, seed=a.seed,
                        controller=a.controller, edge_processes=a.edge_processes, tpkt=a.tpkt).validate()
        out = bench_mesh(cfg, edge_namespaces=a.edge_ns, delay_ms=a.delay_ms, tls=not a.no_tls, run_dir=a.run_dir)
        if a.json:
            print(json.dumps(out))
        else:
            for name in ("single", "mesh"):
                m = out[name]
                print(f"{name:<7} routers {m['routers']}  step p50 {m['step_ms']['p50']:.2f} ms  "
                      f"p99 {m['step_ms']['p99']:.2f} ms  on time {100 * m['steps_on_time']:.2f} %  "
                      f"misses {m['deadline_misses']}  load {m['loadavg_1m'][0]}->{m['loadavg_1m'][1]}")
            print(f"mesh p50 / single p50 = {out['mesh_over_single_p50']}  ({out['agents']} agents, "
                  f"{out['edge_processes']} edge processes, {out['edge_hosts']} edge hosts, {out['steps']} steps, "
                  f"tpkt {out['tpkt_s']} s, {out['controller']}, delay {out['delay_ms']} ms, tls={out['tls']})")
        return 0
    a.mode = "service"
    cfg = config_from_args(a)
    s = run_across_namespaces(cfg, delay_ms=a.delay_ms, jitter_ms=a.jitter_ms, tls=not a.no_tls,
                              edge_namespaces=a.edge_ns, run_dir=a.run_dir, router_restart_at=a.router_restart_at,
                              use_netem=False if a.relay else None, mesh=a.mesh,
                              host_router_restart_at=a.host_router_restart_at, restart_host=a.restart_host,
                              restart_down_s=a.restart_down_s)
    if a.json:
        print(json.dumps(s))
    else:
        from services.runner.summary import format_summary

        print(format_summary(s))
        d = s["deploy"]
        print(f"deploy: hub {d['topology']['hub']} + {len(d['topology']['edges'])} edge namespaces, "
              f"router {d['endpoint']}, delay {d['topology']['delay_ms']} ms ± {d['topology']['jitter_ms']} "
              f"({d['topology']['delay_method']}), tls={d['tls']}")
        for r in d["routers"]:
            print(f"  {r['name']:<10} {r['ns']:<14} {r['endpoint']:<24} "
                  f"{('-> ' + ','.join(r['connect'])) if r['connect'] else '':<26} pids {r['pids']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
