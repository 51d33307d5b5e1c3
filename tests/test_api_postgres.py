"""The control plane over PostgreSQL: a throwaway PostgreSQL server (initdb in a temporary
directory, loopback only, a free port, password auth; stopped and deleted at the end) and real
control planes (``ServerProcess``: uvicorn on a free port) on ``postgresql+psycopg://``. An
experiment's life cycle, a sweep, a restart on the same database, one control plane per database.

Needs the PostgreSQL server binaries (``initdb``, ``pg_ctl``; ``$CDC_PG_BINDIR``,
``pg_config --bindir``, ``/usr/lib/postgresql/*/bin`` or ``$PATH``; ``make setup`` installs them where apt
exists) and the driver (``psycopg``, in the ``test`` extra): missing, the tests fail where apt exists or
``$CDC_REQUIRE_POSTGRES`` is set, and skip with the reason elsewhere. As root the server runs as the ``postgres`` user (initdb
refuses root)."""
from __future__ import annotations

import glob
import os
import pwd
import secrets
import shutil
import signal
import subprocess
import tempfile
import time
from pathlib import Path

import httpx
import pytest

from services.control_plane.serverproc import ServerProcess, free_port

SMALL = {"map": "gen:random:16x16:0.1:seed=2", "agents": 8, "steps": 30, "seed": 1, "controller": "reserve-astar"}
TERMINAL = {"completed", "failed", "stopped", "interrupted"}

pytestmark = [pytest.mark.timeout(120), pytest.mark.slow]


def _pg_bindir() -> Path | None:
    cands = [os.environ.get("CDC_PG_BINDIR")]
    if shutil.which("pg_config"):
        try:
            cands.append(subprocess.run(["pg_config", "--bindir"], capture_output=True, text=True,
                                        timeout=10).stdout.strip())
        except (OSError, subprocess.SubprocessError):
            pass
    cands += sorted(glob.glob("/usr/lib/postgresql/*/bin"), key=lambda p: int(Path(p).parent.name)
                    if Path(p).parent.name.isdigit() else 0, reverse=True)
    if shutil.which("initdb"):
        cands.append(str(Path(shutil.which("initdb")).parent))
    for c in cands:
        if c and all((Path(c) / b).is_file() for b in ("initdb", "pg_ctl", "postgres")):
            return Path(c)
    return None


class ThrowawayPostgres:
    """``initdb`` + ``pg_ctl start`` in a temporary directory; :meth:`close` stops it and deletes it."""

    def __init__(self, bindir: Path, run_as: str | None):
        self.bindir = bindir
        self.run_as = run_as
        self.dir = Path(tempfile.mkdtemp(prefix="cdc-pg-"))
        self.data = self.dir / "data"
        self.password = secrets.token_hex(12)
        self.port = 0
        self.started = False

    def _cmd(self, *argv) -> list[str]:
        return ["runuser", "-u", self.run_as, "--", *argv] if self.run_as else list(argv)

    def _run(self, *argv, timeout: float = 60) -> subprocess.CompletedProcess:
        return subprocess.run(self._cmd(*argv), capture_output=True, text=True, timeout=timeout, cwd=self.dir,
                              stdin=subprocess.DEVNULL)

    def start(self) -> "ThrowawayPostgres":
        if self.run_as:
            pw = pwd.getpwnam(self.run_as)
            os.chown(self.dir, pw.pw_uid, pw.pw_gid)
        pwfile = self.dir / "pw"
        pwfile.write_text(self.password + "\n")
        if self.run_as:
            os.chown(pwfile, pwd.getpwnam(self.run_as).pw_uid, -1)
        r = self._run(str(self.bindir / "initdb"), "-D", str(self.data), "-U", "cdc", f"--pwfile={pwfile}",
                      "--auth-host=scram-sha-256", "--auth-local=scram-sha-256", "-E", "UTF8", "--no-sync")
        pwfile.unlink()
        assert r.returncode == 0, f"initdb failed: {r.stdout[-1500:]}{r.stderr[-1500:]}"
        for _ in range(3):  # a free port may be taken before the server binds it: try another
            self.port = free_port()
            opts = (f"-c listen_addresses=127.0.0.1 -p {self.port} -k {self.dir} -c fsync=off "
                    "-c synchronous_commit=off -c full_page_writes=off -c max_connections=200")
            r = self._run(str(self.bindir / "pg_ctl"), "-D", str(self.data), "-l", str(self.dir / "server.log"),
                          "-w", "-t", "30", "-o", opts, "start")
            if r.returncode == 0:
                self.started = True
                break
        assert self.started, f"pg_ctl start failed: {r.stdout[-800:]}{r.stderr[-800:]}{self.log_tail()}"
        import psycopg

        with psycopg.connect(host="127.0.0.1", port=self.port, user="cdc", password=self.password, dbname="postgres",
                             autocommit=True, connect_timeout=10) as c:
            c.execute("CREATE DATABASE cdc")
        return self

    def log_tail(self, n: int = 1500) -> str:
        try:
            return (self.dir / "server.log").read_text(errors="replace")[-n:]
        except OSError:
            return ""

    @property
    def url(self) -> str:
        return f"postgresql+psycopg://cdc:{self.password}@127.0.0.1:{self.port}/cdc"

    def connect(self):
        import psycopg

        return psycopg.connect(host="127.0.0.1", port=self.port, user="cdc", password=self.password, dbname="cdc",
                               autocommit=True, connect_timeout=10)

    def close(self) -> None:
        try:
            if self.data.is_dir():
                r = self._run(str(self.bindir / "pg_ctl"), "-D", str(self.data), "-m", "immediate", "-w", "-t", "20",
                              "stop", timeout=30)
                pidfile = self.data / "postmaster.pid"
                if r.returncode != 0 and pidfile.is_file():  # not stopped: signal the postmaster itself
                    try:
                        os.kill(int(pidfile.read_text().split()[0]), signal.SIGQUIT)
                        time.sleep(0.5)
                    except (OSError, ValueError, IndexError):
                        pass
        finally:
            shutil.rmtree(self.dir, ignore_errors=True)


