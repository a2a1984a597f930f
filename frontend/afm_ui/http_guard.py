"""The UI's HTTP and WebSocket front door: Host allow-list, Origin check, frame protection, login links.

viser serves the page and its WebSocket from one ``websockets`` server and
offers no hook of its own for either. The hook that exists is the
``process_request`` / ``process_response`` pair of
``websockets.asyncio.server.serve``, which viser calls on its own thread
(``viser/infra/_infra.py``, ``_background_worker``: ``start_server`` passes
its file server as ``process_request`` and no ``process_response``). So
:func:`guarded_serve` replaces ``websockets.asyncio.server.serve`` only
while a ``ViserServer`` is being built (its constructor returns once the
socket is bound, so every call happens in that window), and wraps the two
hooks; nothing else of viser is touched. This module is the only place
that knows about it.

What the guard does, for every request (page, assets, WebSocket handshake):

* ``Host`` must name this UI (:class:`Guard` ``allowed``): else 421. A DNS
  rebinding page (``evil.example`` resolving to 127.0.0.1) sends its own
  name and is refused.
* A WebSocket handshake must come with an ``Origin`` of this UI: else 403.
  Without this any web page the operator visits could open the UI's socket
  and click its buttons (browsers send cookies and reach 127.0.0.1).
* Every response says ``X-Frame-Options: DENY`` and
  ``Content-Security-Policy: frame-ancestors 'none'``: no page can frame
  the UI and trick clicks into it.
* ``GET /?login=<nonce>`` redeems a one-time login link
  (:class:`LoginLinks`): the nonce is spent and the browser gets a
  short-lived ``HttpOnly`` cookie carrying a one-time binding, then is sent
  to ``/``. The tab whose WebSocket handshake presents that binding first is
  logged in (:meth:`Guard.binding_of`).

viser's browser client opens its WebSocket at the page's URL without the
query string (``client/src/App.tsx``, ``getDefaultServerFromUrl``), and the
Python side sees no page URL at all (``ClientHandle`` has no request), so
the query cannot reach a tab directly: the cookie carries it into the
handshake, which :func:`handshake_request` reads.
"""

from __future__ import annotations

import contextlib
import http
import http.cookies
import logging
import secrets
import socket
import threading
import time
from collections.abc import Iterable, Iterator
from urllib.parse import parse_qs, urlsplit

import websockets.asyncio.server
from websockets.http11 import Request, Response

log = logging.getLogger(__name__)

SECURITY_HEADERS = {
    "X-Frame-Options": "DENY",
    "Content-Security-Policy": "frame-ancestors 'none'",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
}
LOOPBACK_NAMES = ("localhost", "127.0.0.1", "[::1]")
_PATCH_LOCK = threading.Lock()
_ANY = ("0.0.0.0", "::", "")


def _split_host(value: str) -> tuple[str, int | None]:
    """``host[:port]`` (``[v6]:port`` too) lower-cased, without a trailing dot.

    >>> _split_host("LocalHost.:8080"), _split_host("[::1]:80"), _split_host("lab")
    (('localhost', 8080), ('[::1]', 80), ('lab', None))
    """
    value = value.strip().lower()
    host, port = value, None
    if value.startswith("["):
        end = value.find("]")
        host, rest = value[: end + 1], value[end + 1 :]
        if rest.startswith(":") and rest[1:].isdigit():
            port = int(rest[1:])
    elif value.count(":") == 1:
        name, _, p = value.partition(":")
        if p.isdigit():
            host, port = name, int(p)
    elif ":" in value:  # a bare IPv6 address
        host = f"[{value}]"
    return host.rstrip("."), port


