"""Write protection of the page: the token file and the same-origin check.

The token is a random secret in a file under the state directory (mode 0600, created on the first
start with writes enabled and logged once, so whoever can read the journal or the file can write).
The page never receives it from the server: the installer pastes it once, the browser keeps it in
the tab's sessionStorage and sends it as the X-Gatewayd-Token header. A custom header already makes
a cross-site write need a CORS preflight, which this server never grants; the Origin/Referer check
against Host refuses a cross-site form post or fetch on top of that (CSRF).
"""

from __future__ import annotations

import contextlib
import hmac
import os
import secrets
from collections.abc import Iterable, Mapping
from pathlib import Path
from urllib.parse import urlsplit

TOKEN_BYTES = 24  # 192 bits, URL-safe base64: 32 characters


def token_path(state_dir: str, token_file: str) -> Path:
    p = Path(token_file)
    return p if p.is_absolute() else Path(state_dir) / p


def load_or_create_token(path: Path) -> tuple[str, bool]:
    """(token, created). Creates the file with mode 0600 if it is missing; OSError names the file."""
    try:
        text = path.read_text(encoding="utf-8").strip()
    except FileNotFoundError:
        text = ""
    if text:
        return text, False
    token = secrets.token_urlsafe(TOKEN_BYTES)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, 0o600)
    try:
        os.write(fd, (token + "\n").encode())
        os.fsync(fd)
    finally:
        os.close(fd)
    with contextlib.suppress(OSError):
        os.chmod(path, 0o600)  # an existing empty file keeps its mode otherwise
    return token, True


def token_ok(expected: str | None, given: str | None) -> bool:
    """Constant-time comparison; no token configured means no write is accepted."""
    if not expected or not given:
        return False
    return hmac.compare_digest(expected.encode(), given.strip().encode())


def same_origin(headers: Mapping[str, str], allowed: Iterable[str] = ()) -> tuple[bool, str]:
    """(ok, why): Origin (or, without it, Referer) must name the host the request was sent to.

    Neither header present is accepted: browsers send Origin on every POST, so such a request is
    a non-browser client (curl, a script), which CSRF does not concern; it still needs the token.
    """
    host = (headers.get("Host") or "").strip().lower()
    extra = {a.rstrip("/").lower() for a in allowed}
    origin = headers.get("Origin")
    if origin is not None:
        o = origin.strip().rstrip("/").lower()
        if o in extra:
            return True, ""
        if o == "null" or urlsplit(o).netloc != host:
            return False, f"cross-origin request refused (Origin {origin!r}, Host {host!r})"
        return True, ""
    referer = headers.get("Referer")
    if referer is not None:
        parts = urlsplit(referer.strip())
        if f"{parts.scheme}://{parts.netloc}".lower() in extra or parts.netloc.lower() == host:
            return True, ""
        return False, f"cross-origin request refused (Referer {referer!r}, Host {host!r})"
    return True, ""