def _unavailable(why: str):
    """Where ``make setup`` installs the server (apt exists) or ``$CDC_REQUIRE_POSTGRES`` is set, a
    missing PostgreSQL is a failure; elsewhere a skip that says why (printed by ``-rs``)."""
    if shutil.which("apt-get") or os.environ.get("CDC_REQUIRE_POSTGRES"):
        pytest.fail(f"PostgreSQL tests cannot run: {why} (`make setup` installs the server where apt exists)")
    pytest.skip(why)


@pytest.fixture(scope="module")
def pg():
    try:
        import psycopg  # noqa: F401
    except ImportError:
        _unavailable("the PostgreSQL driver psycopg is not installed (pip install 'psycopg[binary]', part of the "
                     "test extra)")
    bindir = _pg_bindir()
    if bindir is None:
        _unavailable("PostgreSQL server binaries (initdb, pg_ctl, postgres) not found; set $CDC_PG_BINDIR")
    run_as = None
    if os.geteuid() == 0:  # initdb refuses to run as root
        try:
            pwd.getpwnam("postgres")
        except KeyError:
            _unavailable("running as root and there is no 'postgres' user to run the PostgreSQL server as")
        if not shutil.which("runuser"):
            _unavailable("running as root and runuser (util-linux) is missing")
        run_as = "postgres"
    srv = ThrowawayPostgres(bindir, run_as)
    try:
        yield srv.start()
    finally:
        srv.close()


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("cppg") / "runs"


def control_plane(data_dir: Path, pg: ThrowawayPostgres, **kw) -> ServerProcess:
    # the URL (with its password) goes through $CDC_DB_URL, not argv
    return ServerProcess(data_dir, env={"CDC_DB_URL": pg.url}, max_parallel=1, **kw)


@pytest.fixture(scope="module")
def server(pg, data_dir):
    srv = control_plane(data_dir, pg).start()
    try:
        yield srv
    finally:
        srv.stop()


def wait_done(c: httpx.Client, eid: str, timeout: float = 45) -> dict:
    deadline = time.monotonic() + timeout
    e = None
    while time.monotonic() < deadline:
        e = c.get(f"/experiments/{eid}").json()
        if e["status"] in TERMINAL:
            return e
        time.sleep(0.1)
    raise AssertionError(f"{eid} did not finish within {timeout}s: {e}")


