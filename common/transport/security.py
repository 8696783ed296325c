"""Zenoh's own security for tandem: TLS, user/password authentication and access control, from
the transport section of the config, as zenoh config settings (`security_settings`).

All off by default, so the default config gives plain TCP with no login; see deploy/README.md.
The roles (the user names that `access_control` grants rights to and that `tandem certs`,
`common.transport.certs`, writes passwords for) and their grants are declared in common/topology.py.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from common.topology import EVERYONE, OWN, TOPOLOGY, Grant, Topology


# --------------------------------------------------------------------------------------------
# Security: zenoh's own TLS, user/password authentication and access control, from the
# transport section of the config. All off by default; see deploy/README.md.

_LOOPBACK_HOSTS = {"localhost", "127.0.0.1", "::1", "[::1]"}
ACL_MESSAGES = ("put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                "liveliness_token", "liveliness_query", "declare_liveliness_subscriber")
# zenoh's ACL messages for each verb of common.topology.VERBS
VERB_MESSAGES = {
    "put": ["put"],
    "publish": ["put", "delete"],
    "subscribe": ["declare_subscriber"],
    "serve": ["declare_queryable", "reply"],
    "query": ["query"],
    "token": ["liveliness_token"],
    "watch": ["declare_liveliness_subscriber", "liveliness_query"],
}


class SecurityConfigError(ValueError):
    """The transport section asks for a security setting that cannot work as given."""


def endpoint_parts(endpoint: str) -> tuple[str, str]:
    """(protocol, host) of a zenoh endpoint such as tls/10.0.0.5:7447 or tcp/[::1]:7447."""
    proto, _, rest = str(endpoint).partition("/")
    address = rest.split("#", 1)[0]
    host = address.rsplit(":", 1)[0] if ":" in address else address
    return proto, host


def is_loopback_endpoint(endpoint: str) -> bool:
    proto, host = endpoint_parts(endpoint)
    return proto in ("unixsock-stream", "unixpipe") or host in _LOOPBACK_HOSTS or host.startswith("127.")


def tls_enabled(transport: Any) -> bool:
    return bool(getattr(transport, "tls_ca", "") or getattr(transport, "tls_certificate", ""))


def read_credentials(path: str, role: str | None) -> tuple[str, str]:
    """(user, password) for `role` from a file of user:password lines, or its only line."""
    entries: dict[str, str] = {}
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as error:
        raise SecurityConfigError(f"transport.credentials_file {path}: cannot read it: {error}") from None
    for number, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        user, sep, password = line.partition(":")
        if not sep or not user or not password:
            raise SecurityConfigError(f"transport.credentials_file {path}, line {number}: expected user:password")
        entries[user] = password
    if role is not None and role in entries:
        return role, entries[role]
    if len(entries) == 1:
        return next(iter(entries.items()))
    raise SecurityConfigError(f"transport.credentials_file {path} has no line for {role!r} "
                              f"(it has: {', '.join(sorted(entries)) or 'nothing'})")


def _rule(rule_id: str, messages: list[str], key_exprs: list[str], flows: tuple[str, ...] = ("ingress",)) -> dict:
    return {"id": rule_id, "messages": messages, "flows": list(flows), "permission": "allow", "key_exprs": key_exprs}


def _grant_rule(rule_id: str, grant: Grant, role: str | None = None) -> dict:
    """The rule of `grant`, its keys under every run the router carries; `role` fills in OWN's."""
    keys = grant.keys if role is None else [key.format(role=role) for key in grant.keys]
    return _rule(rule_id, list(VERB_MESSAGES[grant.verb]), [f"tandem/*/{key}" for key in keys])


