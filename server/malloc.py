"""glibc allocator settings for the long-running server process.

glibc gives each thread that allocates its own malloc arena (up to 8 per core), and freed
memory in an arena is rarely returned while anything above it is still in use. A server
whose request threads, WebSocket writers and recorder all allocate and free buffers of a
few KB sees its resident size creep up for many minutes that way, although nothing leaks
(docs/reliability.md, "Load soak"). Two arenas are plenty for this process (one event
loop, a few worker threads) and keep the heap compact; the cost, some lock contention in
malloc, is invisible at a few hundred requests per second. The same as setting
``MALLOC_ARENA_MAX=2`` in the environment, but it holds however the server is started.
"""

from __future__ import annotations

import ctypes
import ctypes.util

M_ARENA_MAX = -8  # glibc's mallopt parameter number


def limit_arenas(n: int = 2) -> bool:
    """``mallopt(M_ARENA_MAX, n)``; False where the C library is not glibc (nothing done).

    Call it before the server starts its threads: arenas already created stay.
    """
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    return bool(mallopt(M_ARENA_MAX, n))
