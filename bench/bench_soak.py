"""Load soak: a real server under a plant's worth of clients for minutes, runs back to back.

Load (all on loopback): ``clients`` WebSocket telemetry clients, ``slow`` of them
deliberately slow (a 4 KiB receive buffer; some read one message every 2 s, some drain a
burst every 10 s), an MES-like REST client at ``rest_rate`` requests/s (status, runs list,
events, in turn), and recipe runs started back to back. After ``warmup_s`` the server's
memory is taken, then again at the end.

Reported (``SoakReport``): loop lateness p50/p99/max and missed periods from the recorded
samples; sample→client latency of the fast clients (sample wall time to receipt, both on
this machine's clock); server memory (RSS from /proc, the server process and the loop's
child process) after warm-up and at the end; per slow client the messages the hub dropped
(its ``dropped`` messages) and how often it was disconnected for being too slow (4008);
REST latency and errors; and the recorder's coverage: every sample a fast client received
for a run must be in the database, once.

Run: ``.venv/bin/python bench/bench_soak.py [--seconds 600] [--clients 50] [--slow 5]``
(tests/test_soak.py runs it for 60 s).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import csv
import io
import json
import os
import socket
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import orjson
import websockets

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from server_proc import ServerProcess, quick_recipe

# One pass of ~10 s: runs end and start again all through the soak.
SOAK_RECIPE = quick_recipe("soak pass")
CLOSE_TOO_SLOW = 4008
REST_WORKERS = 10  # concurrent MES connections sharing the request rate


# -- /proc ---------------------------------------------------------------------------------


def rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


def anon_kib(pid: int) -> int:
    """Anonymous (heap) memory of ``pid``: RSS without mapped files."""
    with contextlib.suppress(OSError):
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
            if line.startswith("Anonymous:"):
                return int(line.split()[1])
    return 0


def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def children(pid: int) -> list[int]:
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except OSError:
        return []
    return [int(p) for p in text.split()]


def loop_child(pid: int) -> int | None:
    """The loop's child process of a server (multiprocessing spawn), if any."""
    for c in children(pid):
        with contextlib.suppress(OSError):
            if b"spawn_main" in Path(f"/proc/{c}/cmdline").read_bytes():
                return c
    return None


# -- clients -------------------------------------------------------------------------------


@dataclass
class ClientStats:
    kind: str  # "fast" | "trickle" | "burst"
    messages: int = 0
    samples: int = 0
    dropped: int = 0  # the hub's "dropped" counts received
    disconnects_slow: int = 0  # closed with 4008, or reset without a close frame
    reconnects: int = 0
    errors: list[str] = field(default_factory=list)


@dataclass
class Shared:
    end: float
    fields: list[str] = field(default_factory=list)
    latencies: list[float] = field(default_factory=list)
    seen: set[tuple[int, int]] = field(default_factory=set)  # (run_id, seq) of fast clients
    runs: list[int] = field(default_factory=list)
    runs_completed: int = 0
    rest_codes: dict[int, int] = field(default_factory=dict)
    rest_latency: list[float] = field(default_factory=list)
    rest_errors: list[str] = field(default_factory=list)


def _small_socket(port: int) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.connect(("127.0.0.1", port))
    s.setblocking(False)
    return s


def _handle(raw: str | bytes, sh: Shared, st: ClientStats, idx: tuple[int, int, int],
            record: bool) -> None:
    """Count one received message; fast clients also log latency and (run_id, seq)."""
    now = time.time()
    i_wall, i_seq, i_run = idx
    msg = orjson.loads(raw)
    st.messages += 1
    if msg["type"] == "samples":
        st.samples += len(msg["rows"])
        if st.kind == "fast":
            sh.latencies.append(now - msg["rows"][-1][i_wall])
            if record:
                sh.seen.update((r[i_run], r[i_seq]) for r in msg["rows"] if r[i_run])
    elif msg["type"] == "dropped":
        st.dropped += int(msg["count"])


