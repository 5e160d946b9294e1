"""The dashboard's entry page, only for a logged-in browser: others are sent to the login
page (``/login.html``, public like the rest of the static files, which hold no data)."""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse, RedirectResponse, Response

from server.auth.deps import PrincipalDep

WEB_DIR = Path(__file__).resolve().parents[2] / "web"

router = APIRouter(include_in_schema=False)


@router.get("/")
@router.get("/index.html")
def index(principal: PrincipalDep) -> Response:
    if principal is None:
        return RedirectResponse("/login.html", status_code=303)
    return FileResponse(WEB_DIR / "index.html", headers={"Cache-Control": "no-store"})
