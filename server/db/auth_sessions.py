"""Server-side login sessions (the HMI's cookie): create, look up, touch, end, purge.

The cookie carries a random secret; the row stores its SHA-256 (``token_hash``), so reading
the database does not let anyone take over a session. Functions flush, never commit.
"""

from __future__ import annotations

from datetime import datetime, timedelta

from sqlalchemy import delete, or_, select
from sqlalchemy.orm import Session

from server.auth import hashing
from server.db.models import AuthSession, User
from server.db.types import utcnow


def create(session: Session, user: User, *, lifetime: timedelta,
           client_addr: str | None) -> tuple[AuthSession, str]:
    """A new session for ``user``; returns the row and the secret for the cookie."""
    secret = hashing.new_session_id()
    now = utcnow()
    row = AuthSession(token_hash=hashing.secret_hash(secret), user_id=user.id, created_at=now,
                      last_seen_at=now, expires_at=now + lifetime,
                      client_addr=client_addr[:64] if client_addr else None)
    session.add(row)
    session.flush()
    return row, secret


def find(session: Session, secret: str) -> AuthSession | None:
    return session.scalars(select(AuthSession).where(
        AuthSession.token_hash == hashing.secret_hash(secret))).first()


def end(session: Session, secret: str) -> AuthSession | None:
    row = find(session, secret)
    if row is not None:
        session.delete(row)
        session.flush()
    return row


def purge_expired(session: Session, idle: timedelta, now: datetime | None = None) -> int:
    """Delete sessions past their absolute end or idle for longer than ``idle``."""
    now = now or utcnow()
    result = session.execute(delete(AuthSession).where(or_(
        AuthSession.expires_at <= now, AuthSession.last_seen_at <= now - idle)))
    return int(result.rowcount or 0)  # type: ignore[attr-defined]
