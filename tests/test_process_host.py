"""The loop's child process never outlives the server: after a SIGKILL of the server it
retracts and exits, so a restarted server is the only one driving the cell."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
from server_proc import ServerProcess


def _children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def test_loop_child_exits_when_the_server_is_killed(tmp_path: Path):
    srv = ServerProcess(tmp_path / "data", POLISHCELL_LOOP_HOSTING="process").start()
    assert srv.proc is not None
    kids = _children(srv.proc.pid)
    assert kids, "the process host should have started a child"
    srv.kill()
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and any(_alive(k) for k in kids):
        time.sleep(0.1)
    assert not any(_alive(k) for k in kids), "loop child outlived the killed server"


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "systemd-stop"])
def test_server_and_loop_child_stop_in_order_when_both_get_the_signal(tmp_path: Path, sig):
    # Ctrl-C at the terminal and `systemctl stop` signal every process of the server at
    # once. The server must still shut down in order (valves to retract, consumers, then
    # the loop process) and exit; it used to hang for ever in the stop request to a child
    # that had died holding that request's lock.
    srv = ServerProcess(tmp_path / "data", POLISHCELL_LOOP_HOSTING="process").start()
    assert srv.proc is not None
    kids = _children(srv.proc.pid)
    assert kids
    for pid in (srv.proc.pid, *kids):
        os.kill(pid, sig)
    try:
        srv.proc.wait(15)
    except subprocess.TimeoutExpired:
        srv.kill()
        pytest.fail(f"server did not exit within 15 s of {sig.name}: {srv.log.read_text()[-800:]}")
    assert "Application shutdown complete" in srv.log.read_text()
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and any(_alive(k) for k in kids):
        time.sleep(0.1)
    assert not any(_alive(k) for k in kids), "loop child outlived the server"
