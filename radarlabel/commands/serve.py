"""`radarlabel serve`: the label tool, a viser web app, on one port of this machine.

By default it binds loopback and viser answers directly. `--public` (needed for any other
interface) puts a token-checking proxy (labeltool/auth_proxy.py) on the requested host:port and
keeps viser on 127.0.0.1 on an internal port; docs/security.md has the threat model.
"""
from __future__ import annotations

import getpass
import ipaddress
import os
import secrets
import socket
from typing import Optional

import typer

from radarlabel.app import app

DB_HELP = "SQLAlchemy URL (sqlite:///x.db, postgresql://...) or a path to a SQLite file."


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
def serve(db_url: str = typer.Option(..., "--db", help=DB_HELP),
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
    import signal
    import threading

    from db.engine import describe, open_db
    from labeltool.app import LabelApp
    from labeltool.auth_proxy import AuthProxy, check_token
    from labeltool.controller import ControllerConfig
    from radarlabel.output import log

    if not _is_loopback(host) and not public:
        raise ValueError(f"--host {host} is not a loopback address: serving beyond this machine needs --public, "
                         "which makes every client present an access token (docs/security.md)")
    if token is not None and not public:
        raise ValueError("--token only applies with --public (without it the server is loopback-only and has no token)")
    if public:
        source = "--token" if token is not None else f"${TOKEN_ENV}" if os.environ.get(TOKEN_ENV) else None
        token = token if token is not None else os.environ.get(TOKEN_ENV) or secrets.token_urlsafe(24)
        try:
            check_token(token)
        except ValueError as exc:
            raise ValueError(f"{source}: {exc}") from None
    if not (1.0 <= lease_s <= 24 * 3600):
        raise ValueError(f"--lease-s must be in 1..86400, got {lease_s}")
    if not (0.0 <= gold_share <= 1.0):
        raise ValueError(f"--gold-share must be in 0..1, got {gold_share}")
    name = annotator or getpass.getuser() or "annotator"
    from db.validation import annotator_name

    name = annotator_name(name)
    engine = open_db(db_url)
    check_port_free(host, port)
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    label_app = proxy = None
    try:
        config = ControllerConfig(lease_ttl_s=lease_s, gold_share=gold_share)
        if public:  # viser on an internal loopback port, the token check on host:port
            label_app = LabelApp(engine, host="127.0.0.1", port=0, annotator=name, verbose=verbose, config=config)
            proxy = AuthProxy(host=host, port=port, backend_port=label_app.port, token=token, on_refused=log)
            proxy.start()
        else:
            label_app = LabelApp(engine, host=host, port=port, annotator=name, verbose=verbose, config=config)
            if label_app.port != port:  # lost a race for the port after our check
                raise OSError(f"port {port} on {host} was taken while the server started; pick another with --port")
        shown = host
        if public and host in ("0.0.0.0", "::", ""):
            shown = socket.gethostname()
        shown = f"[{shown}]" if ":" in shown else shown
        if public:
            log(f"serving on {host} port {port} behind an access token (viser itself on 127.0.0.1:{label_app.port}); "
                "the traffic is not encrypted: on an untrusted network put an HTTPS reverse proxy in front "
                "(docs/security.md)")
        url = f"http://{shown}:{port}/" + (f"?token={token}" if public else "")
        typer.echo(f"label tool: {url}  (database {describe(engine)}, annotator {name}; Ctrl-C stops)")
        while not stop.wait(0.5):
            pass
        log("stopping the label tool ...")
    finally:
        if proxy is not None:
            proxy.stop()
        if label_app is not None:
            label_app.stop()
        engine.dispose()
        for sig, h in previous.items():
            signal.signal(sig, h)
