"""Keep secrets out of the server log.

uvicorn logs every request line, query string included; a WebSocket client that passes its
token as ``?token=pc_...`` would otherwise leave it in the log. The filter rewrites such
records on the uvicorn loggers (and ours) before any handler formats them.
"""

from __future__ import annotations

import logging
import re

_PATTERNS = (
    (re.compile(r"(?i)([?&](?:token|access_token|password)=)[^&\s\"']+"), r"\1[redacted]"),
    (re.compile(r"pc_[A-Za-z0-9_-]{20,}"), "pc_[redacted]"),
    (re.compile(r"(?i)(bearer\s+)[A-Za-z0-9._~+/=-]+"), r"\1[redacted]"),
)
LOGGERS = ("uvicorn", "uvicorn.error", "uvicorn.access", "polishcell")


def redact(text: str) -> str:
    for pattern, repl in _PATTERNS:
        text = pattern.sub(repl, text)
    return text


class RedactSecrets(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        # Redact the arguments one by one and keep their shape: uvicorn's access formatter
        # unpacks ``record.args`` as a tuple.
        if isinstance(record.args, tuple):
            record.args = tuple(redact(a) if isinstance(a, str) else a for a in record.args)
        elif isinstance(record.args, dict):
            record.args = {k: redact(v) if isinstance(v, str) else v
                           for k, v in record.args.items()}
        if isinstance(record.msg, str):
            record.msg = redact(record.msg)
        return True


_FILTER = RedactSecrets()


def install() -> None:
    """Idempotent: add the filter to the loggers that see request lines."""
    for name in LOGGERS:
        logger = logging.getLogger(name)
        if _FILTER not in logger.filters:
            logger.addFilter(_FILTER)
