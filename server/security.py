"""Closed by default: security headers, CORS only when configured, and the start-up rule
that a server reachable from the network must have an admin.

Headers on every response: ``X-Content-Type-Options: nosniff`` and
``Referrer-Policy: same-origin``. On HTML responses also a Content-Security-Policy (scripts,
styles and connections from this origin only; WebSockets to this origin are covered by
``'self'`` in CSP Level 3 browsers) with ``frame-ancestors 'self'``, and
``X-Frame-Options: SAMEORIGIN`` for older browsers. A response that sets its own CSP keeps
it: the proxied 3D view (viser decodes and injects inline scripts and styles) and the
OpenAPI pages (Swagger UI from a CDN) do.
"""

from __future__ import annotations

import ipaddress

from fastapi import FastAPI
from starlette.datastructures import MutableHeaders
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from server.settings import Settings

CSP = ("default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
       "font-src 'self'; connect-src 'self'; frame-src 'self'; object-src 'none'; "
       "base-uri 'self'; form-action 'self'; frame-ancestors 'self'")


class SecurityHeadersMiddleware:
    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def send_wrapper(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = MutableHeaders(scope=message)
                headers.setdefault("X-Content-Type-Options", "nosniff")
                headers.setdefault("Referrer-Policy", "same-origin")
                if headers.get("content-type", "").startswith("text/html"):
                    headers.setdefault("Content-Security-Policy", CSP)
                    headers.setdefault("X-Frame-Options", "SAMEORIGIN")
            await send(message)

        await self.app(scope, receive, send_wrapper)


def install_cors(app: FastAPI, settings: Settings) -> None:
    """CORS only for the configured origins, for bearer-token clients (no cookies: the
    session cookie is SameSite=Strict and never crosses sites anyway)."""
    if not settings.cors_origins:
        return
    from fastapi.middleware.cors import CORSMiddleware

    app.add_middleware(CORSMiddleware, allow_origins=settings.cors_origins,
                       allow_credentials=False,
                       allow_methods=["GET", "POST", "PUT", "PATCH", "DELETE"],
                       allow_headers=["Authorization", "Content-Type"], max_age=600)


def is_loopback_host(host: str) -> bool:
    """True for a bind address that only this machine can reach."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False  # a host name: assume it may be reachable


class StartupRefused(Exception):
    """``str(err)`` is the one-line reason."""


def check_startup(settings: Settings, admin_exists: bool) -> None:
    if not is_loopback_host(settings.host) and not admin_exists:
        raise StartupRefused(
            f"refusing to listen on {settings.host}: no admin user exists, so nobody could "
            "log in or manage access; create one first with "
            "`polishcell users add <name> --role admin` (or bind 127.0.0.1)")
