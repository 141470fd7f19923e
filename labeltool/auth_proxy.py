"""The checking reverse proxy in front of viser for `radarlabel serve` (docs/security.md).

viser has no login and checks no Origin: whoever reaches its port, a web page in the annotator's
browser included, can edit labels. So viser listens on 127.0.0.1 on an internal port and this
proxy on the host:port that `serve` prints, in one of two modes:

- loopback (the default, no token): every request must name this server in its Host header
  (127.0.0.1, localhost or [::1] with the port), against DNS rebinding, and a websocket upgrade
  with an Origin must come from that same host:port, so a page on another site (or another local
  port, or `Origin: null`) cannot drive the tool; clients that send no Origin (headless ones,
  never browsers) pass;
- --public (a token): every HTTP request and websocket upgrade must carry the access token, either

- in the query string (`?token=...`, the URL `radarlabel serve` prints): a page request is then
  answered with a redirect to the same URL without the token, which sets an HttpOnly,
  SameSite=Strict cookie, so the token leaves the address bar and history; a websocket upgrade
  is passed on directly (headless clients);
- or in that cookie (what the browser sends from then on, on the page and on its websocket).

With a token, a request without one gets 401, one with a wrong token 403, and each refusal is reported
(client address, method, path, reason) through `on_refused`. Tokens are compared with
hmac.compare_digest. A websocket upgrade whose Origin header names another host than the one
it was sent to (Host, or X-Forwarded-Host from a reverse proxy under --public) is refused too (a page on another
site cannot ride on the cookie). Only GET is accepted, and a path with a `..` segment (also
percent-encoded or with backslashes) is answered 404 here, before viser (which refuses it as well) sees it.

Once a request is let through, the connection is piped byte for byte to viser: HTTP responses and
websocket frames pass unchanged, so the proxy works with any viser client. It runs an asyncio
loop on its own thread.
"""
from __future__ import annotations

import asyncio
import hmac
import logging
import re
import threading
from http.cookies import CookieError, SimpleCookie
from typing import Callable
from urllib.parse import parse_qsl, unquote, urlencode, urlsplit

log = logging.getLogger(__name__)

TOKEN_RE = re.compile(r"[A-Za-z0-9._~-]{16,256}")
MAX_HEAD_BYTES = 16 * 1024
HEAD_TIMEOUT_S = 10.0
PIPE_CHUNK = 256 * 1024
LOOPBACK_NAMES = frozenset({"127.0.0.1", "localhost", "[::1]"})


def check_token(token: str) -> str:
    """The token if it is usable in a URL and a cookie as is, else a ValueError naming the rule."""
    token = token or ""
    if not 16 <= len(token) <= 256:
        raise ValueError(f"the access token must be 16 to 256 characters long, got {len(token)}")
    if not TOKEN_RE.fullmatch(token):
        raise ValueError("the access token may only hold the characters A-Z a-z 0-9 . _ ~ - "
                         "(it goes into a URL and a cookie as is)")
    return token


def cookie_name(port: int) -> str:
    """Cookies are not separated by port, so two servers on one host get different names."""
    return f"radarlabel_token_{int(port)}"


class _Refused(Exception):
    def __init__(self, status: int, reason: str, body: str) -> None:
        super().__init__(reason)
        self.status, self.reason, self.body = status, reason, body


_STATUS_TEXT = {303: "See Other", 400: "Bad Request", 401: "Unauthorized", 403: "Forbidden", 404: "Not Found",
                405: "Method Not Allowed", 502: "Bad Gateway"}


