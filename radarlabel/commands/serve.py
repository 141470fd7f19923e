"""`radarlabel serve`: the label tool, a viser web app, on one port of this machine.

viser checks neither a login nor the Origin of a websocket, so it always listens on 127.0.0.1 on an
internal port, behind the checking proxy of labeltool/auth_proxy.py on the requested host:port. By
default that is loopback, where the proxy refuses a Host other than this server's and a websocket
from another origin (a web page in the annotator's browser); `--public` (needed for any other
interface) makes it check an access token too. docs/security.md has the threat model.
"""
from __future__ import annotations

import getpass
import ipaddress
import os
import secrets
import socket
from contextlib import ExitStack
from typing import Any, Optional

import typer

from radarlabel.app import app
from radarlabel.database import opened_db
from radarlabel.lazy import lazy_import
from radarlabel.options import DB_OPTION
from radarlabel.stopping import stop_on_signals

db_engine = lazy_import("db.engine")
validation = lazy_import("db.validation")
labeltool_app = lazy_import("labeltool.app")
guard = lazy_import("labeltool.guard")
auth_proxy = lazy_import("labeltool.auth_proxy")
controller = lazy_import("labeltool.controller")
output = lazy_import("radarlabel.output")

TOKEN_ENV = "RADARLABEL_TOKEN"


def _is_loopback(host: str) -> bool:
    if host in ("localhost",):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_port_free(host: str, port: int) -> None:
    """Raise OSError naming the port when something already listens on it (viser would quietly
    move to the next port, and the printed URL would then be wrong)."""
    if not 1 <= int(port) <= 65535:
        raise ValueError(f"--port must be in 1..65535, got {port}")
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as exc:
        raise ValueError(f"--host {host!r} cannot be resolved ({exc})") from None
    for family, kind, proto, _name, addr in infos:
        with socket.socket(family, kind, proto) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind(addr)
            except OSError as exc:
                raise OSError(f"port {port} on {host} is already in use ({exc.strerror}); stop the other "
                              "server or pick another port with --port") from None


@app.command("serve")
def serve(db_url: str = DB_OPTION,
          host: str = typer.Option("127.0.0.1", "--host", help="Interface to bind. The default is loopback only; "
                                   "any other interface needs --public (viser itself has no login)."),
          port: int = typer.Option(8080, "--port", help="TCP port; the command fails if it is taken."),
          annotator: Optional[str] = typer.Option(None, "--annotator", help="Name actions are recorded under "
                                                  "(created on first use; each browser can change it). "
                                                  "Default: the login name."),
          lease_s: float = typer.Option(600.0, "--lease-s", help="How long a frame stays leased to the annotator "
                                        "reviewing it without any action."),
          gold_share: float = typer.Option(0.05, "--gold-share", help="Share of an annotator's verified frames "
                                           "they get as gold frames (others' verified frames, served blind)."),
          public: bool = typer.Option(False, "--public", help="Serve on --host (any interface) behind a token check: "
                                      "every client must present the access token (docs/security.md). Needed "
                                      "for any --host that is not loopback."),
          token: Optional[str] = typer.Option(None, "--token", help=f"The access token for --public (16+ characters "
                                              f"A-Z a-z 0-9 . _ ~ -). Default: ${TOKEN_ENV}, else a random one. "
                                              f"Prefer ${TOKEN_ENV}: a command line is visible to other local users.",
                                              show_default=False),
          verbose: bool = typer.Option(False, "--verbose", help="viser's own connection log on stderr.")) -> None:
    """Start the label tool: verify the subset's auto labels box by box in the browser.

    Every action is saved at once; stop with Ctrl-C (docs/labeltool.md, docs/security.md)."""
    token = _check_options(host, public, token, lease_s, gold_share)
    name = validation.annotator_name(annotator or getpass.getuser() or "annotator")
    config = controller.ControllerConfig(lease_ttl_s=lease_s, gold_share=gold_share)
    with opened_db(db_url) as engine:
        check_port_free(host, port)
        with stop_on_signals() as stop, ExitStack() as servers:
            _start(servers, engine, host, port, name, verbose, config, token)
            typer.echo(f"label tool: {_url(host, port, token)}  (database "
                       f"{db_engine.describe(engine)}, annotator {name}; Ctrl-C stops)")
            notice = guard.setup_notice(engine)
            if notice is not None:   # the page says it too, with its review buttons disabled
                output.log(f"nothing to review: {notice.replace('DB', db_url)}")
            while not stop.wait(0.5):
                pass
            output.log("stopping the label tool ...")


def _check_options(host: str, public: bool, token: str | None, lease_s: float, gold_share: float) -> str | None:
    """Refuse options that do not go together; the access token --public serves with (None without)."""
    if not _is_loopback(host) and not public:
        raise ValueError(f"--host {host} is not a loopback address: serving beyond this machine needs --public, "
                         "which makes every client present an access token (docs/security.md)")
    if token is not None and not public:
        raise ValueError("--token only applies with --public (without it the server is loopback-only and has no token)")
    if public:
        source = "--token" if token is not None else f"${TOKEN_ENV}" if os.environ.get(TOKEN_ENV) else None
        token = token if token is not None else os.environ.get(TOKEN_ENV) or secrets.token_urlsafe(24)
        try:
            auth_proxy.check_token(token)
        except ValueError as exc:
            raise ValueError(f"{source}: {exc}") from None
    if not (1.0 <= lease_s <= 24 * 3600):
        raise ValueError(f"--lease-s must be in 1..86400, got {lease_s}")
    if not (0.0 <= gold_share <= 1.0):
        raise ValueError(f"--gold-share must be in 0..1, got {gold_share}")
    return token


def _start(servers: ExitStack, engine: Any, host: str, port: int, name: str, verbose: bool, config: Any,
           token: str | None) -> None:
    """Start the label app on an internal loopback port and the proxy that checks every request
    on host:port (the token with one, Host and Origin always); `servers` stops them (proxy first)
    when the command ends or a start fails."""
    label_app = labeltool_app.LabelApp(engine, host="127.0.0.1", port=0, annotator=name, verbose=verbose,
                                       config=config)
    servers.callback(label_app.stop)
    proxy = auth_proxy.AuthProxy(host=host, port=port, backend_port=label_app.port, token=token,
                                 on_refused=output.log)
    servers.callback(proxy.stop)
    try:
        proxy.start()
    except OSError:   # lost a race for the port after our check
        raise OSError(f"port {port} on {host} was taken while the server started; pick another with --port") from None
    if token is not None:
        output.log(f"serving on {host} port {port} behind an access token (viser itself on 127.0.0.1:"
                   f"{label_app.port}); the traffic is not encrypted: on an untrusted network put an HTTPS "
                   "reverse proxy in front (docs/security.md)")


def _url(host: str, port: int, token: str | None) -> str:
    """The address to open: the machine's name for a wildcard host behind the token check."""
    shown = socket.gethostname() if token is not None and host in ("0.0.0.0", "::", "") else host
    shown = f"[{shown}]" if ":" in shown else shown
    return f"http://{shown}:{port}/" + (f"?token={token}" if token is not None else "")