def test_experiment_life_cycle(pg, server):
    with httpx.Client(base_url=server.url, timeout=30) as c:
        assert c.get("/health").json()["schema_version"] == 1
        r = c.post("/experiments", json=SMALL)
        assert r.status_code == 201, r.text
        eid = r.json()["id"]
        # a sweep: cells inserted in bulk, run in cell order through the same queue
        r = c.post("/sweeps", json={"name": "pg", "grid": {"seed": [0, 1]},
                                    "base": {"map": SMALL["map"], "agents": 4, "steps": 3}})
        assert r.status_code == 201, r.text
        sid = r.json()["id"]

        e = wait_done(c, eid)
        assert e["status"] == "completed", e
        assert e["progress"] == {"t": 30, "steps": 30, "fraction": 1.0}
        m = c.get(f"/experiments/{eid}/metrics").json()
        assert m["final"] is True and m["steps"] == 30 and m["tnct"] == e["tnct"]
        assert [row["t"] for row in m["series"]] == list(range(30))
        assert m["series"][-1]["tnct"] == m["tnct"]
        assert sum(row["ul_granted"] for row in m["series"]) > 0  # batch link counters per step
        assert [row["t"] for row in c.get(f"/experiments/{eid}/metrics", params={"after_t": 24}).json()["series"]] \
            == list(range(25, 30))
        assert c.get(f"/experiments/{eid}/state").json()["frame"]["t"] == 30
        assert c.get(f"/experiments/{eid}/plot.png").content[:4] == b"\x89PNG"

        s = None
        for _ in range(300):
            s = c.get(f"/sweeps/{sid}").json()
            if s["status"] not in ("queued", "running"):
                break
            time.sleep(0.1)
        assert s["status"] == "completed" and s["counts"] == {"completed": 2}, s

        # list and filter
        done = c.get("/experiments", params={"status": "completed", "limit": 100}).json()
        assert eid in {x["id"] for x in done["items"]} and all(x["status"] == "completed" for x in done["items"])
        assert c.get("/experiments", params={"status": "queued"}).json()["total"] == 0
        cells = c.get("/experiments", params={"sweep_id": sid}).json()
        assert cells["total"] == 2 and {x["config"]["seed"] for x in cells["items"]} == {0, 1}
        page = c.get("/experiments", params={"limit": 1, "offset": 0}).json()
        assert page["total"] == 3 and len(page["items"]) == 1

        # NUL, which PostgreSQL text cannot hold: an unknown key, not a server error
        assert c.get("/experiments/e%00x/metrics").status_code == 404
        assert c.delete("/experiments/e%00x").status_code == 404
        assert c.get("/sweeps/s%00x").status_code == 404
        assert c.get("/experiments", params={"sweep_id": "s\x00"}).json()["total"] == 0
        r = c.post("/sweeps", json={"name": "a\x00b", "grid": {"seed": [0]}, "base": {"map": SMALL["map"]}})
        assert r.status_code == 422 and r.json()["field"] == "name", r.text

        # it all lives in PostgreSQL (no SQLite file), state changes included
        assert not (server.data_dir / "control_plane.sqlite").exists()
        with pg.connect() as db:
            seq = [st for (st,) in db.execute("SELECT status FROM transitions WHERE experiment_id = %s ORDER BY n",
                                              (eid,))]
            assert seq == ["queued", "running", "completed"]
            assert db.execute("SELECT count(*) FROM steps WHERE experiment_id = %s", (eid,)).fetchone()[0] == 30

        # delete: the rows and the run directory go
        assert c.delete(f"/sweeps/{sid}").status_code == 204
        assert c.delete(f"/experiments/{eid}").status_code == 204
        assert c.get(f"/experiments/{eid}").status_code == 404
        assert not (server.data_dir / eid).exists()
        with pg.connect() as db:
            for tbl in ("experiments", "steps", "live", "transitions"):
                col = "id" if tbl == "experiments" else "experiment_id"
                assert db.execute(f"SELECT count(*) FROM {tbl} WHERE {col} = %s", (eid,)).fetchone()[0] == 0, tbl
            assert db.execute("SELECT count(*) FROM sweeps").fetchone()[0] == 0

    # the database password is in no process's command line
    import psutil

    leaks = [p.pid for p in psutil.process_iter(["cmdline"]) if pg.password in " ".join(p.info["cmdline"] or [])]
    assert not leaks, leaks


def test_restart_on_the_same_database(pg, server, data_dir):
    with httpx.Client(base_url=server.url, timeout=30) as c:
        eid = c.post("/experiments", json=dict(SMALL, steps=10, seed=3)).json()["id"]
        before = wait_done(c, eid)
        assert before["status"] == "completed", before
        m_before = c.get(f"/experiments/{eid}/metrics").json()

    # a second control plane on the same database (another data dir) is refused while the first runs
    other = control_plane(data_dir.parent / "other", pg)
    with pytest.raises(RuntimeError, match="another control plane is using the database"):
        other.start(timeout=20)
    assert pg.password not in other.log_tail()

    server.stop()
    with control_plane(data_dir, pg) as srv, httpx.Client(base_url=srv.url, timeout=30) as c:
        assert c.get("/health").json()["schema_version"] == 1  # migrating again changed nothing
        with pg.connect() as db:
            assert db.execute("SELECT version FROM schema_version").fetchall() == [(1,)]
        after = c.get(f"/experiments/{eid}").json()
        assert after["status"] == "completed"
        assert {k: after[k] for k in ("tnct", "progress", "config", "finished_at")} == \
            {k: before[k] for k in ("tnct", "progress", "config", "finished_at")}
        m_after = c.get(f"/experiments/{eid}/metrics").json()
        assert m_after["series"] == m_before["series"] and m_after["tnct"] == m_before["tnct"]
        # and the restarted control plane runs new work
        e2 = c.post("/experiments", json=dict(SMALL, steps=3, controller="local-astar")).json()["id"]
        assert wait_done(c, e2)["status"] == "completed"
        for x in (eid, e2):
            assert c.delete(f"/experiments/{x}").status_code == 204