def default_allowed_hosts(host: str, port: int, extra: Iterable[str] = ()) -> frozenset[tuple[str, int]]:
    """The ``(name, port)`` pairs a browser may use for this UI.

    The loopback names always; the address the UI listens on; on every
    interface (``0.0.0.0``) this machine's name and its addresses; then
    ``extra`` (``name`` for this port, or ``name:port``, e.g. a reverse proxy).

    >>> sorted(default_allowed_hosts("127.0.0.1", 8080, ["lab.example", "proxy:443"]))[:3]
    [('127.0.0.1', 8080), ('[::1]', 8080), ('lab.example', 8080)]
    """
    names = set(LOOPBACK_NAMES)
    if host in _ANY:
        with contextlib.suppress(OSError):
            me = socket.gethostname()
            names.add(me.lower())
            for *_, addr in socket.getaddrinfo(me, None):
                ip = str(addr[0])
                names.add(f"[{ip}]" if ":" in ip else ip)
    else:
        bare_v6 = ":" in host and not host.startswith("[")
        names.add(f"[{host.lower()}]" if bare_v6 else _split_host(host)[0])
    allowed = {(n, port) for n in names}
    for item in extra:
        name, p = _split_host(item)
        if name:
            allowed.add((name, p if p is not None else port))
    return frozenset(allowed)


class LoginLinks:
    """One-time login nonces, and the one-time bindings a redeemed nonce becomes.

    Thread-safe: nonces are redeemed on viser's server thread, bindings
    claimed from connect callbacks (viser's thread pool).
    """

    def __init__(self, nonce_ttl_s: float = 1800.0, binding_ttl_s: float = 60.0, clock=time.monotonic):
        self._nonces: dict[str, float] = {}
        self._bindings: dict[str, float] = {}
        self._lock = threading.Lock()
        self.nonce_ttl_s, self.binding_ttl_s, self._clock = nonce_ttl_s, binding_ttl_s, clock

    def issue(self) -> str:
        nonce = secrets.token_urlsafe(24)
        with self._lock:
            self._nonces[nonce] = self._clock() + self.nonce_ttl_s
        return nonce

    def redeem(self, nonce: str) -> str | None:
        """Spend ``nonce``; a fresh binding if it was valid, None if unknown, spent or expired."""
        with self._lock:
            expires = self._nonces.pop(nonce, None)
            if expires is None or expires < self._clock():
                return None
            binding = secrets.token_urlsafe(24)
            self._bindings[binding] = self._clock() + self.binding_ttl_s
            return binding

    def claim(self, binding: str) -> bool:
        """True once for a valid binding (the first tab presenting it), then never again."""
        with self._lock:
            expires = self._bindings.pop(binding, None)
            return expires is not None and expires >= self._clock()


