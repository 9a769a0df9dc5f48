"""``phplc opcua-user``: the OPC UA server's users file (add, remove, list). Passwords are read from a prompt, or
from the first line of stdin when it is not a terminal, never from the command line (it shows in ``ps``)."""

from __future__ import annotations

import argparse
import base64
import getpass
import re
import sys
from pathlib import Path
from typing import Any

from ..ops.opcua_security import ROLES, UsersFileError, add_user, read_users, write_users

_PEM = re.compile(rb"-----BEGIN CERTIFICATE-----(.+?)-----END CERTIFICATE-----", re.S)


def read_certificate_der(path: Path) -> bytes:
    """A certificate file (DER, or the first certificate of a PEM) as DER."""
    data = path.read_bytes()
    m = _PEM.search(data)
    return base64.b64decode(b"".join(m.group(1).split())) if m else data


def _password() -> str:
    if sys.stdin.isatty():
        first = getpass.getpass("password: ")
        if first != getpass.getpass("again: "):
            raise ValueError("the passwords differ")
        return first
    return sys.stdin.readline().rstrip("\r\n")


def cmd_add(args: argparse.Namespace) -> int:
    path = Path(args.file)
    try:
        der = read_certificate_der(Path(args.certificate)) if args.certificate else None
        password = _password() if der is None or args.password else None
        entry = add_user(path, args.name, args.role, password=password, certificate_der=der)
    except (OSError, ValueError) as exc:  # UsersFileError is a ValueError
        print(f"phplc opcua-user: {exc}", file=sys.stderr)
        return 2
    how = " and ".join(k for k, v in (("password", entry.password), ("certificate", entry.certificate_sha256)) if v)
    print(f"phplc opcua-user: {entry.name} ({entry.role}, {how}) in {path}", file=sys.stderr)
    return 0


def cmd_remove(args: argparse.Namespace) -> int:
    path = Path(args.file)
    try:
        users = read_users(path)
        if args.name not in users:
            print(f"phplc opcua-user: no user {args.name!r} in {path}", file=sys.stderr)
            return 2
        del users[args.name]
        write_users(path, users)
    except (OSError, UsersFileError) as exc:
        print(f"phplc opcua-user: {exc}", file=sys.stderr)
        return 2
    return 0


def cmd_list(args: argparse.Namespace) -> int:
    try:
        users = read_users(Path(args.file))
    except UsersFileError as exc:
        print(f"phplc opcua-user: {exc}", file=sys.stderr)
        return 2
    for u in users.values():
        cert = f" certificate sha256 {u.certificate_sha256}" if u.certificate_sha256 else ""
        print(f"{u.name}\t{u.role}\t{'password' if u.password else '-'}{cert}")
    return 0


def add_parser(sub: Any) -> None:
    p = sub.add_parser("opcua-user", help="add, remove or list the OPC UA server's users (a file of salted hashes)")
    acts = p.add_subparsers(dest="action", required=True)
    add = acts.add_parser("add", help="add or replace a user: password from a prompt or stdin, or --certificate")
    add.add_argument("name")
    add.add_argument("--role", choices=ROLES, default="read-only", help="operator may write; default read-only")
    add.add_argument("--file", required=True, help="the users file (opcua.users_file; default <state_dir>/users.json)")
    add.add_argument("--certificate", help="an X.509 user certificate (DER or PEM) to log in with instead")
    add.add_argument("--password", action="store_true", help="with --certificate: set a password too")
    add.set_defaults(func=cmd_add)
    rm = acts.add_parser("remove", help="remove a user")
    rm.add_argument("name")
    rm.add_argument("--file", required=True)
    rm.set_defaults(func=cmd_remove)
    ls = acts.add_parser("list", help="list the users: name, role, how they log in")
    ls.add_argument("--file", required=True)
    ls.set_defaults(func=cmd_list)
