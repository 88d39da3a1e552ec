"""Bearer-token authentication of every request, as ASGI middleware."""
from __future__ import annotations

import secrets
from urllib.parse import unquote_to_bytes

from fastapi.responses import HTMLResponse, JSONResponse

TOKEN_COOKIE = "illumgrid_token"
_REFUSAL = "missing or wrong bearer token (Authorization: Bearer ...)"
# What a browser opening a page without the token sees: the refusal, and a form that opens the
# same page again with ?token=. Self-contained, since every other file needs the token too.
_TOKEN_PAGE = f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>illumgrid: access token needed</title>
<style>body{{font:15px/1.4 system-ui,sans-serif;background:#101012;color:#ddd;max-width:36em;margin:4em auto;padding:0 1em}}
input,button{{font:inherit;padding:.3em .5em}}</style></head>
<body><h1>This illumgrid server needs an access token</h1>
<p id="auth-message" role="alert">The server answered 401: {_REFUSAL}. Enter the token its
operator set (ILLUMGRID_TOKEN) as the access token, or open the page with <code>?token=...</code>.</p>
<form method="get"><label>Access token <input name="token" type="password" required
autocomplete="current-password"></label> <button type="submit">Open</button></form></body></html>
"""


class BearerTokenGuard:
    """ASGI middleware: refuse every request (static files and /openapi.json too) without the token.

    The token comes as `Authorization: Bearer <token>`, or for a page opened in a browser as
    `?token=<token>`; an answer to the latter sets an HttpOnly same-site cookie so the page's own
    requests (module scripts, styles, workers) carry it too. A browser opening a page without it
    gets the 401 as a small HTML page with a token form instead of JSON. Middleware rather than a FastAPI
    security dependency, since a dependency guards neither the mounted static files nor the
    OpenAPI and docs pages.
    """

    def __init__(self, app, token: str):
        self.app = app
        self.expected = f"Bearer {token}".encode()
        self.token = token.encode()

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        how = self._authorised_by(scope)
        if how is None:
            headers = {"WWW-Authenticate": "Bearer"}
            response = (HTMLResponse(_TOKEN_PAGE, status_code=401, headers=headers) if _is_page_visit(scope)
                        else JSONResponse({"detail": _REFUSAL}, status_code=401, headers=headers))
            return await response(scope, receive, send)
        if how != "query":
            return await self.app(scope, receive, send)

        async def send_with_cookie(message):
            if message["type"] == "http.response.start":
                cookie = (f"{TOKEN_COOKIE}={self.token.decode()}; Path=/; HttpOnly; SameSite=Strict")
                message = dict(message, headers=[*message.get("headers", []),
                                                  (b"set-cookie", cookie.encode())])
            await send(message)

        await self.app(scope, receive, send_with_cookie)

    def _authorised_by(self, scope) -> str | None:
        for name, value in scope.get("headers", ()):
            if name == b"authorization" and secrets.compare_digest(value, self.expected):
                return "header"
            if name == b"cookie":
                for item in value.split(b";"):
                    key, _, v = item.strip().partition(b"=")
                    if key == TOKEN_COOKIE.encode() and secrets.compare_digest(v, self.token):
                        return "cookie"
        for pair in scope.get("query_string", b"").split(b"&"):
            key, _, value = pair.partition(b"=")
            if key == b"token" and secrets.compare_digest(unquote_to_bytes(value), self.token):
                return "query"
        return None


def _is_page_visit(scope) -> bool:
    """A browser navigating to a page (GET asking for HTML), rather than a script or client call."""
    if scope.get("method") != "GET":
        return False
    accept = next((v for k, v in scope.get("headers", ()) if k == b"accept"), b"")
    return b"text/html" in accept.lower()
