#!/usr/bin/env python3
"""Make the secure deploy profile: a CA, a router certificate, user/password entries and Zenoh configs.

    python deploy/make_certs.py --out deploy/secure-profile --san 127.0.0.1 --san 10.77.1.1 \
        --user node:$(openssl rand -hex 16) --user observer:$(openssl rand -hex 16)

Writes into --out (mode 0700; keys and passwords 0600):
    ca.pem ca.key                    the CA (keep ca.key off the machines)
    router.pem router.key            the router's TLS certificate (subjectAltName: every --san)
    users.txt                        user:password lines, the routers' usrpwd dictionary_file
    router.json5                     a router config: TLS listener, usrpwd, access_control (see docs/security.md)
    node-<user>.json5                a client config per user: TLS with the CA, that user's credentials
Access control: user "node" (and every --node-user) may put/subscribe/query/reply and declare
liveliness on qrts/**; every other user may only subscribe and query (observe); everything else is denied.
Uses the `openssl` command (the `cryptography` package is not in the venv).
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import os
import secrets
import shutil
import subprocess
import sys
from pathlib import Path

NODE_MESSAGES = ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                 "liveliness_token", "liveliness_query", "declare_liveliness_subscriber"]
OBSERVER_MESSAGES = ["declare_subscriber", "query", "liveliness_query", "declare_liveliness_subscriber"]
# An observer's queries are answered by the nodes: the replies flow to it, so egress "reply" is allowed.
OBSERVER_EGRESS = ["put", "reply", "liveliness_token"]
DAYS = 825


def openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


def make_certificates(out: Path, sans: list[str]) -> None:
    """CA (self-signed) and a router certificate signed by it, with every SAN (IP or DNS name)."""
    openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem",
            "-days", str(DAYS), "-subj", "/CN=qrts-swarm CA", "-addext", "basicConstraints=critical,CA:TRUE",
            "-addext", "keyUsage=critical,keyCertSign,cRLSign", cwd=out)
    alt = ",".join(f"IP:{s}" if _is_ip(s) else f"DNS:{s}" for s in sans)
    (out / "router.ext").write_text(f"subjectAltName={alt}\nbasicConstraints=CA:FALSE\n"
                                    "keyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth,clientAuth\n")
    openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "router.key", "-out", "router.csr",
            "-subj", "/CN=qrts-swarm router", cwd=out)
    openssl("x509", "-req", "-in", "router.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
            "-out", "router.pem", "-days", str(DAYS), "-extfile", "router.ext", cwd=out)
    for temporary in ("router.csr", "router.ext", "ca.srl"):
        (out / temporary).unlink(missing_ok=True)


def router_config(out: Path, node_users: list[str], observers: list[str], router_user: str, router_password: str,
                  tls: bool) -> dict:
    rules = [{"id": "node_traffic", "permission": "allow", "flows": ["ingress", "egress"],
              "messages": NODE_MESSAGES, "key_exprs": ["qrts/**"]}]
    subjects = [{"id": "nodes", "usernames": node_users}]
    policies = [{"id": "nodes_publish", "rules": ["node_traffic"], "subjects": ["nodes"]}]
    if observers:
        rules += [{"id": "observe_in", "permission": "allow", "flows": ["ingress"], "messages": OBSERVER_MESSAGES,
                   "key_exprs": ["qrts/**"]},
                  {"id": "observe_out", "permission": "allow", "flows": ["egress"], "messages": OBSERVER_EGRESS,
                   "key_exprs": ["qrts/**"]}]
        subjects.append({"id": "observers", "usernames": observers})
        policies.append({"id": "observers_read", "rules": ["observe_in", "observe_out"], "subjects": ["observers"]})
    config = {
        "mode": "router",
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {"user": router_user, "password": router_password,
                                          "dictionary_file": str(out / "users.txt")}}},
        "access_control": {"enabled": True, "default_permission": "deny", "rules": rules,
                           "subjects": subjects, "policies": policies},
    }
    if tls:
        config["transport"]["link"] = {"tls": {"listen_certificate": str(out / "router.pem"),
                                               "listen_private_key": str(out / "router.key"),
                                               "root_ca_certificate": str(out / "ca.pem")}}
    return config


def node_config(out: Path, user: str, password: str, tls: bool) -> dict:
    config = {"mode": "client", "scouting": {"multicast": {"enabled": False}},
              "transport": {"auth": {"usrpwd": {"user": user, "password": password}}}}
    if tls:
        config["transport"]["link"] = {"tls": {"root_ca_certificate": str(out / "ca.pem")}}
    return config


def write_private(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)


def _is_ip(text: str) -> bool:
    try:
        ipaddress.ip_address(text)
        return True
    except ValueError:
        return False


def parse_user(text: str) -> tuple[str, str]:
    user, sep, password = text.partition(":")
    if not sep or not user or not password or ":" in password or not user.replace("_", "").replace("-", "").isalnum():
        raise argparse.ArgumentTypeError(f"--user {text!r}: write NAME:PASSWORD (NAME letters, digits, _ -)")
    return user, password


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="Directory to write the profile into.")
    parser.add_argument("--san", action="append", default=None,
                        help="Address or host name the routers are reached at (repeatable; default 127.0.0.1, localhost).")
    parser.add_argument("--user", action="append", type=parse_user, default=None,
                        help="NAME:PASSWORD (repeatable; default: 'node' and 'observer' with random passwords).")
    parser.add_argument("--node-user", action="append", default=None,
                        help="User allowed to publish (repeatable; default: node).")
    parser.add_argument("--no-tls", action="store_true", help="Only user/password and access control, over tcp.")
    args = parser.parse_args(argv)
    if not args.no_tls and shutil.which("openssl") is None:
        parser.error("the openssl command is needed for the certificates (apt-get install -y openssl), or pass --no-tls")
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    os.chmod(out, 0o700)
    users = dict(args.user or [("node", secrets.token_hex(16)), ("observer", secrets.token_hex(16))])
    node_users = args.node_user or ["node"]
    unknown = [u for u in node_users if u not in users]
    if unknown:
        parser.error(f"--node-user {unknown[0]!r}: not among the --user names ({', '.join(users)})")
    router_password = secrets.token_hex(16)
    users["router"] = router_password  # routers authenticate to each other with it (same dictionary on every host)
    tls = not args.no_tls
    if tls:
        make_certificates(out, args.san or ["127.0.0.1", "localhost"])
        os.chmod(out / "ca.key", 0o600), os.chmod(out / "router.key", 0o600)
    write_private(out / "users.txt", "".join(f"{u}:{p}\n" for u, p in users.items()))
    observers = [u for u in users if u not in node_users and u != "router"]
    write_private(out / "router.json5", json.dumps(
        router_config(out, node_users + ["router"], observers, "router", router_password, tls), indent=2) + "\n")
    for user, password in users.items():
        if user != "router":
            write_private(out / f"node-{user}.json5", json.dumps(node_config(out, user, password, tls), indent=2) + "\n")
    print(f"secure profile in {out}: router.json5, {', '.join(f'node-{u}.json5' for u in users if u != 'router')}"
          f"{', ca.pem, router.pem' if tls else ''}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