class Guard:
    """The request checks of one UI server; see the module docstring.

    Parameters
    ----------
    allowed : set of (name, port)
        What ``Host`` (and a WebSocket's ``Origin``) may name.
    port : int
        The UI's port: names the login cookie (cookies ignore ports, and
        two UIs on one machine must not read each other's).
    links : LoginLinks, optional
        Without it ``?login=`` is ignored (the page is served as usual).
    """

    def __init__(self, allowed: frozenset[tuple[str, int]], port: int, links: LoginLinks | None = None):
        self.allowed = allowed
        self.links = links
        self.cookie = f"afm_ui_login_{port}"
        self.hooked = False  # set once viser's server took our hooks

    # --- checks ---
    def host_ok(self, value: str | None) -> bool:
        if not value:
            return False
        name, port = _split_host(value)
        if port is None:  # the scheme's default port: 80, or 443 behind an https proxy
            return (name, 80) in self.allowed or (name, 443) in self.allowed
        return (name, port) in self.allowed

    def origin_ok(self, value: str | None) -> bool:
        if not value or value == "null":
            return False
        parts = urlsplit(value)
        if parts.scheme not in ("http", "https") or not parts.netloc:
            return False
        name, port = _split_host(parts.netloc)
        return (name, port if port is not None else (443 if parts.scheme == "https" else 80)) in self.allowed

    # --- the websockets hooks ---
    def process_request(self, connection, request: Request, inner) -> Response | None:
        if not self.host_ok(request.headers.get("Host")):
            log.warning("refused a request for host %r", request.headers.get("Host"))
            return connection.respond(http.HTTPStatus.MISDIRECTED_REQUEST, "Unknown host: this UI does not serve it.\n")
        if request.headers.get("Upgrade", "").lower() == "websocket":
            if not self.origin_ok(request.headers.get("Origin")):
                log.warning("refused a WebSocket from origin %r", request.headers.get("Origin"))
                return connection.respond(http.HTTPStatus.FORBIDDEN, "Cross-origin WebSocket refused.\n")
            return None
        query = parse_qs(urlsplit(request.path).query)
        if "login" in query and self.links is not None:
            return self._login_redirect(connection, query["login"][0])
        return inner(connection, request) if inner is not None else None

    def _login_redirect(self, connection, nonce: str) -> Response:
        binding = self.links.redeem(nonce) if self.links is not None else None
        response = connection.respond(http.HTTPStatus.SEE_OTHER, "")
        response.headers["Location"] = "/"  # the nonce leaves the address bar and the history
        response.headers["Cache-Control"] = "no-store"
        value = binding if binding is not None else "used"
        ttl = int(self.links.binding_ttl_s) if binding is not None else 30
        response.headers["Set-Cookie"] = f"{self.cookie}={value}; Max-Age={ttl}; Path=/; HttpOnly; SameSite=Strict"
        return response

    def process_response(self, connection, request: Request, response: Response) -> None:
        for name, value in SECURITY_HEADERS.items():
            response.headers[name] = value
        return None

    # --- a tab ---
    def binding_of(self, request: Request | None) -> str | None:
        """The login binding a tab's handshake carried: the binding, ``"used"`` (a spent link) or None."""
        if request is None:
            return None
        jar = http.cookies.SimpleCookie()
        for raw in request.headers.get_all("Cookie"):
            with contextlib.suppress(http.cookies.CookieError):
                jar.load(raw)
        morsel = jar.get(self.cookie)
        return morsel.value if morsel is not None else None


@contextlib.contextmanager
def guarded_serve(guard: Guard) -> Iterator[None]:
    """While this is open, a ``websockets.asyncio.server.serve`` call goes through ``guard``'s hooks.

    Open it around ``viser.ViserServer(...)`` only (see the module
    docstring); afterwards check ``guard.hooked``: if viser ever stops
    calling ``serve`` this way, the UI must refuse to start rather than run
    unguarded.
    """
    _PATCH_LOCK.acquire()  # one ViserServer built at a time: the replaced function is process-wide
    original = websockets.asyncio.server.serve

    def serve(*args, **kwargs):
        inner = kwargs.get("process_request")
        inner_response = kwargs.get("process_response")  # viser passes none today; kept if it ever does

        def process_response(connection, request, response):
            guard.process_response(connection, request, response)
            return inner_response(connection, request, response) if inner_response is not None else None

        kwargs["process_request"] = lambda connection, request: guard.process_request(connection, request, inner)
        kwargs["process_response"] = process_response
        guard.hooked = True
        return original(*args, **kwargs)

    websockets.asyncio.server.serve = serve  # type: ignore[assignment]
    try:
        yield
    finally:
        websockets.asyncio.server.serve = original  # type: ignore[assignment]
        _PATCH_LOCK.release()


def handshake_request(server, client_id: int) -> Request | None:
    """The HTTP request that opened a tab's WebSocket (its Cookie header), or None.

    viser keeps the live ``websockets`` connection of each client in the
    private ``WebsockServer._live_connections`` (``viser/infra/_infra.py``,
    set before any connect callback runs and kept while the tab is
    connected); there is no public accessor. None if that ever changes:
    login links then stop working and the login box still does.
    """
    try:
        connection = server._websock_server._live_connections.get(client_id)
    except AttributeError:
        log.warning("viser no longer exposes its connections: one-time login links are off")
        return None
    return getattr(connection, "request", None)
