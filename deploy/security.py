"""Bus security profiles for one run: TLS (mutual) + access control, rendered from deploy/profiles.

``make_tls_profiles(dir, run_id, listen, hosts)`` makes the run's throwaway CA and certificates
(:mod:`deploy.certs`) and renders

- ``router.json5``: for ``cdc router --bus-config``: TLS-only listener ``listen``, mTLS against the
  run's CA, ACL default deny, ``cdc/<run_id>/**`` allowed to the run's certificate CN only;
- ``client.json5``: for every process of the run (``--bus-config``, and ``bus_config=`` of
  :class:`services.runner.service.ServiceRun`): the run's client certificate, TLS only, fast reconnect.

``hosts`` are the addresses clients dial (the router certificate's subjectAltName).

Router mesh (``host_routers={name: (listen, addresses)}``): each host router gets its own
certificate (:func:`deploy.certs.host_router_cert`, SAN = its addresses) and its own
``router-<name>.json5`` from the same template: TLS-only listener on its host, mTLS, the same
access control. It dials the hub router (``cdc router --connect``) with that certificate, so the
router-router links are mTLS too, and every router's ACL admits the run's client CN and every
router CN of the run (a router is the subject on a router-router link) and nothing else.
"""
from __future__ import annotations

import json
import string
from dataclasses import dataclass, field
from pathlib import Path

from deploy.certs import ROUTER_CN, RunCerts, host_router_cert, make_run_certs

PROFILES = Path(__file__).resolve().parent / "profiles"


@dataclass
class BusProfiles:
    run_id: str
    dir: Path
    certs: RunCerts
    router: Path
    client: Path
    listen: str
    host_routers: dict[str, Path] = field(default_factory=dict)
    subjects: list[str] = field(default_factory=list)  # certificate CNs every router's ACL admits


def render(template: str, out: str | Path, **values: str | list[str]) -> Path:
    """Fill ``${NAME}`` in a profile; a list value becomes a JSON array of strings."""
    for k, v in values.items():
        for item in (v if isinstance(v, list) else [v]):
            if any(c in str(item) for c in '"\\\n'):
                raise ValueError(f"profile value {k}={item!r}: quotes, backslashes and newlines are not allowed")
    text = string.Template((PROFILES / template).read_text()).substitute(
        {k: json.dumps([str(x) for x in v]) if isinstance(v, list) else str(v) for k, v in values.items()})
    out = Path(out)
    out.write_text(text)
    return out


def make_tls_profiles(dir: str | Path, run_id: str, listen: str, hosts: list[str],
                      host_routers: dict[str, tuple[str, list[str]]] | None = None) -> BusProfiles:
    d = Path(dir)
    d.mkdir(parents=True, exist_ok=True)
    c = make_run_certs(d / "certs", run_id, hosts)
    mesh = {name: (h_listen, *host_router_cert(c, name, addrs)) for name, (h_listen, addrs) in (host_routers or {}).items()}
    subjects = [c.client_cn, *([ROUTER_CN] if mesh else []), *(cn for *_, cn in mesh.values())]
    common = dict(CA=c.ca, RUN_ID=run_id, CLIENT_CN=c.client_cn, SUBJECT_CNS=subjects)
    router = render("router-tls.json5", d / "router.json5", LISTEN=listen, ROUTER_CERT=c.router_cert,
                    ROUTER_KEY=c.router_key, **common)
    host_profiles = {name: render("router-tls.json5", d / f"router-{name}.json5", LISTEN=h_listen, ROUTER_CERT=cert,
                                  ROUTER_KEY=key, **common)
                     for name, (h_listen, cert, key, _) in mesh.items()}
    client = render("client-tls.json5", d / "client.json5", CLIENT_CERT=c.client_cert, CLIENT_KEY=c.client_key,
                    **common)
    return BusProfiles(run_id, d, c, router, client, listen, host_profiles, subjects)


def plain_client_profile(dir: str | Path) -> Path:
    """The plain-TCP client profile (reconnect settings only), copied into ``dir``."""
    out = Path(dir) / "client-tcp.json5"
    out.write_text((PROFILES / "client-tcp.json5").read_text())
    return out


def outsider_config(endpoint: str, ca: str | Path | None = None, cert: str | Path | None = None,
                    key: str | Path | None = None, timeout_ms: int = 2000):
    """A zenoh client config for a session that is not one of the run's processes (tests)."""
    import zenoh

    c = zenoh.Config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("connect/endpoints", json.dumps([endpoint]))
    c.insert_json5("connect/timeout_ms", json.dumps(timeout_ms))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    tls = {}
    if ca:
        tls["root_ca_certificate"] = str(ca)
    if cert:
        tls.update(connect_certificate=str(cert), connect_private_key=str(key), enable_mtls=True)
    if tls:
        c.insert_json5("transport/link/tls", json.dumps(tls))
    return c
