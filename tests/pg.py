"""A real PostgreSQL server for the tests, started on loopback by the tests themselves.

``pg_server`` (session scope) finds Debian's server binaries (``/usr/lib/postgresql/<v>/bin``,
the newest version; or ``initdb`` on ``PATH``), runs ``initdb`` into a temporary directory and
starts it with ``pg_ctl`` on a free port on 127.0.0.1, with the unix socket in that directory
too, so it touches nothing of the machine's own clusters. Tests run as root, which
PostgreSQL refuses, so as root the server runs as the ``postgres`` user (``runuser``). It is
stopped and removed at the end of the session. Durability is switched off (``fsync=off``
etc.): these are throw-away databases and it makes them several times faster.

Each test gets a clean database at head (``PgServer.database()``): the first ones are clones
of a template migrated once per session (``CREATE DATABASE ... TEMPLATE``, ~0.7 s here);
a database a test has finished with goes back to a free list and is handed out again after
``TRUNCATE ... RESTART IDENTITY`` of every table (~0.15 s), but only if its schema still has
the template's fingerprint (columns, indexes, constraints, tablespaces, Alembic revision,
database-level settings such as ``default_transaction_read_only``):
a test that migrated, altered or broke its schema makes the next one get a new clone.
``database(migrated=False)`` is always a new, empty database, dropped afterwards.

``POLISHCELL_TEST_POSTGRES_URL`` instead points the tests at an existing server; the user
in it must be allowed to create databases.

Skipped, with the reason, only when no PostgreSQL binaries exist (``make system-deps``
installs Debian's ``postgresql``; CI does).
"""

from __future__ import annotations

import contextlib
import glob
import itertools
import os
import pwd
import shutil
import socket
import subprocess
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy.engine import make_url

URL_ENV = "POLISHCELL_TEST_POSTGRES_URL"
TEMPLATE = "polishcell_template"
# Everything a test could have changed in a schema, as one hash.
FINGERPRINT_SQL = """
SELECT md5(coalesce(string_agg(x, '|' ORDER BY x), '')) FROM (
  SELECT 'c:' || table_name || '.' || column_name || ':' || data_type || ':' || is_nullable
         || ':' || coalesce(column_default, '') AS x
    FROM information_schema.columns WHERE table_schema = 'public'
  UNION ALL SELECT 'i:' || indexname || ':' || indexdef || ':' || coalesce(tablespace, '')
    FROM pg_indexes WHERE schemaname = 'public'
  UNION ALL SELECT 't:' || tablename || ':' || coalesce(tablespace, '')
    FROM pg_tables WHERE schemaname = 'public'
  UNION ALL SELECT 'k:' || conname || ':' || pg_get_constraintdef(oid)
    FROM pg_constraint WHERE connamespace = 'public'::regnamespace
  UNION ALL SELECT 'v:' || version_num FROM alembic_version
  UNION ALL SELECT 's:' || array_to_string(setconfig, ',') FROM pg_db_role_setting
    WHERE setdatabase = (SELECT oid FROM pg_database WHERE datname = current_database())
) s
"""
SERVER_OPTIONS = ("-c listen_addresses=127.0.0.1 -c fsync=off -c synchronous_commit=off "
                  "-c full_page_writes=off -c max_connections=200 -c shared_buffers=32MB "
                  "-c log_min_messages=warning")


