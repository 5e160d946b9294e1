"""``polishcell users ...`` and ``polishcell tokens ...``: manage who may do what.

The first admin is created here (there is no default password anywhere):

    polishcell users add admin --role admin            # asks for the password twice
    printf '%s\\n' "$PW" | polishcell users add admin --role admin --password-stdin

Passwords are read with getpass from the terminal or, with ``--password-stdin``, as the
first line of standard input; never from the command line, where ``ps`` and the shell
history would show them. ``tokens create`` prints the new token alone on stdout (so scripts
can capture it) and the rest on stderr; it is shown this once and only its hash is kept.
Every change is written to the audit trail as done by ``cli:<OS user>``.
"""

from __future__ import annotations

import argparse
import getpass
import json
import os
import sys
from collections.abc import Callable
from datetime import UTC, datetime, timedelta
from typing import Any

from server.auth.roles import ROLE_NAMES


class CliError(Exception):
    """A one-line reason; the command exits 1."""


def _os_user() -> str:
    try:
        return getpass.getuser()
    except Exception:
        return str(os.getuid())


def _read_password(args: argparse.Namespace, confirm: bool = True) -> str:
    if args.password_stdin:
        line = sys.stdin.readline()
        password = line.rstrip("\r\n")
        if not password:
            raise CliError("no password on standard input")
        return password
    if not sys.stdin.isatty():
        raise CliError("no terminal to ask for the password on; pipe it in with "
                       "--password-stdin")
    password = getpass.getpass("password: ")
    if confirm and getpass.getpass("password again: ") != password:
        raise CliError("the two passwords differ")
    return password


def _database(args: argparse.Namespace, settings_loader: Callable[..., Any]) -> Any:
    from server.db.session import Database

    settings = settings_loader(args)
    db = Database(settings.database_url)
    db.upgrade()  # works on a fresh install, before the server ever started
    return db, settings


def _audit(db: Any, settings: Any, command: str, action: str, outcome: str,
           detail: dict[str, Any]) -> None:
    from server.audit import AuditTrail

    AuditTrail(db, settings.cell_id).write(
        actor=f"cli:{_os_user()}", actor_role=None, auth="cli", client_addr="local",
        method="CLI", path=f"polishcell {command}", action=action, outcome=outcome,
        detail=detail)


def _when(dt: datetime | None) -> str:
    return dt.astimezone(UTC).strftime("%Y-%m-%d %H:%M:%SZ") if dt else "-"


Output = list[tuple[str, Any]]  # (line, stream), printed once the transaction committed


def _users_add(s: Any, args: argparse.Namespace, detail: dict[str, Any]) -> Output:
    from server.db import users as repo

    detail["new"] = {"username": args.name, "role": args.role}
    repo.create_user(s, args.name, args.role, _read_password(args))
    return [(f"user {args.name!r} created with role {args.role}", sys.stdout)]


def _users_passwd(s: Any, args: argparse.Namespace, detail: dict[str, Any]) -> Output:
    from server.db import users as repo

    detail["username"] = args.name
    repo.get_user(s, args.name)  # fail before asking for a password
    repo.set_password(s, args.name, _read_password(args))
    return [(f"password of {args.name!r} changed; their sessions ended", sys.stdout)]


def _users_disable(s: Any, args: argparse.Namespace, detail: dict[str, Any]) -> Output:
    from server.db import users as repo

    disable = args.action == "disable"
    detail.update(username=args.name, new={"disabled": disable})
    detail["old"] = {"disabled": repo.get_user(s, args.name).disabled_at is not None}
    repo.set_disabled(s, args.name, disable)
    return [(f"user {args.name!r} {args.action}d", sys.stdout)]


def _users_role(s: Any, args: argparse.Namespace, detail: dict[str, Any]) -> Output:
    from server.db import users as repo

    detail.update(username=args.name, new={"role": args.role})
    detail["old"] = {"role": repo.get_user(s, args.name).role}
    repo.set_role(s, args.name, args.role)
    return [(f"user {args.name!r} now has role {args.role}", sys.stdout)]


def _users_list(s: Any, args: argparse.Namespace, detail: dict[str, Any]) -> Output:
    from server.db import users as repo

    return [(line, sys.stdout) for line in _users_table(repo.list_users(s), args.json)]


def _tokens_create(s: Any, args: argparse.Namespace, detail: dict[str, Any]) -> Output:
    from server.db import users as repo

    expires = _expiry(args)
    detail["new"] = {"token_name": args.name, "token_role": args.role,
                     "expires_at": expires.isoformat() if expires else None}
    new = repo.create_token(s, args.name, args.role, f"cli:{_os_user()}", expires)
    detail["token_id"] = new.row.id
    until = _when(expires) if expires else "never"
    return [(f"token {new.row.id} {args.name!r} (role {args.role}, expires {until}): "
             "shown once, store it now", sys.stderr), (new.secret, sys.stdout)]


def _tokens_revoke(s: Any, args: argparse.Namespace, detail: dict[str, Any]) -> Output:
    from server.db import users as repo

    detail["token_ref"] = args.ref
    row = repo.revoke_token(s, args.ref)
    detail.update(token_id=row.id, token_name=row.name)
    return [(f"token {row.id} {row.name!r} revoked", sys.stdout)]


def _tokens_list(s: Any, args: argparse.Namespace, detail: dict[str, Any]) -> Output:
    from server.db import users as repo

    return [(line, sys.stdout) for line in _tokens_table(repo.list_tokens(s), args.json)]