class AuthProxy:
    """Listen on host:port, let requests that pass the checks through to 127.0.0.1:backend_port.

    With `token` every request must carry it; without one (loopback only) every request must name
    one of `LOOPBACK_NAMES` (or `host`) and this port in its Host header instead."""

    def __init__(self, *, host: str, port: int, backend_port: int, token: str | None,
                 backend_host: str = "127.0.0.1", on_refused: Callable[[str], None] | None = None) -> None:
        self.host, self._port = host, int(port)
        self.backend = (backend_host, int(backend_port))
        self._token = check_token(token).encode() if token is not None else None
        self._on_refused = on_refused or (lambda msg: log.warning(msg))
        self._loop: asyncio.AbstractEventLoop | None = None
        self._server: asyncio.base_events.Server | None = None
        self._thread: threading.Thread | None = None
        self._tasks: set[asyncio.Task] = set()
        self.refused = 0

    # ------------------------------------------------------------------ lifecycle
    @property
    def port(self) -> int:
        return self._port

    @property
    def cookie(self) -> str:
        return cookie_name(self._port)

    def start(self) -> None:
        """Bind and serve on a thread of its own; raises OSError when the address cannot be bound."""
        ready = threading.Event()
        failure: list[BaseException] = []

        def run() -> None:
            loop = asyncio.new_event_loop()
            self._loop = loop
            try:
                self._server = loop.run_until_complete(
                    asyncio.start_server(self._handle, self.host, self._port, limit=MAX_HEAD_BYTES,
                                         reuse_address=True))
                self._port = self._server.sockets[0].getsockname()[1]
            except BaseException as exc:  # noqa: BLE001 - handed to start()
                failure.append(exc)
                ready.set()
                loop.close()
                return
            ready.set()
            try:
                loop.run_forever()
            finally:
                loop.close()

        self._thread = threading.Thread(target=run, name="labeltool-auth-proxy", daemon=True)
        self._thread.start()
        ready.wait()
        if failure:
            exc = failure[0]
            if isinstance(exc, OSError):
                raise OSError(f"cannot listen on {self.host} port {self._port} ({exc.strerror or exc})") from None
            raise exc

    def stop(self) -> None:
        loop, thread = self._loop, self._thread
        if loop is None or thread is None or not thread.is_alive():
            return

        async def shutdown() -> None:
            if self._server is not None:
                self._server.close()
            tasks = list(self._tasks)
            for t in tasks:
                t.cancel()
            await asyncio.wait(tasks, timeout=2) if tasks else None
            loop.stop()

        asyncio.run_coroutine_threadsafe(shutdown(), loop)
        thread.join(5)

    # ------------------------------------------------------------------ one connection
    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        if task is not None:
            self._tasks.add(task)
        try:
            await self._serve_one(reader, writer)
        except (ConnectionError, asyncio.IncompleteReadError):
            pass
        except asyncio.CancelledError:
            pass
        finally:
            if task is not None:
                self._tasks.discard(task)
            writer.close()

    async def _serve_one(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        peer = writer.get_extra_info("peername")
        client = peer[0] if isinstance(peer, tuple) else str(peer)
        try:
            head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), HEAD_TIMEOUT_S)
        except (asyncio.IncompleteReadError, asyncio.TimeoutError):
            return
        except asyncio.LimitOverrunError:
            await _respond(writer, 400, "request head too large\n")
            return
        lines = head.decode("latin-1").split("\r\n")
        parts = lines[0].split(" ")
        if len(parts) != 3 or not parts[1].startswith("/"):
            await _respond(writer, 400, "malformed request line\n")
            return
        method, target, _version = parts
        headers: dict[str, str] = {}
        for line in lines[1:]:
            if ":" in line:
                k, v = line.split(":", 1)
                k = k.strip().lower()
                headers[k] = f"{headers[k]}; {v.strip()}" if k == "cookie" and k in headers else v.strip()
        url = urlsplit(target)
        try:
            via_query = self._authorise(method, url, headers)
        except _Refused as r:
            self.refused += 1
            # no log injection
            shown = _printable(f"{method[:16]} {url.path[:200]}")
            self._on_refused(f"auth: refused {shown} from {client}: {r.reason} ({r.status})")
            await _respond(writer, r.status, r.body)
            return
        if method != "GET":
            await _respond(writer, 405, "only GET is served\n", {"Allow": "GET"})
            return
        segments = unquote(url.path).replace("\\", "/").split("/")
        if ".." in segments:
            await _respond(writer, 404, "not found\n")
            return
        is_ws = headers.get("upgrade", "").lower() == "websocket"
        if via_query and not is_ws and self._token is not None:
            # Trade the token in the URL for a cookie; the page is then loaded without it.
            rest = urlencode([(k, v) for k, v in parse_qsl(url.query, keep_blank_values=True) if k != "token"])
            secure = "; Secure" if headers.get("x-forwarded-proto", "").lower() == "https" else ""
            await _respond(writer, 303, "", {
                "Location": url.path + (f"?{rest}" if rest else ""),
                "Set-Cookie": f"{self.cookie}={self._token.decode()}; Path=/; HttpOnly; SameSite=Strict{secure}",
                "Referrer-Policy": "no-referrer"})
            return
        await self._pipe(head, reader, writer)

    def _authorise(self, method: str, url, headers: dict[str, str]) -> bool:  # noqa: ANN001
        """Raise _Refused unless the request passes this mode's checks; True when the token came in the query."""
        if self._token is None:
            host = headers.get("host", "").lower()
            if host not in self._local_hosts():
                raise _Refused(403, "Host header names another server (" + _printable(host[:100]) + ")",
                               f"radarlabel: this label tool only answers to http://127.0.0.1:{self._port}/\n")
            via_query = False
        else:
            via_query = self._check_token(url, headers)
        origin = headers.get("origin")
        if headers.get("upgrade", "").lower() == "websocket" and origin is not None:  # browsers always send it
            hosts = {headers.get("host", "").lower()}
            if self._token is not None:  # behind an HTTPS reverse proxy the browser's host is X-Forwarded-Host
                hosts.add(headers.get("x-forwarded-host", "").split(",")[0].strip().lower())
            if urlsplit(origin).netloc.lower() not in hosts - {""}:
                raise _Refused(403, "websocket from another origin (" + _printable(origin[:100]) + ")",
                               "radarlabel: cross-origin websocket refused\n")
        return via_query

    def _local_hosts(self) -> set[str]:
        """The Host headers a browser sends for this loopback server (the port is left out for 80)."""
        names = LOOPBACK_NAMES | {f"[{self.host}]" if ":" in self.host else self.host.lower()}
        hosts = {f"{name}:{self._port}" for name in names}
        return hosts | names if self._port == 80 else hosts

    def _check_token(self, url, headers: dict[str, str]) -> bool:  # noqa: ANN001
        """Raise _Refused unless a valid token came with the request; True when it came in the query."""
        assert self._token is not None
        query = [v for k, v in parse_qsl(url.query, keep_blank_values=True) if k == "token"]
        cookie_val = None
        if "cookie" in headers:
            jar = SimpleCookie()
            try:
                jar.load(headers["cookie"])
            except CookieError:
                jar = SimpleCookie()
            if self.cookie in jar:
                cookie_val = jar[self.cookie].value
        if not query and cookie_val is None:
            raise _Refused(401, "no access token", "radarlabel: this label tool needs an access token; open the "
                           "URL that `radarlabel serve --public` printed (it ends in ?token=...)\n")
        given = query[0] if query else cookie_val
        assert given is not None   # refused above when neither came
        if not hmac.compare_digest(given.encode("utf-8", "replace"), self._token):
            raise _Refused(403, "wrong access token", "radarlabel: wrong access token\n")
        return bool(query)

    async def _pipe(self, head: bytes, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            b_reader, b_writer = await asyncio.open_connection(*self.backend)
        except OSError:
            await _respond(writer, 502, "radarlabel: the label tool behind this proxy is not answering\n")
            return
        b_writer.write(head)

        async def copy(src: asyncio.StreamReader, dst: asyncio.StreamWriter) -> None:
            try:
                while True:
                    chunk = await src.read(PIPE_CHUNK)
                    if not chunk:
                        break
                    dst.write(chunk)
                    await dst.drain()
                if dst.can_write_eof():
                    dst.write_eof()   # pass the half-close on; the other side ends the exchange
            except (ConnectionError, OSError):
                dst.close()           # a reset on one side tears the other down too

        up = asyncio.ensure_future(copy(reader, b_writer))
        down = asyncio.ensure_future(copy(b_reader, writer))
        try:
            # The backend's side ends the exchange (viser closes after each HTTP response and at the
            # end of a websocket); a client that only half-closes still gets the whole answer.
            await down
        finally:
            up.cancel()
            down.cancel()
            b_writer.close()


async def _respond(writer: asyncio.StreamWriter, status: int, body: str, extra: dict[str, str] | None = None) -> None:
    data = body.encode()
    head = [f"HTTP/1.1 {status} {_STATUS_TEXT.get(status, 'Error')}",
            "Content-Type: text/plain; charset=utf-8", f"Content-Length: {len(data)}", "Connection: close",
            "Cache-Control: no-store", "X-Content-Type-Options: nosniff"]
    head += [f"{k}: {v}" for k, v in (extra or {}).items()]
    writer.write(("\r\n".join(head) + "\r\n\r\n").encode("latin-1") + data)
    try:
        await writer.drain()
    except ConnectionError:
        pass


def _printable(text: str) -> str:
    """`text` with anything unprintable replaced, for the log (no log injection)."""
    return "".join(c if c.isprintable() else "?" for c in text)
