"""What keeps the dashboard safe to serve: a Host allowlist, security headers on every response, and a bound on
the heavy requests running at once.

- The Host allowlist: a page on another site can point a DNS name at 127.0.0.1 (DNS rebinding) and read a
  dashboard that answers any ``Host``; this one answers only the loopback names and the names it is told
  (``platform serve --host`` and ``--allowed-host``), every other ``Host`` gets a 400.
- The headers: no sniffing, no framing, no referrer, and a Content-Security-Policy that lets a page load
  scripts, data and images from the dashboard itself only (the pages have no inline script).
- :class:`HeavyGate`: the CSV downloads and the tables are the requests that cost a database scan; at most
  ``limit`` run at once, the next gets a 503 with ``Retry-After`` at once rather than queueing behind them (an
  ``<img>`` tag on any page could otherwise fire them in a loop).
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable, Iterable, Iterator
from typing import Any

from fastapi import HTTPException
from starlette.datastructures import MutableHeaders
from starlette.responses import PlainTextResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send

#: The names of this host that no other site can own: always allowed.
LOOPBACK = ("localhost", "127.0.0.1", "::1")
#: Addresses that mean "every interface": bound, but no name a browser sends.
WILDCARDS = ("0.0.0.0", "::", "")
#: The Content-Security-Policy of every response: everything from the dashboard itself, no inline script.
#: Inline styles are allowed because Plotly.js sets style attributes on the elements it draws (styles run no
#: code; scripts stay 'self' only).
CSP = ("default-src 'self'; script-src 'self'; style-src 'self' 'unsafe-inline'; img-src 'self' data: blob:; "
       "connect-src 'self'; font-src 'self'; object-src 'none'; base-uri 'none'; form-action 'self'; "
       "frame-ancestors 'none'")
SECURITY_HEADERS = {"x-content-type-options": "nosniff", "x-frame-options": "DENY",
                    "referrer-policy": "no-referrer", "content-security-policy": CSP}
#: Heavy requests (CSV downloads, tables) served at once; more get a 503.
HEAVY_LIMIT = 4
#: Seconds a client is told to wait after a 503.
RETRY_AFTER = 2
#: Studies' tables kept, by study and version cursor.
TABLES_CACHE_SIZE = 32


def host_name(host: str) -> str:
    """The name part of a ``Host`` header or an allowed host, lower case: the port and IPv6 brackets dropped."""
    h = host.strip().lower()
    if h.startswith("["):
        end = h.find("]")
        return h[1:end] if end > 0 else ""
    return h.rsplit(":", 1)[0] if h.count(":") == 1 else h  # one colon: name:port; more: a bare IPv6 address


def allowed_names(hosts: Iterable[str]) -> frozenset[str]:
    """The host names a dashboard answers: the loopback names and ``hosts`` (wildcard addresses dropped)."""
    return frozenset(LOOPBACK) | {n for n in map(host_name, hosts) if n not in WILDCARDS}


def is_loopback(host: str) -> bool:
    """Whether binding ``host`` serves this machine only."""
    name = host_name(host)
    return name in LOOPBACK or name.startswith("127.")


class Guard:
    """ASGI middleware: a 400 for a ``Host`` outside the allowlist, the security headers on every response.

    Plain ASGI rather than Starlette's ``BaseHTTPMiddleware``, so streamed CSVs stay streamed; and its own Host
    parsing rather than ``TrustedHostMiddleware``'s, which reads ``[::1]:8000`` as the host ``[``.
    """

    def __init__(self, app: ASGIApp, allowed_hosts: Iterable[str] = ()) -> None:
        self.app, self.allowed = app, allowed_names(allowed_hosts)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        """Check the Host, then pass the request on with the headers added to its response."""
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        host = next((v.decode("latin-1") for k, v in scope["headers"] if k == b"host"), "")
        if host_name(host) not in self.allowed:
            await PlainTextResponse("Invalid host header", 400, headers=SECURITY_HEADERS)(scope, receive, send)
            return

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = MutableHeaders(scope=message)
                for k, v in SECURITY_HEADERS.items():
                    if k not in headers:
                        headers[k] = v
            await send(message)

        await self.app(scope, receive, send_with_headers)


class HeavyGate:
    """At most ``limit`` heavy requests at once; one more is refused at once (a 503 with Retry-After)."""

    def __init__(self, limit: int = HEAVY_LIMIT) -> None:
        self.limit, self.slots = limit, threading.BoundedSemaphore(limit)

    def hold(self) -> Iterator[None]:
        """A slot for one request, as a FastAPI dependency: released when the response is done (streamed or not)."""
        if not self.slots.acquire(blocking=False):
            raise HTTPException(503, f"busy: {self.limit} heavy requests are running, retry in {RETRY_AFTER} s",
                                headers={"Retry-After": str(RETRY_AFTER)})
        try:
            yield
        finally:
            self.slots.release()


class VersionCache:
    """A small LRU of computed values by key (a study and its version cursor), safe across threads."""

    def __init__(self, size: int = TABLES_CACHE_SIZE) -> None:
        self.size, self.items, self.lock = size, OrderedDict[Hashable, Any](), threading.Lock()

    def get(self, key: Hashable, compute: Callable[[], Any]) -> Any:
        """The value of ``key``, computed (outside the lock) when it is not held."""
        with self.lock:
            if key in self.items:
                self.items.move_to_end(key)
                return self.items[key]
        value = compute()
        with self.lock:
            self.items[key] = value
            while len(self.items) > self.size:
                self.items.popitem(last=False)
        return value
