"""The credentials file: one ``user:password`` line per user, Zenoh's dictionary file format.

The router reads the whole file (``transport.auth.usrpwd.dictionary_file``); a client reads only
its own user's line, so a host may hold just the lines of the users it runs. The file is written
with mode 0600 and its passwords are never logged. Where a process finds it: the environment
variable ``VBT_CREDENTIALS`` (compose's secret, or what `vbt up` hands its children) or else the
graph's ``bus.credentials``.
"""

from __future__ import annotations

import os
import secrets
import stat
from collections.abc import Iterable
from pathlib import Path

ENV_VAR = "VBT_CREDENTIALS"
PASSWORD_BYTES = 24  # 192 random bits each
USER_CHARS = frozenset("abcdefghijklmnopqrstuvwxyz0123456789_-")


class CredentialsError(ValueError):
    """A credentials file that is missing, unreadable, too open or malformed (the path, not the
    passwords, in the message)."""


def new_password() -> str:
    # token_urlsafe's alphabet has no ':' (the dictionary's separator) and no whitespace.
    return secrets.token_urlsafe(PASSWORD_BYTES)


def format_credentials(passwords: dict[str, str]) -> str:
    for user in passwords:
        if not user or not set(user) <= USER_CHARS:
            raise ValueError(f"a user name is lower-case letters, digits, '-', '_', got {user!r}")
    return "".join(f"{user}:{password}\n" for user, password in passwords.items())


def write_credentials(path: Path, users: Iterable[str], *, overwrite: bool = False) -> Path:
    """A new credentials file at ``path`` (mode 0600) with a fresh password for each user.
    FileExistsError if it exists and not ``overwrite``."""
    text = format_credentials({user: new_password() for user in users})
    path.parent.mkdir(parents=True, exist_ok=True)
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
    fd = os.open(path, flags, 0o600)  # created 0600: never readable by others, not even briefly
    try:
        os.fchmod(fd, 0o600)  # an existing file overwritten keeps its mode otherwise
        os.write(fd, text.encode())
    finally:
        os.close(fd)
    return path


def read_credentials(path: Path) -> dict[str, str]:
    """user -> password of the file; CredentialsError naming the path and line."""
    try:
        mode = path.stat().st_mode
        text = path.read_text(encoding="utf-8")
    except OSError as error:
        raise CredentialsError(f"{path}: cannot read the credentials file: {error.strerror}") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise CredentialsError(f"{path}: the credentials file is readable by others: chmod 600 {path}")
    passwords: dict[str, str] = {}
    for number, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        user, sep, password = line.partition(":")
        if not sep or not user or not password or not set(user) <= USER_CHARS:
            raise CredentialsError(f"{path}:{number}: not a 'user:password' line")
        passwords[user] = password
    return passwords


def password_of(path: Path, user: str) -> str:
    """The password of ``user`` in the file; CredentialsError if it has none."""
    password = read_credentials(path).get(user)
    if password is None:
        raise CredentialsError(f"{path}: no credentials for user {user!r}")
    return password


def credentials_path(configured: str) -> Path | None:
    """Where the credentials are: ``VBT_CREDENTIALS``, else the graph's ``bus.credentials``,
    else None."""
    chosen = os.environ.get(ENV_VAR) or configured
    return Path(chosen).expanduser() if chosen else None
