"""Who may ask what: scene ids that are names (never paths) and per-scene bearer tokens.

A scene id is a plain name (:data:`SCENE_ID`): letters, digits, ``_ . -``, starting with a
letter or digit, so it can never climb out of a folder; on the server it is only ever a key of
the scenes loaded at start, never joined to a path. Tokens come from a JSON file
``{scene id: token}``; a request's ``Authorization: Bearer <token>`` is compared with every
token by :func:`hmac.compare_digest` (the time taken does not tell how much of a token was
right). Tokens are never logged, echoed or put in an error message.
"""

from __future__ import annotations

import hmac
import json
import re
from dataclasses import dataclass, field
from pathlib import Path

from gsffs.errors import InputError

SCENE_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,127}")
MIN_TOKEN_CHARS = 16
_TOKEN = re.compile(r"[\x21-\x7e]+")  # printable ASCII, no spaces (an HTTP header value)


def is_scene_id(text: object) -> bool:
    """Whether ``text`` is a valid scene id (a name, never a path)."""
    return isinstance(text, str) and SCENE_ID.fullmatch(text) is not None


def check_scene_id(text: str, path: str | Path | None = None) -> str:
    """``text`` if it is a scene id, else an InputError naming ``path``."""
    if not is_scene_id(text):
        raise InputError(
            f"{text!r} is not a scene id: 1-128 letters, digits, '_', '.' or '-', starting "
            "with a letter or digit",
            path,
        )
    return text


@dataclass(frozen=True)
class Denied:
    """Why a request was refused: 401 (no or unknown token) or 403 (another scene's)."""

    status: int
    problem: str


@dataclass(frozen=True)
class Tokens:
    """The bearer token of each scene (``repr`` never shows them)."""

    by_scene: dict[str, str] = field(repr=False)

    @classmethod
    def load(cls, path: str | Path, scenes: list[str]) -> Tokens:
        """Read a tokens file: a JSON object {scene id: token}, one for each of ``scenes`` and
        none for another (a typo would otherwise leave a scene unreachable, silently)."""
        path = Path(path)
        if not path.is_file():
            raise InputError("tokens file not found", path)
        try:
            data = json.loads(path.read_text())
        except (ValueError, UnicodeDecodeError) as exc:
            raise InputError(f"not a JSON file ({exc})", path) from None
        if not isinstance(data, dict):
            raise InputError("a tokens file is a JSON object {scene id: token}", path)
        for scene, token in data.items():
            check_scene_id(scene, path)
            if not isinstance(token, str) or not _TOKEN.fullmatch(token):
                raise InputError(
                    f"the token of scene {scene!r} must be a string of printable ASCII "
                    "characters without spaces",
                    path,
                )
            if len(token) < MIN_TOKEN_CHARS:
                raise InputError(
                    f"the token of scene {scene!r} is shorter than {MIN_TOKEN_CHARS} characters "
                    "(make one with: python -c 'import secrets; print(secrets.token_urlsafe())')",
                    path,
                )
        missing = sorted(set(scenes) - set(data))
        if missing:
            raise InputError(f"no token for scenes {missing}", path)
        unknown = sorted(set(data) - set(scenes))
        if unknown:
            raise InputError(f"tokens for scenes that are not served: {unknown}", path)
        return cls(dict(data))

    def scenes_of(self, authorization: str | None) -> set[str] | Denied:
        """The scenes an ``Authorization`` header's bearer token opens, or why not (401)."""
        if not authorization:
            return Denied(401, "this needs an 'Authorization: Bearer <token>' header")
        scheme, _, token = authorization.partition(" ")
        token = token.strip()
        if scheme.lower() != "bearer" or not token:
            return Denied(401, "the Authorization header must be 'Bearer <token>'")
        given = token.encode("utf-8", "surrogateescape")
        # Every token is compared (no early exit): the time does not depend on which matched.
        opened = {
            scene
            for scene, secret in self.by_scene.items()
            if hmac.compare_digest(secret.encode(), given)
        }
        return opened or Denied(401, "the token is not valid")

    def check(self, authorization: str | None, scene: str) -> Denied | None:
        """None if the header's token opens ``scene``; else 401 or 403."""
        opened = self.scenes_of(authorization)
        if isinstance(opened, Denied):
            return opened
        if scene not in opened:
            return Denied(403, "this token does not open this scene")
        return None
