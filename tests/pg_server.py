"""A throwaway PostgreSQL cluster for the test run: initdb into a temp folder, one postmaster on
127.0.0.1 and a free port, trust auth on loopback only, stopped and deleted at the end.

tests/conftest.py drives it: `configure()` at pytest start decides the mode, the first test that
needs PostgreSQL starts the cluster (`url()`), `stop()` runs at pytest exit. The modes:

- RADARLABEL_TEST_PG_URL set: use that server (nothing is started here);
- RADARLABEL_TEST_PG=0: no PostgreSQL at all (the DB tests run on SQLite only);
- otherwise: start a cluster from the Debian `postgresql` package (/usr/lib/postgresql/*/bin)
  or from PATH. Missing binaries are an error, not a skip.

Under root (CI) initdb and postgres run as the `postgres` system user that Debian's package
creates (PostgreSQL refuses to run as root). The postmaster gets PR_SET_PDEATHSIG, so it goes down
with the test process even after a kill -9. Durability is switched off (fsync, synchronous_commit,
full_page_writes): the tests check semantics, not crash safety of the disk.
"""
from __future__ import annotations

import atexit
import ctypes
import glob
import os
import pwd
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import psycopg

PG_ENV = "RADARLABEL_TEST_PG_URL"
OPT_OUT_ENV = "RADARLABEL_TEST_PG"
SUPERUSER = "radarlabel"
START_TIMEOUT_S = 30.0


class PgUnavailable(RuntimeError):
    """PostgreSQL is wanted for the tests but cannot be started; the message says why and what to do."""


def opted_out() -> bool:
    return os.environ.get(OPT_OUT_ENV, "").strip().lower() in ("0", "no", "false", "off")


def enabled() -> bool:
    """Whether the tests run on PostgreSQL too."""
    return bool(os.environ.get(PG_ENV)) or not opted_out()


def find_bindir() -> Path:
    """The folder holding initdb and postgres: the newest /usr/lib/postgresql/<v>/bin, else PATH."""
    for d in sorted(glob.glob("/usr/lib/postgresql/*/bin"), key=lambda p: int(Path(p).parent.name)
                    if Path(p).parent.name.isdigit() else 0, reverse=True):
        if (Path(d) / "initdb").is_file() and (Path(d) / "postgres").is_file():
            return Path(d)
    initdb, postgres = shutil.which("initdb"), shutil.which("postgres")
    if initdb and postgres:
        return Path(os.path.realpath(initdb)).parent
    raise PgUnavailable(
        "PostgreSQL server binaries (initdb, postgres) not found in /usr/lib/postgresql/*/bin or on PATH; "
        "the DB and label-tool tests run on PostgreSQL too. Install them (`apt-get install postgresql`, "
        f"which scripts/install.sh does), point {PG_ENV} at a server, or set {OPT_OUT_ENV}=0 to test on "
        "SQLite only")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


_PRCTL = ctypes.CDLL(None, use_errno=True).prctl  # resolved here, not in the forked child
_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:  # runs in the child between fork and exec, after the uid change
    _PRCTL(_PR_SET_PDEATHSIG, int(signal.SIGINT))  # SIGINT: the postmaster's fast shutdown


@dataclass
class Cluster:
    root: Path
    port: int
    proc: subprocess.Popen

    @property
    def url(self) -> str:
        return f"postgresql://{SUPERUSER}@127.0.0.1:{self.port}/postgres"

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)  # fast shutdown: disconnect clients, checkpoint, exit
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        shutil.rmtree(self.root, ignore_errors=True)


def _run_as() -> dict:
    """subprocess arguments that drop root to the postgres user (nothing when not root)."""
    if os.geteuid() != 0:
        return {}
    try:
        pw = pwd.getpwnam("postgres")
    except KeyError:
        raise PgUnavailable("the tests run as root, and PostgreSQL refuses to: no `postgres` system user exists "
                            "to run the test cluster as (Debian's postgresql package creates it); create one, "
                            f"or set {OPT_OUT_ENV}=0") from None
    return {"user": pw.pw_uid, "group": pw.pw_gid, "extra_groups": []}


