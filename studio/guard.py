"""Who may talk to the studio: a Host allow-list and same-origin writes.

Binding to 127.0.0.1 keeps other machines out, but not other web pages: a page the user
opens elsewhere can make their browser send requests to it.

- **DNS rebinding.** A foreign name made to resolve to 127.0.0.1 arrives with its own
  `Host` header. Only the bound host, `localhost`, `127.0.0.1` and `[::1]` (with the
  port) are served, plus what `--allow-host` adds; anything else gets 400.
- **Cross-site requests (CSRF).** A form or `fetch` from another origin carries that
  origin. A state-changing request (any method but GET, HEAD and OPTIONS, multipart
  uploads included) is refused with 403 when its `Origin`, or else its `Referer`, is
  not the studio's own, or when the browser marks it `Sec-Fetch-Site: cross-site`. A
  request with none of them comes from a non-browser client (curl, a script) and passes.

- **Other accounts on a shared machine.** 127.0.0.1 is reachable by every local user,
  and a client with no browser sends no Origin. So, as Jupyter does, each launch makes a
  random token, and the URL it prints carries it (`/?token=...`). Opening that URL sets
  the token as a `SameSite=Strict`, HttpOnly cookie, which the browser then sends with
  every request of the page (API calls, audio, downloads) and never with another site's
  request; a non-browser client sends it as the `X-Cantabile-Token` header. Without it,
  the API answers 401 and the page says where to find the URL.

An ASGI middleware, so it sees every request, whatever route or error path follows.
"""

import hmac
import json
from http.cookies import SimpleCookie
from typing import Iterable, Optional
from urllib.parse import parse_qs, urlsplit

LOCAL_NAMES = ("localhost", "127.0.0.1", "[::1]")
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
COOKIE = "cantabile_token"
HEADER = "x-cantabile-token"
NO_TOKEN_PAGE = (b"<!doctype html><title>Cantabile Studio</title><p>This studio needs the address that "
                 b"<code>cantabile-studio</code> printed when it started (it ends in <code>?token=...</code>). "
                 b"Open that one.</p>")


def host_name(host: str) -> str:
    """How a bound address appears in a Host header (IPv6 in brackets)."""
    return f"[{host}]" if ":" in host and not host.startswith("[") else host


def allowed_hosts(bound: str, port: int, extra: Iterable[str] = ()) -> frozenset:
    """Host header values the studio answers: every allowed name with the port (and
    without it, where the port is HTTP's default)."""
    names = {host_name(bound).lower(), *LOCAL_NAMES, *(host_name(n).lower() for n in extra)}
    hosts = {f"{name}:{port}" for name in names}
    if port == 80:
        hosts |= names
    return frozenset(hosts)


class Guard:
    def __init__(self, app, hosts: Iterable[str], token: Optional[str] = None):
        self.app = app
        self.hosts = frozenset(h.lower() for h in hosts)
        self.origins = frozenset(f"http://{h}" for h in self.hosts)
        self.token = token  # None: no token (tests and benchmarks that build the app in-process)

    async def __call__(self, scope, receive, send):
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope["headers"]}
        problem = self.refusal(scope.get("method", "GET"), headers)
        set_cookie = None
        if problem is None and self.token is not None:
            problem, set_cookie = self._check_token(scope, headers)
        if problem is None:
            if set_cookie is None:
                return await self.app(scope, receive, send)

            async def send_with_cookie(message):
                if message["type"] == "http.response.start":
                    message = {**message, "headers": [*message.get("headers", []), (b"set-cookie", set_cookie)]}
                await send(message)

            return await self.app(scope, receive, send_with_cookie)
        status, message = problem
        if scope["type"] == "websocket":
            return await send({"type": "websocket.close", "code": 1008})
        if status == 401 and scope.get("path") == "/":
            body, kind = NO_TOKEN_PAGE, b"text/html; charset=utf-8"
        else:
            body, kind = json.dumps({"error": message}).encode(), b"application/json"
        await send({"type": "http.response.start", "status": status,
                    "headers": [(b"content-type", kind), (b"content-length", str(len(body)).encode())]})
        await send({"type": "http.response.body", "body": body})

    def _check_token(self, scope, headers: dict):
        """(problem, cookie to set): the token from the header, the cookie, or (on the page
        itself) the query string, compared in constant time."""
        offered = headers.get(HEADER)
        if offered is None and "cookie" in headers:
            morsel = SimpleCookie(headers["cookie"]).get(COOKIE)
            offered = morsel.value if morsel else None
        from_query = None
        if offered is None and scope.get("path") == "/":
            from_query = parse_qs(scope.get("query_string", b"").decode("latin-1")).get("token", [None])[0]
            offered = from_query
        if offered is None or not hmac.compare_digest(offered.encode(), self.token.encode()):
            return (401, "this studio needs its token: open the address cantabile-studio printed "
                         "(it ends in ?token=...), or send it as the X-Cantabile-Token header"), None
        if from_query is not None:
            return None, f"{COOKIE}={self.token}; Path=/; HttpOnly; SameSite=Strict".encode()
        return None, None

    def refusal(self, method: str, headers: dict) -> Optional[tuple]:
        """(status, message) when a request must be refused; None when it may pass."""
        host = headers.get("host", "").lower()
        if host not in self.hosts:
            return 400, (f"Host {host!r} is not served here; allowed: {', '.join(sorted(self.hosts))} "
                         "(cantabile-studio --allow-host NAME adds a name)")
        if method in SAFE_METHODS:
            return None
        origin = headers.get("origin")
        if origin is None and headers.get("referer"):
            parts = urlsplit(headers["referer"])
            origin = f"{parts.scheme}://{parts.netloc}"
        if origin is not None and origin.lower() not in self.origins:
            return 403, f"a {method} from {origin!r} is refused: the studio accepts changes only from its own page"
        if headers.get("sec-fetch-site") == "cross-site":
            return 403, f"a cross-site {method} is refused: the studio accepts changes only from its own page"
        return None
