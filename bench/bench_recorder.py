"""Benchmark: recorder ingest rate into SQLite (WAL) and downsampling of a long run.

    .venv/bin/python bench/bench_recorder.py [--rows 200000] [--plot-rows 120000]

1. Ingest: ``--rows`` synthetic samples are put in a real ``SampleRing`` and the recorder
   drains them (read ring, filter, convert, ``INSERT ... ON CONFLICT DO NOTHING`` in
   transactions of ``batch_rows``) into a fresh SQLite file; reported as samples/s. Then
   the same with the recorder thread running while a producer appends at full speed.
2. Downsampling: a run of ``--plot-rows`` samples written the way the recorder writes them
   live (17-row batches = 0.5 s at 30 ms), then min-max downsampled to 2 000 points: from
   the packed chunks (the normal path), from the rows (the fallback), and through the HTTP
   endpoint (including JSON). Median of several repetitions.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from control.sample import SampleRing, empty_samples
from server.db import recipes, runs
from server.db.samples import fetch_row_columns, insert_samples
from server.db.session import Database
from server.downsample import SERIES, TIME_COLUMN, downsample_arrays, downsample_run
from server.recorder import Recorder


def synthetic(n: int, run_id: int, seq0: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seq0)
    rows = empty_samples(n)
    for name in rows.dtype.names or ():
        if rows.dtype[name].kind == "f":
            rows[name] = rng.standard_normal(n)
    rows["seq"] = np.arange(seq0, seq0 + n)
    rows["wall_time_s"] = time.time() + np.arange(n) * 0.03
    rows["force_n"] = 2.5 + 0.2 * rng.standard_normal(n)
    rows["target_n"] = 2.5
    rows["error_n"] = rows["target_n"] - rows["force_n"]
    rows["run_id"] = run_id
    rows["state"] = 3
    rows["in_contact"] = 1
    return rows


def fresh_db(folder: Path, name: str) -> tuple[Database, int]:
    db = Database(f"sqlite:///{folder / name}")
    db.upgrade()
    with db.transaction() as s:
        recipe = recipes.seed_default_recipes(s)
        assert recipe is not None
        run_id = runs.create_run(s, cell_id="bench", recipe_id=recipe.id,
                                 part_serial="BENCH").id
    return db, run_id


def median_time(fn: Callable[[], object], repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def bench_ingest(folder: Path, n: int) -> None:
    db, run_id = fresh_db(folder, "ingest.db")
    ring = SampleRing(1 << max(12, (n + 1).bit_length()))
    reader = ring.reader()
    rows = synthetic(n, run_id)
    for row in rows:
        ring.append(row)
    recorder = Recorder(db, reader, flush_interval_s=0.5)
    t = time.perf_counter()
    written = recorder.flush()
    dt = time.perf_counter() - t
    st = recorder.stats()
    print(f"ingest, backlog drain : {written} samples in {dt:.2f} s = {written / dt:,.0f} "
          f"samples/s ({st.batches} transactions of <= {recorder.batch_rows} rows; "
          f"db file {Path(str(db.sqlite_path)).stat().st_size / 1e6:.1f} MB + WAL)")
    db.dispose()

    db, run_id = fresh_db(folder, "live.db")
    ring = SampleRing(1 << 16)
    recorder = Recorder(db, ring.reader(), flush_interval_s=0.5)
    rows = synthetic(n, run_id)
    recorder.start()
    t = time.perf_counter()

    def produce() -> None:
        for i in range(0, n, 1000):  # bursts, never more than the ring holds
            for row in rows[i:i + 1000]:
                ring.append(row)
            while ring.head - recorder.stats().rows_read > 30_000:
                time.sleep(0.001)

    producer = threading.Thread(target=produce)
    producer.start()
    producer.join()
    st = recorder.stop()
    dt = time.perf_counter() - t
    print(f"ingest, live thread   : {st.rows_written} samples in {dt:.2f} s = "
          f"{st.rows_written / dt:,.0f} samples/s (producer at full speed, flush 0.5 s, "
          f"{st.batches} transactions, dropped by ring {st.dropped_by_ring})")
    db.dispose()


def bench_downsample(folder: Path, n: int, max_points: int = 2000, repeat: int = 7) -> None:
    db, run_id = fresh_db(folder, "plot.db")
    rows = synthetic(n, run_id)
    rows["force_n"][n // 3] = 9.0  # a spike the plot must show
    t = time.perf_counter()
    for i in range(0, n, 17):
        with db.engine.begin() as conn:
            insert_samples(conn, rows[i:i + 17])
    print(f"setup: {n} samples in {-(-n // 17)} live-size transactions "
          f"({time.perf_counter() - t:.1f} s)")

    with db.engine.connect() as conn:
        result = downsample_run(conn, run_id, max_points=max_points)
        assert result.columns["force_n"].max() == 9.0 and result.points <= max_points
        fast = median_time(lambda: downsample_run(conn, run_id, max_points=max_points), repeat)
        cols = (TIME_COLUMN, *SERIES)
        slow = median_time(lambda: downsample_arrays(
            fetch_row_columns(conn, run_id, cols), max_points), repeat)
        arrays = fetch_row_columns(conn, run_id, cols)
        numpy_only = median_time(lambda: downsample_arrays(arrays, max_points), repeat)
    print(f"downsample {n} -> {result.points} points (max {max_points}):")
    print(f"  packed chunks + numpy (normal path) : {fast * 1000:7.1f} ms")
    print(f"  row SELECT + numpy (fallback)       : {slow * 1000:7.1f} ms")
    print(f"  numpy min-max alone                 : {numpy_only * 1000:7.1f} ms")

    try:
        from fastapi import FastAPI
        from fastapi.testclient import TestClient

        from server.auth.deps import Viewer
        from server.routers import runs as runs_router
    except ImportError:
        return
    app = FastAPI()
    app.include_router(runs_router.router, prefix="/api/v1")
    app.state.db = db
    # The route alone, as a logged-in viewer would reach it: the login is not what is timed.
    app.dependency_overrides[Viewer.dependency] = lambda: None
    url = f"/api/v1/runs/{run_id}/samples?max_points={max_points}"
    with TestClient(app) as client:
        assert client.get(url).status_code == 200
        http = median_time(lambda: client.get(url), repeat)
    print(f"  GET /runs/{{id}}/samples (HTTP+JSON) : {http * 1000:7.1f} ms")
    db.dispose()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=200_000, help="samples to ingest")
    parser.add_argument("--plot-rows", type=int, default=120_000, help="samples to downsample")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="polishcell-bench-") as tmp:
        folder = Path(tmp)
        bench_ingest(folder, args.rows)
        bench_downsample(folder, args.plot_rows)


if __name__ == "__main__":
    main()