def access_control(roles: tuple[str, ...] | None = None, topology: Topology = TOPOLOGY) -> dict[str, Any]:
    """The router's zenoh `access_control` section: deny by default, grants by user name.

    `roles`: the users to name (default: every role of `topology`, in its order). Rules are
    checked on what each client sends into the router (ingress): every role gets what
    `common.topology.EVERYONE` grants, its `OWN` grants (its metrics and liveliness token under
    its own name) and the grants its services declare. No role has a grant for the robot driver
    keys (``robot/<driver>/...``, `tandem robot`), and `tandem robot` logs in as no role (it
    sends no credentials), so with access control on the router denies it: robot runs need a
    router without access control, login or TLS (docs/robot.md).
    Everything the router forwards to a client (egress) is allowed: what a client may receive
    is decided by what it was allowed to declare.
    """
    roles = topology.roles() if roles is None else roles
    rules = [_grant_rule(grant.name, grant) for grant in EVERYONE]
    rules.append(_rule("forward-all", list(ACL_MESSAGES), ["**"], flows=("egress",)))
    policies = [{"id": "everyone", "rules": [rule["id"] for rule in rules], "subjects": ["everyone"]}]
    subjects = [{"id": "everyone", "usernames": list(roles)}]
    for role in roles:
        subjects.append({"id": role, "usernames": [role]})
        own = [_grant_rule(grant.name.format(role=role), grant, role) for grant in OWN]
        own += [_grant_rule(f"{role}-{grant.name}", grant) for grant in topology.grants(role)]
        rules += own
        policies.append({"id": role, "rules": [rule["id"] for rule in own], "subjects": [role]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def _need_file(path: str, field: str) -> str:
    if not Path(path).is_file():
        raise SecurityConfigError(f"transport.{field}: no such file {path!r} (make development files with `tandem certs`)")
    return str(Path(path).resolve())


def security_settings(transport: Any, mode: str, role: str | None = None,
                      endpoints: list[str] | None = None) -> dict[str, Any]:
    """Zenoh config paths for the TLS, user/password and access-control fields of `transport`.

    `mode` is "router" (listens: certificate, user dictionary, access control) or "client"
    (connects: CA, credentials of `role`). Empty fields add nothing, so the default config gives
    plain TCP with no login, as before. Raises SecurityConfigError on settings that cannot work.
    """
    settings: dict[str, Any] = {}
    tls = tls_enabled(transport)
    endpoints = list(endpoints or [])
    if tls:
        plain = [e for e in endpoints if endpoint_parts(e)[0] != "tls"]
        if plain:
            raise SecurityConfigError(f"TLS is configured (transport.tls_*) but {', '.join(plain)} is not a "
                                      "tls/HOST:PORT endpoint")
        if transport.tls_ca:
            settings["transport/link/tls/root_ca_certificate"] = _need_file(transport.tls_ca, "tls_ca")
        if mode == "router":
            if not (transport.tls_certificate and transport.tls_private_key):
                raise SecurityConfigError("a TLS router needs transport.tls_certificate and transport.tls_private_key")
            settings["transport/link/tls/listen_certificate"] = _need_file(transport.tls_certificate, "tls_certificate")
            settings["transport/link/tls/listen_private_key"] = _need_file(transport.tls_private_key, "tls_private_key")
            if transport.tls_mutual:
                if not transport.tls_ca:
                    raise SecurityConfigError("transport.tls_mutual needs transport.tls_ca to verify clients")
                settings["transport/link/tls/enable_mtls"] = True
        else:
            if not transport.tls_ca:
                raise SecurityConfigError("a TLS client needs transport.tls_ca to verify the router")
            if transport.tls_mutual:
                if not (transport.tls_certificate and transport.tls_private_key):
                    raise SecurityConfigError("transport.tls_mutual: the services need transport.tls_certificate "
                                              "and transport.tls_private_key")
                settings["transport/link/tls/enable_mtls"] = True
                settings["transport/link/tls/connect_certificate"] = _need_file(transport.tls_certificate, "tls_certificate")
                settings["transport/link/tls/connect_private_key"] = _need_file(transport.tls_private_key, "tls_private_key")
    elif any(endpoint_parts(e)[0] == "tls" for e in endpoints):
        raise SecurityConfigError("a tls/ endpoint needs transport.tls_ca (and, on the router, "
                                  "transport.tls_certificate and transport.tls_private_key)")
    if mode == "router":
        if transport.users_file:
            settings["transport/auth/usrpwd/dictionary_file"] = _need_file(transport.users_file, "users_file")
        if transport.access_control:
            if not transport.users_file:
                raise SecurityConfigError("transport.access_control grants rights by user name: set transport.users_file")
            settings["access_control"] = access_control()
    elif transport.credentials_file:
        user, password = read_credentials(transport.credentials_file, role)
        settings["transport/auth/usrpwd/user"] = user
        settings["transport/auth/usrpwd/password"] = password
    return settings


def insecure_listen_warning(transport: Any, listen: str) -> str | None:
    """The warning a router gives when it listens beyond loopback without TLS, else None."""
    if is_loopback_endpoint(listen) or endpoint_parts(listen)[0] == "tls":
        return None
    missing = ["TLS"]
    if not transport.users_file:
        missing.append("user/password authentication")
    if not transport.access_control:
        missing.append("access control")
    return (f"the router listens on {listen}, beyond loopback, without {', '.join(missing)}: anyone who reaches "
            "it can read and replace training data and weights (see deploy/README.md, 'Security')")
