"""A content-addressed reply cache: the SHA-256 of a request (model, messages with their images,
sampling parameters) names the file that holds its reply, so the same request is never sent twice,
whether in a second run or after a crash (a reply is cached the moment it arrives, before its frame is
written)."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path

from occvla.atomic_write import write_text_atomic


@dataclass(frozen=True)
class CachedReply:
    text: str
    prompt_tokens: int
    completion_tokens: int
    finish_reason: str | None = None
    refusal: str | None = None


def request_key(request: dict) -> str:
    """Canonical JSON (sorted keys) of everything that decides the reply, hashed."""
    return hashlib.sha256(json.dumps(request, sort_keys=True, separators=(",", ":")).encode("utf-8")).hexdigest()


class ReplyCache:
    def __init__(self, folder: Path):
        self.folder = Path(folder)

    def _path(self, key: str) -> Path:
        return self.folder / key[:2] / f"{key}.json"

    def get(self, key: str) -> CachedReply | None:
        path = self._path(key)
        if not path.is_file():
            return None
        try:
            return CachedReply(**json.loads(path.read_text(encoding="utf-8")))
        except (ValueError, TypeError):
            return None  # a damaged entry is a miss: the request is sent again and the entry replaced

    def put(self, key: str, reply: CachedReply) -> None:
        path = self._path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(path, json.dumps(asdict(reply), sort_keys=True), fsync=True)
