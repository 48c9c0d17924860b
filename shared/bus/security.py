"""The security part of a session's Zenoh config: credentials, certificates, access control.

With ``bus.access_control`` every session names a user: a client authenticates with its user's
password (``transport.auth.usrpwd``) or, with ``[bus.tls]``, its user's certificate (mTLS); the
router reads the whole credentials file, requires one or the other, and enforces the access-control
config it is given (:func:`shared.access.acl_config`). Without access control nothing is added.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from shared.credentials import CredentialsError, credentials_path, password_of, read_credentials
from shared.pipeline.config import BusConfig, TlsConfig

ROUTER_USER = "router"  # the router's certificate's name under mTLS (it has no password)


def _tls_paths(tls: TlsConfig, user: str) -> tuple[str, str, str]:
    def resolve(path: str) -> str:
        p = Path(path.replace("{user}", user)).expanduser()
        if not p.is_file():
            raise CredentialsError(f"{p}: no such certificate or key file (user {user!r})")
        return str(p)

    return resolve(tls.root_ca_certificate), resolve(tls.certificate), resolve(tls.private_key)


def security_config(
    bus: BusConfig, router: bool, user: str | None, acl: dict[str, Any] | None = None
) -> dict[str, Any]:
    """The keys to merge into the session's Zenoh config (an empty dict without access control).

    ``router``: the router's session, which needs ``acl``; otherwise a client as ``user``.
    CredentialsError when the credentials or certificates it needs are missing."""
    if not bus.access_control:
        return {}
    config: dict[str, Any] = {}
    transport: dict[str, Any] = {}
    if bus.tls is not None:
        ca, certificate, key = _tls_paths(bus.tls, ROUTER_USER if router else _need_user(user))
        if router:
            tls = {
                "root_ca_certificate": ca,
                "listen_certificate": certificate,
                "listen_private_key": key,
                "enable_mtls": True,
            }
        else:
            tls = {
                "root_ca_certificate": ca,
                "connect_certificate": certificate,
                "connect_private_key": key,
                "enable_mtls": True,
            }
        transport["link"] = {"tls": tls}
    else:
        path = credentials_path(bus.credentials)
        if path is None:
            raise CredentialsError(
                "access control is on but there is no credentials file: set bus.credentials or "
                "VBT_CREDENTIALS (`vbt credentials create FILE` makes one; `vbt up` makes one per run)"
            )
        if router:
            read_credentials(path)  # its errors here, in our words, rather than Zenoh's
            transport["auth"] = {"usrpwd": {"dictionary_file": str(path)}}
        else:
            name = _need_user(user)
            transport["auth"] = {"usrpwd": {"user": name, "password": password_of(path, name)}}
    config["transport"] = transport
    if router:
        if acl is None:
            raise ValueError("a router with access control needs its access-control config")
        config["access_control"] = acl
    return config


def _need_user(user: str | None) -> str:
    if not user:
        raise ValueError("with access control every session names its user")
    return user