def find_bin_dir() -> Path | None:
    """Directory holding initdb/pg_ctl/postgres: Debian's newest, else the one on PATH."""
    dirs = sorted(glob.glob("/usr/lib/postgresql/*/bin"),
                  key=lambda d: [int(p) if p.isdigit() else 0
                                 for p in Path(d).parent.name.split(".")])
    for d in reversed(dirs):
        if all((Path(d) / exe).is_file() for exe in ("initdb", "pg_ctl", "postgres")):
            return Path(d)
    initdb = shutil.which("initdb")
    if initdb:
        d = Path(initdb).resolve().parent
        if (d / "pg_ctl").is_file() and (d / "postgres").is_file():
            return d
    return None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class PgServer:
    """A PostgreSQL server the tests may create and drop databases on."""

    def __init__(self, base_url: str) -> None:
        self.base_url = make_url(base_url)  # any database; its server and credentials count
        self._names = itertools.count(1)
        self._lock = threading.Lock()
        self._template_ready = False
        self._fingerprint: str | None = None
        self._free: list[str] = []  # clean-able databases at head, not in use
        self._all: set[str] = set()
        self.log_file: Path | None = None

    def url(self, database: str) -> str:
        return self.base_url.set(database=database).render_as_string(hide_password=False)

    def admin(self, dbname: str = "postgres") -> Any:
        """An autocommit psycopg connection (default: the maintenance database)."""
        import psycopg

        u = self.base_url
        return psycopg.connect(host=u.host, port=u.port, user=u.username,
                               password=u.password, dbname=dbname, autocommit=True)

    def execute(self, sql: str) -> None:
        with self.admin() as conn:
            conn.execute(sql)

    def create_database(self, name: str, template: str | None = None) -> str:
        tmpl = f" TEMPLATE {template}" if template else ""
        self.execute(f'CREATE DATABASE "{name}"{tmpl}')
        return self.url(name)

    def drop_database(self, name: str) -> None:
        self.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')

    def _ensure_template(self) -> None:
        with self._lock:
            if self._template_ready:
                return
            from server.db.session import Database

            self.drop_database(TEMPLATE)
            self.create_database(TEMPLATE)
            db = Database(self.url(TEMPLATE))
            db.upgrade()
            db.dispose()  # a template must have no connections when it is cloned
            with self.admin(TEMPLATE) as conn:
                self._fingerprint = conn.execute(FINGERPRINT_SQL).fetchone()[0]
            self._template_ready = True

    def fresh_database(self, migrated: bool = True) -> str:
        """A new database (cloned at head when ``migrated``, else empty); its name."""
        name = f"pc_test_{os.getpid()}_{next(self._names)}"
        if migrated:
            self._ensure_template()
        self.create_database(name, TEMPLATE if migrated else None)
        self._all.add(name)
        return name

    def _clean(self, name: str) -> bool:
        """Empty a used database in place; False when its schema is not the template's."""
        with self.admin(name) as conn:
            conn.execute("SELECT pg_terminate_backend(pid) FROM pg_stat_activity "
                         "WHERE datname = current_database() AND pid <> pg_backend_pid()")
            if conn.execute(FINGERPRINT_SQL).fetchone()[0] != self._fingerprint:
                return False
            tables = [r[0] for r in conn.execute(
                "SELECT quote_ident(tablename) FROM pg_tables WHERE schemaname = 'public' "
                "AND tablename <> 'alembic_version'")]
            conn.execute("SET lock_timeout = '10s'")
            conn.execute(f"TRUNCATE {', '.join(tables)} RESTART IDENTITY CASCADE")
        return True

    def acquire(self) -> str:
        """A clean database at head, reused when possible (module docstring)."""
        self._ensure_template()
        while True:
            with self._lock:
                name = self._free.pop() if self._free else None
            if name is None:
                return self.fresh_database()
            try:
                if self._clean(name):
                    return name
            except Exception:
                pass
            self.drop_database(name)
            self._all.discard(name)

    def release(self, name: str) -> None:
        with self._lock:
            self._free.append(name)

    @contextlib.contextmanager
    def database(self, migrated: bool = True, reuse: bool = True) -> Iterator[str]:
        """A clean database's URL for the duration of the block: at head when ``migrated``
        (reused unless ``reuse`` is false), else empty; new ones are dropped afterwards."""
        if migrated and reuse:
            name = self.acquire()
            try:
                yield self.url(name)
            finally:
                self.release(name)
            return
        name = self.fresh_database(migrated)
        try:
            yield self.url(name)
        finally:
            self.drop_database(name)
            self._all.discard(name)

    def stop(self) -> None:
        for name in [*self._all, TEMPLATE]:
            with contextlib.suppress(Exception):
                self.drop_database(name)


