"""Fixtures for the HMI browser tests: a real ``polishcell serve`` on the simulated cell and
Debian's chromium driven by Playwright (never a downloaded browser).

One server per test session on free loopback ports with a temporary data directory; a test
may kill and restart it on the same port (``HmiServer.kill`` / ``HmiServer.start``). Before
the first start, users (one per role) and an admin API token are created with the
``polishcell users`` / ``tokens`` commands; the tests' own API calls use the token, the
browser logs in like an operator would (``page`` is signed in as an engineer).
Screenshots go to ``test-artifacts/`` (gitignored).
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
import warnings
from collections.abc import Callable, Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import httpx
import pytest

ROOT = Path(__file__).resolve().parents[2]
ARTIFACTS = ROOT / "test-artifacts"
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking"]
VIEWPORT = {"width": 1280, "height": 800}  # a common 15" industrial touch panel
# name -> (role, password); test-only accounts in a throw-away data directory
USERS = {
    "view": ("viewer", "view-Passw0rd-hmi"),
    "op": ("operator", "op-Passw0rd-hmi"),
    "eng": ("engineer", "eng-Passw0rd-hmi"),
}
# Alarms that say the control loop itself was starved of CPU (not something the HMI did).
LOOP_TIMING_CODES = ("WATCHDOG", "DEADLINE_MISSES")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def polishcell_exe() -> list[str]:
    exe = ROOT / ".venv" / "bin" / "polishcell"
    if exe.exists():
        return [str(exe)]
    return [sys.executable, "-m", "server.cli"]


class HmiServer:
    """``polishcell serve --host 127.0.0.1 --port <port>`` as a subprocess."""

    def __init__(self, data_dir: Path) -> None:
        self.data_dir = data_dir
        self.port = free_port()
        self.viewer_port = free_port()
        self.env = {**os.environ, "POLISHCELL_DATA_DIR": str(data_dir),
                    "POLISHCELL_VIEWER_PORT": str(self.viewer_port)}
        self.proc: subprocess.Popen[bytes] | None = None
        self.log = data_dir / "server.log"
        self.starts = 0
        self.token: str | None = None

    def cli(self, *args: str, stdin: str | None = None) -> str:
        r = subprocess.run([*polishcell_exe(), *args], env=self.env, cwd=ROOT, input=stdin,
                           capture_output=True, text=True, timeout=60)
        if r.returncode != 0:
            raise RuntimeError(f"polishcell {' '.join(args)}: {r.stderr.strip()}")
        return r.stdout

    def provision(self) -> HmiServer:
        """An admin API token (CLI, before the first start); the users come in ``start``."""
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.token = self.cli("tokens", "create", "hmi-browser-tests", "--role", "admin",
                              "--expires-days", "1").strip().splitlines()[-1]
        return self

    def _create_users(self) -> None:
        for name, (role, password) in USERS.items():
            r = self.api("POST", "users", {"username": name, "role": role,
                                           "password": password})
            assert r.status_code in (201, 409), r.text  # 409: already there (restart)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self, timeout: float = 90.0) -> HmiServer:
        self.data_dir.mkdir(parents=True, exist_ok=True)
        log = self.log.open("ab")
        self.proc = subprocess.Popen(
            [*polishcell_exe(), "serve", "--host", "127.0.0.1", "--port", str(self.port)],
            env=self.env, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
            start_new_session=True)  # its own process group: the loop child goes with it
        self.starts += 1
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited ({self.proc.returncode}):\n{self.tail()}")
            try:
                if self.api("GET", "status", timeout=1.0).status_code == 200:
                    if self.starts == 1:
                        self._create_users()
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise RuntimeError(f"server did not answer within {timeout} s:\n{self.tail()}")

    def _kill_group(self) -> None:
        # A SIGKILLed server does not take its loop child process with it (reported); a
        # crash test must not leave one running, so the whole process group goes.
        if self.proc is not None:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.proc.pid, signal.SIGKILL)

    def kill(self) -> None:
        """Hard stop, like a crash or a power cut of the server PC."""
        if self.proc and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(10)
        self._kill_group()

    def stop(self) -> None:
        if self.proc and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.send_signal(signal.SIGKILL)
                self.proc.wait(10)
        self._kill_group()

    def tail(self, n: int = 3000) -> str:
        try:
            return self.log.read_text(errors="replace")[-n:]
        except OSError:
            return ""

    # -- API helpers for the tests ----------------------------------------------------------
    def api(self, method: str, path: str, json: Any = None, **kw: Any) -> httpx.Response:
        headers = {"Authorization": f"Bearer {self.token}"} if self.token else {}
        kw.setdefault("timeout", 10.0)
        return httpx.request(method, f"{self.url}/api/v1/{path.lstrip('/')}", json=json,
                             headers=headers, **kw)

    def status(self) -> dict[str, Any]:
        r = self.api("GET", "status")
        r.raise_for_status()
        return r.json()

    def loop_timing_alarms_since(self, since: datetime) -> list[str]:
        r = self.api("GET", "alarms", params={"state": "all", "since": since.isoformat(),
                                              "limit": 200})
        return [a["code"] for a in r.json()["items"] if a["code"] in LOOP_TIMING_CODES]

    def ensure_idle(self, timeout: float = 20.0) -> None:
        """Bring the cell to IDLE: reset a fault/e-stop, retract, stop an active run."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            st = self.status()
            if st["run"]:
                self.api("POST", f"runs/{st['run']['run_id']}/stop")
            elif st["state"] in ("FAULT", "ESTOP"):
                self.api("POST", "control/reset")
            elif st["state"] in ("PRELOAD", "APPROACH", "REGULATING"):
                self.api("POST", "control/retract")
            elif st["state"] == "IDLE":
                return
            time.sleep(0.5)
        raise AssertionError(f"cell did not reach IDLE: {self.status()['state']} "
                             f"({self.status()['reason']})")