async def _read(ws: Any, sh: Shared, st: ClientStats, idx: tuple[int, int, int],
                record: bool) -> None:
    """Read until the soak ends, at the client's pace."""
    while time.time() < sh.end:
        left = sh.end - time.time()
        if st.kind == "trickle":  # one message every 2 s
            await asyncio.sleep(min(2.0, left))
            with contextlib.suppress(TimeoutError):
                _handle(await asyncio.wait_for(ws.recv(), 5), sh, st, idx, record)
        elif st.kind == "burst":  # nothing for 10 s, then drain for up to 1 s
            await asyncio.sleep(min(10.0, left))
            t_stop = time.time() + 1.0
            while time.time() < t_stop:
                try:
                    _handle(await asyncio.wait_for(ws.recv(), 0.1), sh, st, idx, record)
                except TimeoutError:
                    break
        else:
            with contextlib.suppress(TimeoutError):
                _handle(await asyncio.wait_for(ws.recv(), 5), sh, st, idx, record)


async def ws_client(srv: ServerProcess, sh: Shared, st: ClientStats, record: bool) -> None:
    """One telemetry client for the whole soak; reconnects when the server drops it."""
    url = srv.ws_url + "/api/v1/ws/telemetry"
    slow = st.kind != "fast"
    while time.time() < sh.end:
        try:
            kw: dict[str, Any] = {"additional_headers": srv.ws_headers, "max_size": 2**22,
                                  "open_timeout": 20}
            if slow:  # a small receive window, so the backlog stays on the server's side
                kw.update(sock=_small_socket(srv.port), max_queue=1)
            async with websockets.connect(url, **kw) as ws:
                hello = orjson.loads(await ws.recv())
                names = hello["fields"]
                sh.fields = sh.fields or names
                idx = (names.index("wall_time_s"), names.index("seq"), names.index("run_id"))
                await _read(ws, sh, st, idx, record)
        except websockets.ConnectionClosed as exc:
            # A slow client's close frame would sit behind its backlog, so the server resets
            # the connection instead (server/wsproto.py): no frame, just the end of the
            # stream, which this client reaches only after the ~30 messages its library
            # had already buffered (a minute at the trickle's pace).
            if (exc.rcvd is not None and exc.rcvd.code == CLOSE_TOO_SLOW) or \
                    (slow and exc.rcvd is None):
                st.disconnects_slow += 1
            else:
                st.errors.append(f"closed {exc.rcvd.code if exc.rcvd else '?'}")
            st.reconnects += 1
            await asyncio.sleep(0.5)
        except (OSError, TimeoutError) as exc:
            st.errors.append(repr(exc)[:120])
            st.reconnects += 1
            await asyncio.sleep(1.0)


async def rest_client(srv: ServerProcess, sh: Shared, rate: float, offset: int = 0) -> None:
    """One MES worker at ``rate`` requests/s: status, runs list, events, in turn."""
    paths = [("/api/v1/status", {}), ("/api/v1/runs", {"limit": 20}),
             ("/api/v1/events", {"limit": 50})]
    async with httpx.AsyncClient(base_url=srv.url, headers=srv.auth_headers,
                                 timeout=10) as c:
        nxt = time.time() + offset / (rate * REST_WORKERS)
        i = offset
        while time.time() < sh.end:
            path, params = paths[i % len(paths)]
            i += 1
            t0 = time.perf_counter()
            try:
                r = await c.get(path, params=params)
                sh.rest_codes[r.status_code] = sh.rest_codes.get(r.status_code, 0) + 1
                sh.rest_latency.append(time.perf_counter() - t0)
            except httpx.HTTPError as exc:
                sh.rest_errors.append(repr(exc)[:120])
            nxt += 1.0 / rate
            await asyncio.sleep(max(0.0, nxt - time.time()))


async def _sample_rss(pid: int, sh: Shared, out: list[tuple[float, int]]) -> None:
    t0 = time.time()
    while time.time() < sh.end:
        out.append((time.time() - t0, rss_kib(pid)))
        await asyncio.sleep(min(15.0, max(0.1, sh.end - time.time())))


