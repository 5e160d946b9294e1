"""Server under load: 50 WebSocket clients and 20 REST requests/s against a real server on
loopback, for both loop hostings (thread, process).

Run: ``.venv/bin/python bench/bench_server_load.py [--seconds 60] [--clients 50]
[--period-ms 30] [--hostings thread process]``.
Prints, per hosting: the loop's wake-up lateness p50/p99/max over the run (from the
recorded samples), missed periods, sample→client latency p50/p99 (sample wall time to
receipt), messages received, server CPU (utime+stime of the server process / wall time).
Clients authenticate with the admin API token tests/server_proc.py creates (bearer header on
REST and on the WebSocket handshake), as an MES would.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np
import orjson
import websockets

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from server_proc import ServerProcess


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


async def _client(url: str, end: float, lat: list[float], counts: list[int],
                  headers: dict[str, str]) -> None:
    async with websockets.connect(url, max_size=2**22, additional_headers=headers) as ws:
        hello = orjson.loads(await ws.recv())
        i_wall = hello["fields"].index("wall_time_s")
        n = 0
        while time.time() < end:
            try:
                msg = orjson.loads(await asyncio.wait_for(ws.recv(), 2))
            except TimeoutError:
                continue
            now = time.time()
            if msg["type"] == "samples":
                n += 1
                lat.append(now - msg["rows"][-1][i_wall])
        counts.append(n)


async def _rest(url: str, end: float, rate: float, codes: list[int],
                headers: dict[str, str]) -> None:
    async with httpx.AsyncClient(base_url=url, timeout=5, headers=headers) as c:
        nxt = time.time()
        while time.time() < end:
            r = await c.get("/api/v1/status")
            codes.append(r.status_code)
            nxt += 1.0 / rate
            await asyncio.sleep(max(0.0, nxt - time.time()))


def run(hosting: str, seconds: float, clients: int, period_ms: int = 30) -> str:
    with tempfile.TemporaryDirectory() as tmp:
        srv = ServerProcess(Path(tmp), POLISHCELL_LOOP_HOSTING=hosting,
                            POLISHCELL_PERIOD_MS=str(period_ms)).start()
        try:
            time.sleep(2.0)
            assert srv.proc is not None
            cpu0, t0 = _cpu_s(srv.proc.pid), time.time()
            end = t0 + seconds
            lat: list[float] = []
            counts: list[int] = []
            codes: list[int] = []
            ws_url = srv.url.replace("http", "ws") + "/api/v1/ws/telemetry"

            async def main() -> None:
                tasks = [_client(ws_url, end, lat, counts, srv.ws_headers)
                         for _ in range(clients)]
                tasks.append(_rest(srv.url, end, 20.0, codes, srv.auth_headers))
                await asyncio.gather(*tasks)

            asyncio.run(main())
            cpu = (_cpu_s(srv.proc.pid) - cpu0) / (time.time() - t0)
            st = httpx.get(srv.url + "/api/v1/status", headers=srv.auth_headers).json()["loop"]
        finally:
            srv.stop()
    la = np.array(lat) * 1e3
    return (f"{hosting:7s} {period_ms:2d} ms: loop lateness p50 {st['lateness_p50_ms']:.3f} p99 "
            f"{st['lateness_p99_ms']:.3f} max {st['lateness_max_ms']:.3f} ms, missed "
            f"{st['overruns']} | sample->client p50 {np.percentile(la, 50):.1f} p99 "
            f"{np.percentile(la, 99):.1f} ms | {sum(counts)} msgs to {len(counts)} clients "
            f"({sum(counts) / seconds / max(1, len(counts)):.1f}/s each), REST {len(codes)} "
            f"({sum(c == 200 for c in codes)} ok) | server CPU {cpu * 100:.0f} %")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--clients", type=int, default=50)
    ap.add_argument("--period-ms", type=int, nargs="+", default=[30],
                    help="loop periods to run, one server each (default the paper's 30)")
    ap.add_argument("--hostings", nargs="+", default=["thread", "process"],
                    choices=["thread", "process"])
    a = ap.parse_args()
    print(f"{a.clients} WebSocket clients + 20 REST req/s for {a.seconds:.0f} s, loopback")
    for period in a.period_ms:
        for hosting in a.hostings:
            print(run(hosting, a.seconds, a.clients, period), flush=True)


if __name__ == "__main__":
    main()