class LocalPgServer(PgServer):
    """initdb + pg_ctl in a temporary directory, owned by ``postgres`` when run as root."""

    def __init__(self, bin_dir: Path) -> None:
        self.bin_dir = bin_dir
        self.dir = Path(tempfile.mkdtemp(prefix="polishcell-pg-"))
        self.data = self.dir / "data"
        self.log_file = self.dir / "server.log"
        self.run_as: str | None = None
        if os.geteuid() == 0:
            try:
                pw = pwd.getpwnam("postgres")
            except KeyError:
                shutil.rmtree(self.dir, ignore_errors=True)
                pytest.skip("running as root and there is no 'postgres' user to run "
                            "PostgreSQL as (install Debian's postgresql package)")
            os.chown(self.dir, pw.pw_uid, pw.pw_gid)
            self.run_as = "postgres"
        self.port = 0
        self._initdb()
        self._start()
        super().__init__(f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/postgres")
        self.log_file = self.dir / "server.log"

    def _cmd(self, *args: str) -> list[str]:
        prefix = ["runuser", "-u", self.run_as, "--"] if self.run_as else []
        return [*prefix, *args]

    def _run(self, *args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
        return subprocess.run(self._cmd(*args), capture_output=True, text=True,
                              timeout=timeout, cwd=self.dir)

    def _initdb(self) -> None:
        r = self._run(str(self.bin_dir / "initdb"), "-D", str(self.data), "-U", "postgres",
                      "--auth=trust", "-E", "UTF8", "--no-locale", "--no-sync")
        if r.returncode != 0:
            raise RuntimeError(f"initdb failed: {r.stdout}\n{r.stderr}")

    def _start(self) -> None:
        last = ""
        for _attempt in range(5):  # the free port may be taken between choosing and binding
            self.port = _free_port()
            opts = f"-p {self.port} -k {self.dir} {SERVER_OPTIONS}"
            r = self._run(str(self.bin_dir / "pg_ctl"), "-D", str(self.data), "-l",
                          str(self.dir / "server.log"), "-w", "-t", "60", "-o", opts, "start")
            if r.returncode == 0:
                return
            last = r.stdout + r.stderr
            with contextlib.suppress(OSError):
                last += (self.dir / "server.log").read_text()[-2000:]
        raise RuntimeError(f"pg_ctl start failed: {last}")

    def stop(self) -> None:
        self._run(str(self.bin_dir / "pg_ctl"), "-D", str(self.data), "-m", "fast", "-w",
                  "stop", timeout=60)
        shutil.rmtree(self.dir, ignore_errors=True)


def start_pg_server() -> PgServer:
    """The server to use: ``$POLISHCELL_TEST_POSTGRES_URL``, else a local one (or skip)."""
    url = os.environ.get(URL_ENV)
    if url:
        return PgServer(url)
    bin_dir = find_bin_dir()
    if bin_dir is None:
        pytest.skip("no PostgreSQL server binaries (initdb, pg_ctl) under "
                    "/usr/lib/postgresql/*/bin or on PATH: `apt-get install postgresql` "
                    f"(make system-deps), or set {URL_ENV}")
    return LocalPgServer(bin_dir)


@pytest.fixture(scope="session")
def pg_server() -> Iterator[PgServer]:
    """A running PostgreSQL server for the whole session (see the module docstring)."""
    server = start_pg_server()
    try:
        yield server
    finally:
        server.stop()


@pytest.fixture
def pg_url(pg_server: PgServer) -> Iterator[str]:
    """The URL of a fresh database migrated to head, dropped after the test."""
    with pg_server.database() as url:
        yield url
