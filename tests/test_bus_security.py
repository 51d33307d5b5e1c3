"""The deploy TLS + access-control profile (deploy/profiles, deploy/security.py) on loopback.

A standalone router with the run's router profile (TLS only, mTLS against the run's throwaway
CA, ACL: ``cdc/<run_id>/**`` for the run's certificate CN only). The run's processes work through
it; outside sessions are refused: no client certificate, a certificate from another CA, plain
TCP, and a certificate from the same CA with another subject (it connects, but the ACL lets
nothing of the run through in either direction)."""
from __future__ import annotations

import shutil
import time
import uuid

import pytest
import zenoh

from deploy.certs import issue, make_run_certs
from deploy.router_proc import RouterProcess
from deploy.security import make_tls_profiles, outsider_config
from services.bus.session import free_port
from services.runner.config import RunConfig
from services.runner.service import run_service

pytestmark = [pytest.mark.timeout(180),
              pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command for certificates")]


def _open(cfg):
    try:
        return zenoh.open(cfg)
    except BaseException as e:  # pyo3 PanicException is a BaseException
        if isinstance(e, (KeyboardInterrupt, SystemExit)):
            raise
        return None


@pytest.fixture
def secured(tmp_path):
    run_id = "sec" + uuid.uuid4().hex[:8]
    port = free_port()
    prof = make_tls_profiles(tmp_path / "bus", run_id, listen=f"tls/127.0.0.1:{port}", hosts=["127.0.0.1"])
    router = RouterProcess(prof.listen, bus_config=prof.router, log=tmp_path / "router.log")
    router.start()
    try:
        yield prof, router
    finally:
        router.stop()


def _refused(prof, tmp_path):
    """Outsiders that must not even get a session."""
    ep = prof.listen
    other = make_run_certs(tmp_path / "other-ca", prof.run_id, ["127.0.0.1"])  # same CN, another CA
    cases = {
        "no client certificate": outsider_config(ep, ca=prof.certs.ca),
        "certificate from another CA": outsider_config(ep, ca=prof.certs.ca, cert=other.client_cert,
                                                       key=other.client_key),
        "another CA entirely": outsider_config(ep, ca=other.ca, cert=other.client_cert, key=other.client_key),
        "plain tcp to the TLS port": outsider_config(ep.replace("tls/", "tcp/")),
    }
    out = {}
    for name, cfg in cases.items():
        s = _open(cfg)
        out[name] = s is None
        if s is not None:
            s.close()
    return out


def test_run_works_and_outsiders_are_refused(secured, tmp_path):
    prof, router = secured
    intruder_cert, intruder_key = issue(prof.certs.dir, prof.certs.ca, prof.certs.ca_key, "intruder",
                                        "cdc-run-someone-else")
    seen = {}

    def faults(launch, t):
        if t != 4 or "done" in seen:
            return
        seen["done"] = True
        seen["refused"] = _refused(prof, tmp_path)
        # Same CA, wrong subject: the TLS handshake passes, the ACL stops everything.
        s = _open(outsider_config(prof.listen, ca=prof.certs.ca, cert=intruder_cert, key=intruder_key))
        seen["intruder_connected"] = s is not None
        if s is None:
            return
        got, alive = [], []
        sub = s.declare_subscriber(launch.keys.everything, lambda smp: got.append(str(smp.key_expr)))
        lsub = s.liveliness().declare_subscriber(launch.keys.alive_all, lambda smp: alive.append(str(smp.key_expr)),
                                                 history=True)
        for _ in range(5):  # garbage the world would count as bad messages if it got through
            s.put(launch.keys.intent(0), b"\x00garbage\xff")
            s.put(launch.keys.control, b"\x00garbage\xff")
        tok = s.liveliness().declare_token(launch.keys.alive("edge/9"))
        time.sleep(1.0)
        seen["intruder_got"] = [k for k in got if not k.endswith("/intent/0") and not k.endswith("/control")]
        own = launch.keys.alive("edge/9")  # its own token and puts come back to it locally
        seen["intruder_alive"] = [k for k in alive if k != own]
        seen["intruder_get"] = [str(r.ok.key_expr) for r in s.liveliness().get(launch.keys.alive_all, timeout=1.0)
                                if r.ok is not None and str(r.ok.key_expr) != own]
        seen["launcher_alive"] = sorted(launch.node.alive())
        tok.undeclare(); lsub.undeclare(); sub.undeclare()
        s.close()

    cfg = RunConfig(mode="service", agents=8, steps=30, seed=2, edge_processes=2, tpkt=0.1)
    s = run_service(cfg, run_dir=tmp_path / "svc", run_id=prof.run_id, endpoint=prof.listen,
                    bus_config=str(prof.client), faults=faults)
    # The run's processes (TLS + the run's certificate) worked through the secured router.
    assert s["steps"] == 30 and s["tnct"] > 0
    # Outsiders without the run's CA-signed certificate get no session at all.
    assert seen["refused"] == {k: True for k in seen["refused"]}, seen["refused"]
    # Same CA, other subject: connected, but received nothing of the run, and its messages and
    # liveliness token never reached the run's processes.
    assert seen["intruder_connected"]
    assert seen["intruder_got"] == [] and seen["intruder_alive"] == [] and seen["intruder_get"] == []
    assert s["bad_messages"]["world"] == 0
    assert "edge/9" not in seen["launcher_alive"] and "edge/0" in seen["launcher_alive"]
    assert not any(f["process"] == "edge/9" for f in s["faults"])


@pytest.mark.parametrize("acl", [True, False])
def test_acl_is_what_stops_a_same_ca_subject(tmp_path, acl):
    """Same-CA intruder against an in-process router with the rendered profile: with the ACL it
    neither reaches nor hears the run's key space; with ``access_control/enabled`` turned off
    (control) it does both, so the refusal above is the access control's doing, not TLS's."""
    from services.bus.session import BusConfig, open_session

    run_id = "acl" + uuid.uuid4().hex[:8]
    prof = make_tls_profiles(tmp_path / "bus", run_id, listen=f"tls/127.0.0.1:{free_port()}", hosts=["127.0.0.1"])
    cert, key = issue(prof.certs.dir, prof.certs.ca, prof.certs.ca_key, "intruder", "cdc-run-someone-else")
    extra = {} if acl else {"access_control/enabled": False}
    router = open_session(BusConfig(mode="router", config_file=str(prof.router), extra=extra))
    sessions = []
    try:
        member = open_session(BusConfig(mode="client", connect=[prof.listen], config_file=str(prof.client)))
        sessions.append(member)
        intruder = _open(outsider_config(prof.listen, ca=prof.certs.ca, cert=cert, key=key))
        assert intruder is not None
        sessions.append(intruder)
        to_member, to_intruder = [], []
        member.declare_subscriber(f"cdc/{run_id}/**", lambda smp: to_member.append(smp.payload.to_string()))
        intruder.declare_subscriber(f"cdc/{run_id}/**", lambda smp: to_intruder.append(smp.payload.to_string()))
        tok = member.liveliness().declare_token(f"cdc/{run_id}/alive/world")
        time.sleep(0.5)
        for i in range(3):
            member.put(f"cdc/{run_id}/state", f"m{i}")
            intruder.put(f"cdc/{run_id}/intent/0", f"x{i}")
        time.sleep(0.5)
        alive = [str(r.ok.key_expr) for r in intruder.liveliness().get(f"cdc/{run_id}/alive/**", timeout=1.0)
                 if r.ok is not None]
        member_got = [m for m in to_member if m.startswith("x")]
        intruder_got = [m for m in to_intruder if m.startswith("m")]
        tok.undeclare()
    finally:
        for x in sessions:
            x.close()
        router.close()
    if acl:
        assert member_got == [] and intruder_got == [] and alive == []
    else:
        assert member_got == ["x0", "x1", "x2"] and intruder_got == ["m0", "m1", "m2"]
        assert alive == [f"cdc/{run_id}/alive/world"]
