"""Bearer-token authentication of every request, as ASGI middleware."""
from __future__ import annotations

import secrets
from urllib.parse import unquote_to_bytes

from fastapi.responses import JSONResponse

TOKEN_COOKIE = "illumgrid_token"


class BearerTokenGuard:
    """ASGI middleware: refuse every request (static files and /openapi.json too) without the token.

    The token comes as `Authorization: Bearer <token>`, or for a page opened in a browser as
    `?token=<token>`; an answer to the latter sets an HttpOnly same-site cookie so the page's own
    requests (module scripts, styles, workers) carry it too. Middleware rather than a FastAPI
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
            response = JSONResponse(
                {"detail": "missing or wrong bearer token (Authorization: Bearer ...)"},
                status_code=401, headers={"WWW-Authenticate": "Bearer"})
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
