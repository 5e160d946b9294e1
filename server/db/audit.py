"""The audit trail's repository: append and query. There is no update or delete here, and
the database refuses both (triggers from migration 0002)."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from server.db.models import AuditEntry
from server.db.types import as_utc, utcnow


def append(session: Session, *, cell_id: str, actor: str | None, actor_role: str | None,
           auth: str, client_addr: str | None, method: str, path: str, action: str,
           outcome: str, status_code: int | None = None,
           detail: dict[str, Any] | None = None, time: datetime | None = None) -> AuditEntry:
    row = AuditEntry(time=as_utc(time) if time else utcnow(), cell_id=cell_id,
                     actor=actor[:100] if actor else actor, actor_role=actor_role, auth=auth,
                     client_addr=client_addr[:64] if client_addr else client_addr,
                     method=method[:10], path=path[:500], action=action[:64],
                     outcome=outcome, status_code=status_code, detail=detail)
    session.add(row)
    session.flush()
    return row


def list_entries(session: Session, *, actor: str | None = None, action: str | None = None,
                 outcome: str | None = None, since: datetime | None = None,
                 until: datetime | None = None, limit: int = 100,
                 offset: int = 0) -> tuple[list[AuditEntry], int]:
    """Entries newest first and the total matching. ``action`` ending in ``*`` is a prefix
    (``run.*``)."""
    stmt = select(AuditEntry)
    if actor is not None:
        stmt = stmt.where(AuditEntry.actor == actor)
    if action is not None:
        if action.endswith("*"):
            prefix = action[:-1].replace("\\", "\\\\").replace("%", "\\%").replace("_", "\\_")
            stmt = stmt.where(AuditEntry.action.like(prefix + "%", escape="\\"))
        else:
            stmt = stmt.where(AuditEntry.action == action)
    if outcome is not None:
        stmt = stmt.where(AuditEntry.outcome == outcome)
    if since is not None:
        stmt = stmt.where(AuditEntry.time >= as_utc(since))
    if until is not None:
        stmt = stmt.where(AuditEntry.time <= as_utc(until))
    total = int(session.scalar(select(func.count()).select_from(stmt.subquery())) or 0)
    items = list(session.scalars(
        stmt.order_by(AuditEntry.time.desc(), AuditEntry.id.desc()).limit(limit).offset(offset)))
    return items, total
