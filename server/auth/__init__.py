"""Who may do what: users, roles, sessions, API tokens, and the FastAPI dependencies that
guard every route (docs/security.md).

Modules: ``roles`` (the role ladder), ``hashing`` (passwords with argon2, token secrets with
SHA-256), ``principal`` (who is calling, from a cookie, a bearer token or the local panel),
``deps`` (``require_role`` and friends), ``ratelimit`` (failed logins), ``websocket``
(WebSocket authentication and the Origin check).

This package imports nothing at package level, so ``server.db.models`` can use ``roles``.
"""
