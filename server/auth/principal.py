"""Who is calling: a ``Principal`` from a session cookie, a bearer token or the local panel.

``Authenticator`` does the database work (sync; call it from a worker thread): it checks a
bearer token (active, not expired, not revoked), a session (user enabled, within its idle
timeout and absolute lifetime), and logs users in and out. Every request re-reads the rows,
so a revoked token, a disabled user or a changed role takes effect on the next request.

Last-use times are written at most every ``touch_interval`` so that polling clients do not
turn every read into a database write; the idle timeout is therefore exact to within that
interval (a tenth of the timeout, at most a minute).
"""

from __future__ import annotations

import ipaddress
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Literal

from sqlalchemy import select
from starlette.requests import HTTPConnection

from server.auth import hashing
from server.auth.roles import Role
from server.db import auth_sessions
from server.db import users as user_repo
from server.db.models import ApiToken, User
from server.db.session import Database
from server.db.types import as_utc, utcnow
from server.settings import Settings

SESSION_COOKIE = "polishcell_session"
CSRF_HEADER = "X-CSRF-Token"
# A request with this header (value 1) does not count as activity for the idle timeout:
# the HMI's background polls must not keep an unattended session alive for ever.
BACKGROUND_HEADER = "X-Polishcell-Background"

# "unverified": an E-STOP whose credentials the database could not check (auth.deps)
Kind = Literal["session", "token", "kiosk", "unverified"]


@dataclass(frozen=True)
class Principal:
    name: str  # user name, "token:<name>" or "kiosk"
    role: Role
    kind: Kind
    user_id: int | None = None
    session_id: int | None = None
    token_id: int | None = None
    csrf: str | None = None  # sessions only: what unsafe requests echo in X-CSRF-Token
    expires_at: datetime | None = None  # absolute end of the session / token expiry
    idle_expires_at: datetime | None = None  # sessions: end if nothing happens until then

    @property
    def auth(self) -> str:
        return self.kind


@dataclass(frozen=True)
class LoginResult:
    principal: Principal | None
    secret: str | None = None  # the cookie value on success
    reason: str = ""  # for the audit trail only: "unknown user", "disabled", ...
    user_known: bool = False


def client_addr(conn: HTTPConnection) -> str | None:
    """The client's address as uvicorn resolved it (X-Forwarded-For from trusted proxies)."""
    return conn.client.host if conn.client else None


def is_loopback(addr: str | None) -> bool:
    if not addr:
        return False
    if addr == "localhost":
        return True
    try:
        return ipaddress.ip_address(addr.strip("[]")).is_loopback
    except ValueError:
        return False


class Authenticator:
    def __init__(self, db: Database, settings: Settings) -> None:
        self.db = db
        self.idle = timedelta(minutes=settings.session_idle_min)
        self.lifetime = timedelta(hours=settings.session_max_hours)
        self.touch_interval = min(timedelta(minutes=1), self.idle / 10)

    # -- bearer tokens ----------------------------------------------------------------------

    def from_token(self, secret: str) -> Principal | None:
        if not secret.startswith(hashing.TOKEN_PREFIX):
            return None
        now = utcnow()
        with self.db.transaction() as s:
            row = s.scalars(select(ApiToken).where(
                ApiToken.token_hash == hashing.secret_hash(secret))).first()
            if row is None or not user_repo.token_active(row, now):
                return None
            if row.last_used_at is None or now - as_utc(row.last_used_at) > timedelta(minutes=1):
                row.last_used_at = now
            return Principal(name=f"token:{row.name}", role=Role.parse(row.role), kind="token",
                             token_id=row.id, expires_at=row.expires_at)

    # -- sessions ---------------------------------------------------------------------------

    def from_session(self, secret: str, *, touch: bool = True) -> Principal | None:
        now = utcnow()
        with self.db.transaction() as s:
            row = auth_sessions.find(s, secret)
            if row is None:
                return None
            user: User = row.user
            last_seen = as_utc(row.last_seen_at)
            if (as_utc(row.expires_at) <= now or now - last_seen > self.idle
                    or user.disabled_at is not None):
                s.delete(row)
                return None
            if touch and now - last_seen > self.touch_interval:
                row.last_seen_at = last_seen = now
            return Principal(name=user.username, role=Role.parse(user.role), kind="session",
                             user_id=user.id, session_id=row.id,
                             csrf=hashing.csrf_for(secret), expires_at=as_utc(row.expires_at),
                             idle_expires_at=min(last_seen + self.idle,
                                                 as_utc(row.expires_at)))

    def login(self, username: str, password: str, addr: str | None) -> LoginResult:
        """Check the password (always running argon2, so timing does not reveal which user
        names exist) and open a session."""
        with self.db.transaction() as s:
            user = user_repo.find_user(s, username)
            ok = hashing.verify_password(user.password_hash if user else None, password)
            if user is None:
                return LoginResult(None, reason="unknown user")
            if not ok:
                return LoginResult(None, reason="wrong password", user_known=True)
            if user.disabled_at is not None:
                return LoginResult(None, reason="user disabled", user_known=True)
            if hashing.needs_rehash(user.password_hash):
                user.password_hash = hashing.hash_password(password)
            user.last_login_at = utcnow()
            auth_sessions.purge_expired(s, self.idle)
            row, secret = auth_sessions.create(s, user, lifetime=self.lifetime,
                                               client_addr=addr)
            principal = Principal(name=user.username, role=Role.parse(user.role),
                                  kind="session", user_id=user.id, session_id=row.id,
                                  csrf=hashing.csrf_for(secret),
                                  expires_at=as_utc(row.expires_at),
                                  idle_expires_at=as_utc(row.last_seen_at) + self.idle)
            return LoginResult(principal, secret, user_known=True)

    def password_ok(self, username: str, password: str) -> bool:
        with self.db.session() as s:
            user = user_repo.find_user(s, username)
            return hashing.verify_password(user.password_hash if user else None, password)

    def logout(self, secret: str) -> str | None:
        """End the session; returns its user name (None when there was no such session)."""
        with self.db.transaction() as s:
            row = auth_sessions.end(s, secret)
            return row.user.username if row is not None else None

    def any_users(self) -> bool:
        with self.db.session() as s:
            return user_repo.count_users(s) > 0

    def admin_exists(self) -> bool:
        with self.db.session() as s:
            return user_repo.count_active_admins(s) > 0