async def run_driver(srv: ServerProcess, sh: Shared, recipe_id: int) -> None:
    """Start a run whenever the cell is IDLE without one: runs back to back."""
    async with httpx.AsyncClient(base_url=srv.url, headers=srv.auth_headers,
                                 timeout=10) as c:
        n = 0
        while time.time() < sh.end - 2.0:
            try:
                st = (await c.get("/api/v1/status")).json()
                if st["state"] == "IDLE" and not st["run"]:
                    n += 1
                    r = await c.post("/api/v1/runs", json={"recipe_id": recipe_id,
                                                           "part_serial": f"SOAK-{n}"})
                    if r.status_code == 201:
                        sh.runs.append(r.json()["id"])
            except httpx.HTTPError as exc:
                sh.rest_errors.append(f"driver: {exc!r}"[:120])
            await asyncio.sleep(0.25)


# -- the soak ------------------------------------------------------------------------------


@dataclass
class SoakReport:
    seconds: float
    clients: int
    slow_clients: int
    rest_rate: float
    runs_started: int
    runs_completed: int
    samples_recorded: int
    lateness_p50_ms: float
    lateness_p99_ms: float
    lateness_max_ms: float
    missed_periods: int
    latency_p50_ms: float
    latency_p99_ms: float
    latency_max_ms: float
    rss_start_kib: int
    rss_end_kib: int
    rss_growth_pct: float
    child_rss_start_kib: int
    child_rss_end_kib: int
    child_rss_growth_pct: float
    anon_start_kib: int  # the server's heap (RSS less mapped files)
    anon_end_kib: int
    rss_series: list[tuple[float, int]]  # (s after warm-up, KiB) every 15 s
    server_cpu_pct: float
    rest_requests: int
    rest_non_200: int
    rest_p50_ms: float
    rest_p99_ms: float
    fast_dropped: int
    fast_messages_per_client_s: float
    slow: list[dict[str, Any]]
    recorder_missing: int  # samples a fast client got that are not in the database
    recorder_duplicates: int
    recorder_dropped_by_ring: int
    seq_gaps_in_db: int  # missing seqs inside a run's recorded range
    recorder_pending: int  # rows the recorder still holds at the end (healthz)
    hub_dropped_messages: int  # what the server dropped for slow clients (status telemetry)
    hub_slow_disconnects: int
    client_errors: list[str]

    def lines(self) -> list[str]:
        s = self
        out = [
            f"{s.clients} WebSocket clients ({s.slow_clients} slow) + MES REST at "
            f"{s.rest_rate:.0f}/s for {s.seconds:.0f} s, runs back to back "
            f"({s.runs_started} started, {s.runs_completed} completed)",
            f"loop lateness p50 {s.lateness_p50_ms:.3f} / p99 {s.lateness_p99_ms:.3f} / max "
            f"{s.lateness_max_ms:.3f} ms over {s.samples_recorded} recorded samples; "
            f"missed periods {s.missed_periods}",
            f"sample->client latency (fast clients) p50 {s.latency_p50_ms:.1f} / p99 "
            f"{s.latency_p99_ms:.1f} / max {s.latency_max_ms:.1f} ms; "
            f"{s.fast_messages_per_client_s:.1f} msgs/s per fast client, dropped "
            f"{s.fast_dropped}",
            f"server RSS {s.rss_start_kib / 1024:.1f} -> {s.rss_end_kib / 1024:.1f} MiB "
            f"({s.rss_growth_pct:+.2f} %), loop process {s.child_rss_start_kib / 1024:.1f} -> "
            f"{s.child_rss_end_kib / 1024:.1f} MiB ({s.child_rss_growth_pct:+.2f} %), server "
            f"heap {s.anon_start_kib / 1024:.1f} -> {s.anon_end_kib / 1024:.1f} MiB, server "
            f"CPU {s.server_cpu_pct:.0f} %",
            "server RSS every 15 s (MiB): " + " ".join(f"{k / 1024:.1f}"
                                                       for _, k in s.rss_series),
            f"REST {s.rest_requests} requests, {s.rest_non_200} not 200, p50 "
            f"{s.rest_p50_ms:.1f} / p99 {s.rest_p99_ms:.1f} ms",
            "slow clients: " + "; ".join(
                f"{c['kind']}: dropped {c['dropped']}, disconnected {c['disconnects_slow']}x"
                for c in s.slow),
            f"server side: {s.hub_dropped_messages} messages dropped for slow clients, "
            f"{s.hub_slow_disconnects} slow clients disconnected (status telemetry)",
            f"recorder: {s.recorder_missing} samples missing, {s.recorder_duplicates} "
            f"duplicates, {s.recorder_dropped_by_ring} dropped by the ring, {s.seq_gaps_in_db} "
            f"seq gaps inside runs, {s.recorder_pending} pending",
        ]
        if s.client_errors:
            out.append(f"client errors: {s.client_errors[:5]}")
        return out


