"""Failed-login rate limit: at most N failures per window per user name and per client
address; beyond that every attempt (even with the right password) gets 429 + Retry-After
until the oldest failure leaves the window.

In memory, per server process: a restart forgets it, which is acceptable for a limit whose
window is a minute. Both keys matter: per address stops one machine guessing many names,
per user name stops many machines guessing one password. The price of the per-user key is
that anyone can lock a name out for one window; the window is short for that reason.
"""

from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict, deque

MAX_KEYS = 10_000  # bound the memory an attacker can make us use with random names


class LoginRateLimiter:
    def __init__(self, max_failures: int = 5, window_s: float = 60.0) -> None:
        self.max_failures = max_failures
        self.window_s = window_s
        self._failures: OrderedDict[str, deque[float]] = OrderedDict()
        self._lock = threading.Lock()

    def _recent(self, key: str, now: float) -> deque[float] | None:
        q = self._failures.get(key)
        if q is None:
            return None
        while q and q[0] <= now - self.window_s:
            q.popleft()
        if not q:
            del self._failures[key]
            return None
        return q

    def retry_after(self, *keys: str, now: float | None = None) -> int:
        """Seconds until an attempt is allowed for all ``keys``; 0 when allowed now."""
        now = time.monotonic() if now is None else now
        wait = 0.0
        with self._lock:
            for key in keys:
                q = self._recent(key, now)
                if q is not None and len(q) >= self.max_failures:
                    wait = max(wait, q[-self.max_failures] + self.window_s - now)
        return math.ceil(wait) if wait > 0 else 0

    def failed(self, *keys: str, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        with self._lock:
            for key in keys:
                q = self._recent(key, now)
                if q is None:
                    q = self._failures[key] = deque(maxlen=self.max_failures)
                q.append(now)
                self._failures.move_to_end(key)
            while len(self._failures) > MAX_KEYS:
                self._failures.popitem(last=False)

    def succeeded(self, user_key: str) -> None:
        """A good password clears that user's failures (not the address's)."""
        with self._lock:
            self._failures.pop(user_key, None)