def _remove_stale(parent: Path) -> None:
    """Delete the folders of earlier test clusters whose process was killed before it could clean up
    (older than an hour, and no live postmaster)."""
    for d in parent.glob("radarlabel-pg-*"):
        try:
            if time.time() - d.stat().st_mtime < 3600:
                continue
            pid_file = d / "data" / "postmaster.pid"
            if pid_file.exists():
                pid = int(pid_file.read_text().split("\n", 1)[0])
                try:
                    os.kill(pid, 0)
                    continue  # still running (another test run)
                except ProcessLookupError:
                    pass
            shutil.rmtree(d, ignore_errors=True)
        except (OSError, ValueError):
            continue


def start() -> Cluster:
    """initdb a new cluster in a temp folder and start it on 127.0.0.1:<free port>; waits until it accepts."""
    bindir = find_bindir()
    as_user = _run_as()
    parent = Path("/tmp" if as_user else tempfile.gettempdir())
    _remove_stale(parent)
    root = Path(tempfile.mkdtemp(prefix="radarlabel-pg-", dir=parent))
    data, sock = root / "data", root / "sock"
    sock.mkdir()
    if as_user:
        for p in (root, sock):
            os.chown(p, as_user["user"], as_user["group"])
    try:
        r = subprocess.run([str(bindir / "initdb"), "-D", str(data), "-U", SUPERUSER, "-E", "UTF8", "--locale=C",
                            "--auth=trust", "--no-sync", "--no-instructions"],
                           capture_output=True, text=True, timeout=120, **as_user)
        if r.returncode != 0:
            raise PgUnavailable(f"initdb failed (exit {r.returncode}): {(r.stderr or r.stdout).strip()[-800:]}")
        # Trust on the socket in our private folder and on 127.0.0.1 only; nothing else may connect.
        (data / "pg_hba.conf").write_text("local all all trust\nhost all all 127.0.0.1/32 trust\n")
        for attempt in range(3):
            port = _free_port()
            log_path = root / f"postgres-{attempt}.log"
            with open(log_path, "wb") as log:
                proc = subprocess.Popen(
                    [str(bindir / "postgres"), "-D", str(data), "-p", str(port), "-k", str(sock),
                     "-c", "listen_addresses=127.0.0.1", "-c", "fsync=off", "-c", "synchronous_commit=off",
                     "-c", "full_page_writes=off", "-c", "autovacuum=off", "-c", "max_connections=200",
                     "-c", "shared_buffers=32MB",
                     "-c", "log_min_messages=warning", "-c", "log_min_error_statement=panic"],
                    stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                    preexec_fn=_die_with_parent, **as_user)
            cluster = Cluster(root, port, proc)
            if _wait_ready(cluster):
                return cluster
            cluster.proc.poll() is None and cluster.proc.kill()
            cluster.proc.wait(5)
            tail = log_path.read_text(errors="replace").strip()[-800:]
            if "already in use" not in tail and "could not bind" not in tail:
                raise PgUnavailable(f"postgres did not start within {START_TIMEOUT_S:.0f} s: {tail}")
        raise PgUnavailable(f"postgres could not get a free port on 127.0.0.1 in 3 tries: {tail}")
    except BaseException:
        shutil.rmtree(root, ignore_errors=True)
        raise


def _wait_ready(cluster: Cluster) -> bool:
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        if cluster.proc.poll() is not None:
            return False
        try:
            psycopg.connect(host="127.0.0.1", port=cluster.port, user=SUPERUSER, dbname="postgres",
                            connect_timeout=2).close()
            return True
        except psycopg.OperationalError:
            time.sleep(0.05)
    return False


_cluster: Cluster | None = None


def url() -> str | None:
    """The admin URL of the PostgreSQL server for this test run, starting the cluster on first use;
    None when the run opted out. The URL is exported as RADARLABEL_TEST_PG_URL for subprocesses."""
    global _cluster
    if os.environ.get(PG_ENV):
        return os.environ[PG_ENV]
    if opted_out():
        return None
    if _cluster is None:
        _cluster = start()
        atexit.register(stop)
        os.environ[PG_ENV] = _cluster.url
    return _cluster.url


def stop() -> None:
    """Stop and delete the cluster this process started (if any)."""
    global _cluster
    if _cluster is not None:
        cluster, _cluster = _cluster, None
        if os.environ.get(PG_ENV) == cluster.url:
            del os.environ[PG_ENV]
        cluster.stop()