# command -> (audit action or None for reads, implementation)
COMMANDS: dict[str, tuple[str | None, Callable[..., Output]]] = {
    "users add": ("user.create", _users_add),
    "users passwd": ("user.password", _users_passwd),
    "users disable": ("user.update", _users_disable),
    "users enable": ("user.update", _users_disable),
    "users role": ("user.update", _users_role),
    "users list": (None, _users_list),
    "tokens create": ("token.create", _tokens_create),
    "tokens revoke": ("token.revoke", _tokens_revoke),
    "tokens list": (None, _tokens_list),
}


def _run(args: argparse.Namespace, settings_loader: Callable[..., Any]) -> int:
    from server.db.errors import RepositoryError

    command = f"{args.group} {args.action}"
    action, impl = COMMANDS[command]
    db, settings = _database(args, settings_loader)
    detail: dict[str, Any] = {}
    try:
        try:
            with db.transaction() as s:
                output = impl(s, args, detail)
        except (RepositoryError, ValueError, CliError) as exc:
            if action is not None:
                _audit(db, settings, command, action, "rejected", {**detail, "error": str(exc)})
            raise CliError(str(exc)) from None
        if action is not None:
            _audit(db, settings, command, action, "ok", detail)
    finally:
        db.dispose()
    for line, stream in output:
        print(line, file=stream)
    return 0


def _expiry(args: argparse.Namespace) -> datetime | None:
    if args.expires_days is not None:
        if args.expires_days <= 0:
            raise CliError("--expires-days must be > 0")
        return datetime.now(UTC) + timedelta(days=args.expires_days)
    if args.expires_at is not None:
        try:
            dt = datetime.fromisoformat(args.expires_at)
        except ValueError:
            raise CliError(f"--expires-at: not an ISO date/time: {args.expires_at!r}") from None
        return dt if dt.tzinfo else dt.replace(tzinfo=UTC)
    return None


def _users_table(rows: list[Any], as_json: bool) -> list[str]:
    items = [{"username": u.username, "role": u.role, "disabled": u.disabled_at is not None,
              "created_at": _when(u.created_at), "last_login_at": _when(u.last_login_at)}
             for u in rows]
    if as_json:
        return [json.dumps(items)]
    lines = [f"{'user':20} {'role':9} {'state':9} {'created':21} last login"]
    for i in items:
        state = "disabled" if i["disabled"] else "enabled"
        lines.append(f"{i['username']:20} {i['role']:9} {state:9} {i['created_at']:21} "
                     f"{i['last_login_at']}")
    return lines


def _tokens_table(rows: list[Any], as_json: bool) -> list[str]:
    from server.db.users import token_active

    items = [{"id": t.id, "name": t.name, "role": t.role, "hint": t.hint + "...",
              "active": token_active(t), "created_by": t.created_by,
              "expires_at": _when(t.expires_at), "revoked_at": _when(t.revoked_at),
              "last_used_at": _when(t.last_used_at)} for t in rows]
    if as_json:
        return [json.dumps(items)]
    lines = [f"{'id':>4} {'name':16} {'role':9} {'hint':10} {'state':8} {'expires':21} "
             "last used"]
    for i in items:
        state = "active" if i["active"] else ("revoked" if i["revoked_at"] != "-"
                                              else "expired")
        lines.append(f"{i['id']:>4} {i['name']:16} {i['role']:9} {i['hint']:10} {state:8} "
                     f"{i['expires_at']:21} {i['last_used_at']}")
    return lines


def add_commands(sub: Any, parser_class: type[argparse.ArgumentParser],
                 settings_loader: Callable[..., Any]) -> None:
    """Register ``users`` and ``tokens`` on the top-level sub-parsers."""

    def handler(args: argparse.Namespace) -> int:
        try:
            return _run(args, settings_loader)
        except CliError as exc:
            print(f"polishcell {args.group} {args.action}: {exc}", file=sys.stderr)
            return 1

    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument("--config", default=None, help="TOML settings file")

    u = sub.add_parser("users", help="manage users (create the first admin here)")
    us = u.add_subparsers(dest="action", required=True, parser_class=parser_class)
    for name, help_ in (("add", "create a user"), ("passwd", "set a user's password")):
        p = us.add_parser(name, help=help_)
        p.add_argument("name")
        if name == "add":
            p.add_argument("--role", required=True, choices=ROLE_NAMES)
        p.add_argument("--password-stdin", action="store_true",
                       help="read the password from the first line of standard input")
        common(p)
    for name, help_ in (("disable", "disable a user (ends their sessions)"),
                        ("enable", "enable a disabled user")):
        p = us.add_parser(name, help=help_)
        p.add_argument("name")
        common(p)
    p = us.add_parser("role", help="change a user's role")
    p.add_argument("name")
    p.add_argument("role", choices=ROLE_NAMES)
    common(p)
    p = us.add_parser("list", help="list users")
    p.add_argument("--json", action="store_true")
    common(p)
    u.set_defaults(func=handler, group="users")

    t = sub.add_parser("tokens", help="manage API tokens for the MES and scripts")
    ts = t.add_subparsers(dest="action", required=True, parser_class=parser_class)
    p = ts.add_parser("create", help="create a token (printed once, on stdout)")
    p.add_argument("name")
    p.add_argument("--role", required=True, choices=ROLE_NAMES)
    when = p.add_mutually_exclusive_group()
    when.add_argument("--expires-days", type=float, default=None)
    when.add_argument("--expires-at", default=None, help="ISO date/time (UTC if no zone)")
    common(p)
    p = ts.add_parser("revoke", help="revoke a token by id or name")
    p.add_argument("ref", metavar="ID|NAME")
    common(p)
    p = ts.add_parser("list", help="list tokens (never their secrets)")
    p.add_argument("--json", action="store_true")
    common(p)
    t.set_defaults(func=handler, group="tokens")
