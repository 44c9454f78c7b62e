"""The operator token and browser sessions: `Authorization: Bearer TOKEN`, or `/?token=TOKEN` once for a cookie."""
from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import time
from pathlib import Path
from typing import Optional

from aiohttp import web

ENV_TOKEN = "WAYFAST_GATEWAY_TOKEN"
COOKIE = "wayfast_session"
CLIENT = web.RequestKey("client", str)  # who sent a request, for the command log


def resolve_token(setting: Optional[str], token_file: str) -> tuple[str, bool]:
    """(token, generated): the setting, else $WAYFAST_GATEWAY_TOKEN, else the stored one, else a new one."""
    if setting:
        return setting, False
    env = os.environ.get(ENV_TOKEN)
    if env:
        return env, False
    path = Path(token_file).expanduser()
    if path.is_file():
        stored = path.read_text().strip()
        if stored:
            return stored, False
    token = secrets.token_urlsafe(24)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(token + "\n")
    return token, True


class Auth:
    """Checks the token, and issues session cookies signed with it.

    A cookie is "expiry.nonce.signature", the signature an HMAC of the rest under the token, so
    a gateway restarted with the same token still knows its browsers, and changing the token
    logs every browser out.
    """

    def __init__(self, token: str, session_ttl_s: float):
        self._token = token.encode()
        self._ttl = session_ttl_s

    def _token_ok(self, candidate: Optional[str]) -> bool:
        return bool(candidate) and hmac.compare_digest(candidate.encode(), self._token)

    def _sign(self, text: str) -> str:
        return hmac.new(self._token, text.encode(), hashlib.sha256).hexdigest()

    def new_session(self) -> str:
        body = f"{int(time.time() + self._ttl)}.{secrets.token_urlsafe(12)}"
        return f"{body}.{self._sign(body)}"

    def _session_ok(self, cookie: Optional[str]) -> bool:
        body, _, signature = (cookie or "").rpartition(".")
        if not body or not hmac.compare_digest(signature.encode(), self._sign(body).encode()):
            return False
        expiry = body.partition(".")[0]
        return expiry.isdigit() and int(expiry) > time.time()

    @web.middleware
    async def middleware(self, request: web.Request, handler):
        header = request.headers.get("Authorization", "")
        if header.startswith("Bearer ") and self._token_ok(header[len("Bearer "):].strip()):
            request[CLIENT] = f"{request.remote} (bearer)"
            return await handler(request)
        if "token" in request.query:
            if not self._token_ok(request.query["token"]):
                return _unauthorized("wrong token")
            # Trade the token for a cookie, and drop it from the address bar.
            query = {k: v for k, v in request.query.items() if k != "token"}
            response = web.HTTPFound(request.rel_url.with_query(query))
            response.set_cookie(COOKIE, self.new_session(), httponly=True, samesite="Strict",
                                max_age=int(self._ttl), path="/")
            raise response
        cookie = request.cookies.get(COOKIE)
        if self._session_ok(cookie):
            request[CLIENT] = f"{request.remote} (browser {cookie.split('.')[1][:6]})"
            return await handler(request)
        return _unauthorized("operator token required: Authorization: Bearer TOKEN, or open /?token=TOKEN")


def _unauthorized(reason: str) -> web.Response:
    return web.Response(status=401, text=f"401 unauthorized: {reason}\n",
                        headers={"WWW-Authenticate": 'Bearer realm="wayfast"'})
