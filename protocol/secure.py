"""User-password authentication and role-based access control for a twin's Zenoh network.

The twin's router (``twind serve --secure users.txt``) admits only sessions that log in
with a user of its users file (Zenoh ``usrpwd``: a challenge-response, the password
itself is not sent) and filters what each may send by the user's role, the part of
its name before the first ``-``:

* ``follower``: ``robot/measured``, ``lab/robot/cmd``
* ``grabber``: ``camera/<name>/rgb``, ``camera/<name>/info``
* ``lab``: what a grabber sends, ``lab/truth``, ``lab/robot/state``
* ``operator``: ``cmd/trajectory`` and the ``ctl/*`` queries

Every role may subscribe to ``rs/**``, publish ``events``, hold ``alive/*`` tokens and
query ``scene`` and ``info``. Anything else is denied (default deny), so ``robot/q``,
``state``, ``sync`` and ``render/*`` come only from the twin itself. A client passes
``--secure FILE`` with its one ``user:password`` line. Files must not be readable by
group or others. ``python -m realissim.protocol.secure init DIR`` writes a users file
and one credentials file per role with random passwords.

Authentication is not encryption: across untrusted networks add TLS to the same
setup (``transport/link/tls`` in a ``--zenoh-config`` file, ``tls/`` endpoints).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import secrets
import stat
import sys
from pathlib import Path

import zenoh

ROLES = ("follower", "grabber", "lab", "operator")
_USER = re.compile(r"^[A-Za-z0-9_]+(-[A-Za-z0-9_-]+)?$")
_ALL_MESSAGES = ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                 "liveliness_token", "liveliness_query", "declare_liveliness_subscriber"]

# (rule id, messages, key expressions) a role may send to the router
_COMMON = [
    ("subscribe", ["declare_subscriber"], ["rs/**"]),
    ("presence", ["liveliness_token", "liveliness_query", "declare_liveliness_subscriber"],
     ["rs/*/alive/**"]),
    ("ask", ["query"], ["rs/*/scene", "rs/*/info"]),
    ("events", ["put"], ["rs/*/events"]),
]
_GRABBER = [("frames", ["put"], ["rs/*/camera/*/rgb", "rs/*/camera/*/info"])]
_BY_ROLE = {
    "follower": [("follower", ["put"], ["rs/*/robot/measured", "rs/*/lab/robot/cmd"])],
    "grabber": _GRABBER,
    "lab": [*_GRABBER, ("lab", ["put"], ["rs/*/lab/truth", "rs/*/lab/robot/state"])],
    "operator": [("command", ["put"], ["rs/*/cmd/trajectory"]),
                 ("control", ["query"], ["rs/*/ctl/*"])],
}


class SecureError(ValueError):
    """A users or credentials file that cannot be used; the message names file and line."""


def role_of(user: str) -> str:
    """The role of a user name (``operator-alice`` -> ``operator``)."""
    return user.split("-", 1)[0]


def _check_private(path: Path) -> None:
    mode = path.stat().st_mode
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise SecureError(f"{path}: readable by group or others (mode {stat.filemode(mode)}); "
                          f"run chmod 600 {path}")


def read_users(path: str | Path) -> dict[str, str]:
    """``user:password`` lines (``#`` comments, blank lines skipped), checked for roles."""
    path = Path(path)
    try:
        _check_private(path)
        text = path.read_text()
    except OSError as e:
        raise SecureError(f"{path}: {e.strerror or e}") from None
    users: dict[str, str] = {}
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        user, sep, password = line.partition(":")
        if not sep or not password:
            raise SecureError(f"{path}:{n}: expected 'user:password'")
        if not _USER.match(user) or role_of(user) not in ROLES:
            raise SecureError(f"{path}:{n}: user {user!r} must be a role or role-suffix "
                              f"(roles: {', '.join(ROLES)}; suffix of [A-Za-z0-9_-])")
        if user in users:
            raise SecureError(f"{path}:{n}: user {user!r} appears twice")
        users[user] = password
    if not users:
        raise SecureError(f"{path}: no 'user:password' line")
    return users


def access_control(users: dict[str, str] | list[str]) -> dict:
    """Zenoh 1.x ``access_control`` section: default deny, allow rules by role."""
    names = sorted(users)
    rules = [{"id": "to-clients", "permission": "allow", "flows": ["egress"],
              "messages": _ALL_MESSAGES, "key_exprs": ["rs/**"]}]
    for rid, messages, keys in _COMMON:
        rules.append({"id": rid, "permission": "allow", "flows": ["ingress"],
                      "messages": messages, "key_exprs": keys})
    subjects = [{"id": "all", "usernames": names}]
    policies = [{"rules": ["to-clients", *(r[0] for r in _COMMON)], "subjects": ["all"]}]
    seen: set[str] = set()
    for role in ROLES:
        members = [u for u in names if role_of(u) == role]
        if not members:
            continue
        subjects.append({"id": f"role-{role}", "usernames": members})
        ids = []
        for rid, messages, keys in _BY_ROLE[role]:
            if rid not in seen:
                seen.add(rid)
                rules.append({"id": rid, "permission": "allow", "flows": ["ingress"],
                              "messages": messages, "key_exprs": keys})
            ids.append(rid)
        policies.append({"rules": ids, "subjects": [f"role-{role}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def apply_secure(cfg: zenoh.Config, mode: str, path: str | Path) -> None:
    """Add authentication (and, on a router, access control) from ``path`` to ``cfg``."""
    users = read_users(path)
    if mode == "router":
        cfg.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(path)))
        cfg.insert_json5("access_control", json.dumps(access_control(users)))
        return
    if len(users) != 1:
        raise SecureError(f"{path}: a client's --secure file holds its own one 'user:password' "
                          f"line, this one has {len(users)} (is it the twin's users file?)")
    (user, password), = users.items()
    cfg.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
    cfg.insert_json5("transport/auth/usrpwd/password", json.dumps(password))


def _write_private(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)


def init_files(folder: str | Path, users: list[str] | None = None) -> dict[str, Path]:
    """Write ``users.txt`` and ``<user>.cred`` (mode 600, random passwords); never overwrite."""
    folder = Path(folder)
    users = list(users or ROLES)
    for u in users:
        if not _USER.match(u) or role_of(u) not in ROLES:
            raise SecureError(f"user {u!r} must be a role or role-suffix ({', '.join(ROLES)})")
    folder.mkdir(parents=True, exist_ok=True)
    paths = {"users": folder / "users.txt", **{u: folder / f"{u}.cred" for u in users}}
    existing = [str(p) for p in paths.values() if p.exists()]
    if existing:
        raise SecureError(f"refusing to overwrite {', '.join(existing)}")
    pw = {u: secrets.token_urlsafe(24) for u in users}
    _write_private(paths["users"], "".join(f"{u}:{pw[u]}\n" for u in users))
    for u in users:
        _write_private(paths[u], f"{u}:{pw[u]}\n")
    return paths


def main(argv: list[str] | None = None) -> int:
    """``python -m realissim.protocol.secure init DIR [--user NAME ...]``."""
    p = argparse.ArgumentParser(prog="python -m realissim.protocol.secure",
                                description="make a twin's users file and client credentials")
    sub = p.add_subparsers(dest="cmd", required=True)
    i = sub.add_parser("init", help="write DIR/users.txt and DIR/<user>.cred")
    i.add_argument("folder")
    i.add_argument("--user", action="append", default=None,
                   help=f"user to create (repeatable; default one per role: {', '.join(ROLES)})")
    args = p.parse_args(argv)
    try:
        paths = init_files(args.folder, args.user)
    except SecureError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"twind serve --secure {paths['users']} --listen tcp/0.0.0.0:PORT")
    for u, path in paths.items():
        if u != "users":
            print(f"  {role_of(u):9s} clients: --secure {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