@pytest.fixture(scope="session")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[HmiServer]:
    srv = HmiServer(tmp_path_factory.mktemp("hmi") / "data").provision().start()
    yield srv
    srv.stop()


@pytest.fixture(scope="session")
def browser() -> Iterator[Any]:
    if not Path(CHROMIUM).exists():
        pytest.skip(f"{CHROMIUM} not installed (make system-deps)")
    from playwright.sync_api import sync_playwright

    pw = sync_playwright().start()
    b = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
    yield b
    b.close()
    pw.stop()


def login(ctx: Any, server: HmiServer, user: str) -> None:
    """Sign the browser context in (the session cookie lands in the context)."""
    r = ctx.request.post(f"{server.url}/api/v1/auth/login",
                         data={"username": user, "password": USERS[user][1]})
    assert r.ok, r.text()


@pytest.fixture
def new_page(browser: Any, server: HmiServer) -> Iterator[Callable[..., Any]]:
    """``new_page(user=None)``: a page in a fresh browser context, signed in as ``user``."""
    contexts: list[Any] = []

    def make(user: str | None = None) -> Any:
        ctx = browser.new_context(viewport=VIEWPORT, base_url=server.url, accept_downloads=True)
        contexts.append(ctx)
        if user:
            login(ctx, server, user)
        pg = ctx.new_page()
        pg.hmi_errors = []  # uncaught JavaScript errors (a test may triage them)
        pg.on("pageerror", lambda e: pg.hmi_errors.append(str(e)))
        pg.set_default_timeout(10_000)
        pages.append(pg)
        return pg

    pages: list[Any] = []
    yield make
    errors = [e for pg in pages for e in pg.hmi_errors]
    for ctx in contexts:
        ctx.close()
    assert not errors, f"JavaScript errors on the page: {errors}"


@pytest.fixture
def page(new_page: Callable[..., Any]) -> Any:
    return new_page("eng")


@pytest.fixture(scope="session")
def artifacts() -> Path:
    ARTIFACTS.mkdir(exist_ok=True)
    return ARTIFACTS


@pytest.fixture
def shot(artifacts: Path) -> Any:
    """``shot(page, name, full_page=False)``: a screenshot in test-artifacts/<name>.png."""

    def take(page: Any, name: str, full_page: bool = False, timeout: float = 20_000) -> Path:
        path = artifacts / f"{name}.png"
        page.screenshot(path=str(path), full_page=full_page, timeout=timeout)
        return path

    return take


@pytest.fixture
def loop_retry(server: HmiServer) -> Callable[..., Any]:
    """``loop_retry(fn)``: run ``fn``; if it fails AND the server recorded a loop-timing
    alarm (WATCHDOG, DEADLINE_MISSES) meanwhile, bring the cell back to IDLE and try again.

    On a loaded CI machine the 30 ms loop can be starved of CPU and latch a FAULT at any
    moment, which would fail a state-dependent HMI check for a reason unrelated to the HMI.
    Only failures with that evidence are retried, and each retry is reported as a warning.
    """

    def run(fn: Callable[[], Any], attempts: int = 3) -> Any:
        for attempt in range(1, attempts + 1):
            since = datetime.now(UTC) - timedelta(seconds=1)
            try:
                return fn()
            except Exception as exc:
                codes = server.loop_timing_alarms_since(since)
                if not codes or attempt == attempts:
                    raise
                warnings.warn(f"attempt {attempt} failed while the control loop was starved "
                              f"({', '.join(sorted(set(codes)))}): {str(exc)[:200]}; retrying",
                              stacklevel=2)
                server.ensure_idle()
        return None

    return run
