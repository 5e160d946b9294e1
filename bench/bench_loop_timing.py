"""Loop wake-up lateness on the wall clock: idle, beside a busy asyncio thread, at 5 ms,
and hosted in a child process (the ``process`` hosting of the server).

Run: ``.venv/bin/python bench/bench_loop_timing.py [--seconds 60]``. Prints lateness
p50/p99/max (ms), missed periods and the loop's own compute time (sim read excluded) for
each setup, measured in the same run. The busy load is an asyncio loop in the main thread
doing ``orjson``/``json`` encoding without pause (the worst a busy server can do), with the
server's mitigation (switch interval 0.5 ms) applied.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import threading
import time

import numpy as np

from control.daq import create_backend
from control.loop import ControlLoop, LoopConfig
from control.sample import SampleRing
from server.hosting import SWITCH_INTERVAL_S, LoopSpec, ProcessHost


def _stats(rows: np.ndarray) -> str:
    late = rows["lateness_s"] * 1e3
    comp = rows["compute_s"] * 1e6
    missed = int(rows["seq"][-1] - rows["seq"][0] + 1 - len(rows))
    return (f"n={len(rows):6d} lateness p50 {np.percentile(late, 50):6.3f} p99 "
            f"{np.percentile(late, 99):6.3f} max {late.max():7.3f} ms | missed {missed:3d} | "
            f"compute p50 {np.percentile(comp, 50):5.0f} p99 {np.percentile(comp, 99):5.0f} us")


def run_thread(period_s: float, seconds: float, busy: bool, prio: int) -> str:
    cell = create_backend("sim", seed=0, paced=True)
    ring = SampleRing(int(seconds / period_s) + 100)
    loop = ControlLoop(cell, LoopConfig(period_s=period_s, realtime_priority=prio), ring=ring)
    reader = loop.ring.reader()
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    stop = threading.Event()

    async def hog() -> None:
        payload = {"rows": [[float(i) * 1.1 for i in range(34)] for _ in range(40)]}
        while not stop.is_set():
            json.dumps(payload)
            await asyncio.sleep(0)

    loop.start()
    if busy:
        t_end = time.monotonic() + seconds

        async def main() -> None:
            task = asyncio.create_task(hog())
            while time.monotonic() < t_end:
                await asyncio.sleep(0.05)
            stop.set()
            await task

        asyncio.run(main())
    else:
        time.sleep(seconds)
    loop.stop()
    rows = reader.read().rows[10:]  # skip start-up
    return _stats(rows)


def run_process(period_s: float, seconds: float, busy: bool, prio: int) -> str:
    host = ProcessHost(LoopSpec(backend_options={"seed": 0, "paced": True},
                                config=LoopConfig(period_s=period_s, realtime_priority=prio),
                                ring_capacity=int(seconds / period_s) + 100))
    reader = host.ring.reader()
    host.start()
    time.sleep(2.0)  # child start-up
    reader.cursor = host.ring.head
    stop = threading.Event()
    if busy:
        async def main() -> None:
            payload = {"rows": [[float(i) * 1.1 for i in range(34)] for _ in range(40)]}
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                json.dumps(payload)
                await asyncio.sleep(0)
        asyncio.run(main())
    else:
        time.sleep(seconds)
    stop.set()
    rows = reader.read().rows
    host.stop()
    return _stats(rows)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--realtime-priority", type=int, default=10,
                    help="SCHED_FIFO priority of the loop thread (the server's default 10; 0 = "
                         "ordinary scheduling)")
    a = ap.parse_args()
    s = a.seconds
    p = tp = a.realtime_priority
    print(f"loop wake-up lateness, {s:.0f} s per setup (2-core machine), loop thread "
          f"SCHED_FIFO priority {p or 'none'}")
    print(f"thread,  30 ms, idle           : {run_thread(0.030, s, False, tp)}")
    print(f"thread,  30 ms, busy asyncio   : {run_thread(0.030, s, True, tp)}")
    print(f"thread,   5 ms, idle           : {run_thread(0.005, s, False, tp)}")
    print(f"thread,   5 ms, busy asyncio   : {run_thread(0.005, s, True, tp)}")
    print(f"process, 30 ms, idle           : {run_process(0.030, s, False, p)}")
    print(f"process, 30 ms, busy asyncio   : {run_process(0.030, s, True, p)}")
    print(f"process,  5 ms, idle           : {run_process(0.005, s, False, p)}")
    print(f"process,  5 ms, busy asyncio   : {run_process(0.005, s, True, p)}")


if __name__ == "__main__":
    main()