def _csv_rows(c: httpx.Client, run_id: int) -> list[dict[str, str]]:
    r = c.get(f"/api/v1/runs/{run_id}/samples.csv", timeout=60)
    r.raise_for_status()
    return list(csv.DictReader(io.StringIO(r.text)))


def run_soak(seconds: float = 60.0, clients: int = 50, slow: int = 5, rest_rate: float = 50.0,
             warmup_s: float = 15.0, data_dir: Path | None = None) -> SoakReport:
    with tempfile.TemporaryDirectory() as tmp:
        srv = ServerProcess((data_dir or Path(tmp)) / "data")
        try:
            srv.start(timeout=90)
            return _soak(srv, seconds, clients, slow, rest_rate, warmup_s)
        finally:
            srv.stop()


def _soak(srv: ServerProcess, seconds: float, clients: int, slow: int, rest_rate: float,
          warmup_s: float) -> SoakReport:
    assert srv.proc is not None
    pid = srv.proc.pid
    with srv.client() as c:
        r = c.post("/api/v1/recipes", json=SOAK_RECIPE)
        r.raise_for_status()
        recipe_id = r.json()["id"]
    child = loop_child(pid)
    t_start = time.time()
    sh = Shared(end=t_start + warmup_s + seconds)
    kinds = ["trickle" if i % 2 == 0 else "burst" for i in range(slow)]
    stats = [ClientStats("fast") for _ in range(clients - slow)] + [ClientStats(k) for k in kinds]
    marks: dict[str, float] = {}
    rss_series: list[tuple[float, int]] = []

    async def main() -> None:
        tasks = [asyncio.create_task(ws_client(srv, sh, st, record=(i < 3)))
                 for i, st in enumerate(stats)]
        tasks += [asyncio.create_task(rest_client(srv, sh, rest_rate / REST_WORKERS, i))
                  for i in range(REST_WORKERS)]
        tasks.append(asyncio.create_task(run_driver(srv, sh, recipe_id)))
        await asyncio.sleep(warmup_s)
        marks["rss0"], marks["cpu0"], marks["t0"] = rss_kib(pid), cpu_s(pid), time.time()
        marks["anon0"] = anon_kib(pid)
        tasks.append(asyncio.create_task(_sample_rss(pid, sh, rss_series)))
        marks["crss0"] = rss_kib(child) if child else 0
        marks["lat0"] = len(sh.latencies)
        marks["msgs0"] = sum(s.messages for s in stats if s.kind == "fast")
        await asyncio.gather(*tasks)

    asyncio.run(main())
    t1 = time.time()
    rss1, cpu1, anon1 = rss_kib(pid), cpu_s(pid), anon_kib(pid)
    crss1 = rss_kib(child) if child else 0

    # Let the current run finish or stop it, and the recorder flush (<= 1 s).
    with srv.client(timeout=30) as c:
        st = c.get("/api/v1/status").json()
        if st["run"]:
            c.post(f"/api/v1/runs/{st['run']['run_id']}/stop")
        time.sleep(3.0)
        health = c.get("/healthz").json()
        status = c.get("/api/v1/status").json()
        runs = [c.get(f"/api/v1/runs/{rid}").json() for rid in sh.runs]
        lateness: list[float] = []
        stored: set[tuple[int, int]] = set()
        duplicates = gaps = n_rows = 0
        missed = 0
        for rid in sh.runs:
            rows = _csv_rows(c, rid)
            seqs = [int(float(r["seq"])) for r in rows]
            n_rows += len(seqs)
            duplicates += len(seqs) - len(set(seqs))
            stored.update((rid, s) for s in seqs)
            if seqs:
                span = max(seqs) - min(seqs) + 1
                gaps += span - len(set(seqs))
            # only samples after warm-up count for timing
            lateness.extend(float(r["lateness_s"]) for r in rows
                            if float(r["wall_time_s"]) >= marks["t0"])
        missed = int(status["loop"]["overruns"])
    lat = np.array(lateness) * 1e3 if lateness else np.zeros(1)
    cl = np.array(sh.latencies[int(marks["lat0"]):]) * 1e3 if sh.latencies else np.zeros(1)
    rl = np.array(sh.rest_latency) * 1e3 if sh.rest_latency else np.zeros(1)
    span_s = t1 - marks["t0"]
    fast = [s for s in stats if s.kind == "fast"]
    fast_msgs = sum(s.messages for s in fast) - marks["msgs0"]
    # A fast client's last second before the end may not be flushed yet when it was
    # recorded: the recorder flushes every <= 1 s and we waited 3 s, so nothing is exempt.
    missing = len(sh.seen - stored)
    completed = sum(1 for r in runs if r["status"] == "completed")
    errors = [e for s in stats for e in s.errors] + sh.rest_errors
    return SoakReport(
        seconds=span_s, clients=clients, slow_clients=slow, rest_rate=rest_rate,
        runs_started=len(sh.runs), runs_completed=completed, samples_recorded=n_rows,
        lateness_p50_ms=float(np.percentile(lat, 50)),
        lateness_p99_ms=float(np.percentile(lat, 99)), lateness_max_ms=float(lat.max()),
        missed_periods=missed,
        latency_p50_ms=float(np.percentile(cl, 50)), latency_p99_ms=float(np.percentile(cl, 99)),
        latency_max_ms=float(cl.max()),
        rss_start_kib=int(marks["rss0"]), rss_end_kib=rss1,
        rss_growth_pct=100.0 * (rss1 - marks["rss0"]) / marks["rss0"],
        child_rss_start_kib=int(marks["crss0"]), child_rss_end_kib=crss1,
        child_rss_growth_pct=(100.0 * (crss1 - marks["crss0"]) / marks["crss0"]
                              if marks["crss0"] else 0.0),
        anon_start_kib=int(marks["anon0"]), anon_end_kib=anon1,
        rss_series=rss_series,
        server_cpu_pct=100.0 * (cpu1 - marks["cpu0"]) / span_s,
        rest_requests=sum(sh.rest_codes.values()),
        rest_non_200=sum(v for k, v in sh.rest_codes.items() if k != 200),
        rest_p50_ms=float(np.percentile(rl, 50)), rest_p99_ms=float(np.percentile(rl, 99)),
        fast_dropped=sum(s.dropped for s in fast),
        fast_messages_per_client_s=fast_msgs / max(1, len(fast)) / span_s,
        slow=[asdict(s) for s in stats if s.kind != "fast"],
        recorder_missing=missing, recorder_duplicates=duplicates,
        recorder_dropped_by_ring=int(status["loop"]["dropped_samples"].get("recorder", 0)),
        seq_gaps_in_db=gaps,
        recorder_pending=int(health["recorder"]["rows_pending"]),
        hub_dropped_messages=int(status["telemetry"]["dropped_messages"]),
        hub_slow_disconnects=int(status["telemetry"]["slow_disconnects"]),
        client_errors=errors[:20],
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=600.0)
    ap.add_argument("--clients", type=int, default=50)
    ap.add_argument("--slow", type=int, default=5)
    ap.add_argument("--rest-rate", type=float, default=50.0)
    ap.add_argument("--warmup", type=float, default=15.0)
    ap.add_argument("--json", action="store_true", help="print the report as JSON too")
    a = ap.parse_args()
    rep = run_soak(a.seconds, a.clients, a.slow, a.rest_rate, a.warmup)
    for line in rep.lines():
        print(line)
    if a.json:
        print(json.dumps(asdict(rep)))


if __name__ == "__main__":
    main()
