"""One chat-completions request through the official `openai` client, behind the reply cache.

Retries are the client's own (`max_retries`: exponential backoff with jitter on connection errors,
timeouts, 408 / 409 / 429 and 5xx, honouring a server's Retry-After), not a loop here. The API key is
read from the environment (`API_KEY_ENV_VARS`, first set wins) and never printed; a local server
(vLLM, sglang, Ollama) usually needs none, and then a placeholder is sent.
"""

from __future__ import annotations

import os
import threading
from dataclasses import dataclass

from occvla.annotate.cache import CachedReply, ReplyCache, request_key

API_KEY_ENV_VARS = ("OCCVLA_LLM_API_KEY", "OPENAI_API_KEY")
PLACEHOLDER_API_KEY = "no-key"  # what a key-less local server is sent
MISSING_OPENAI = "occvla annotate needs the openai client: pip install 'occvla[annotate]'"


class RequestFailed(RuntimeError):
    """A request that failed after the client's retries (or whose reply could not be read)."""


def api_key_from_env() -> tuple[str, str | None]:
    """(key, the variable it came from), or (placeholder, None) when none is set."""
    for name in API_KEY_ENV_VARS:
        value = os.environ.get(name)
        if value:
            return value, name
    return PLACEHOLDER_API_KEY, None


@dataclass(frozen=True)
class Reply:
    reply: CachedReply
    key: str
    from_cache: bool


class ChatClient:
    """Thread-safe: the openai client may be shared across threads; the counters are locked."""

    def __init__(self, endpoint: str, model: str, cache: ReplyCache, timeout_s: float, max_retries: int,
                 temperature: float):
        try:
            import openai
        except ImportError:
            raise SystemExit(MISSING_OPENAI) from None
        self._openai = openai
        key, _ = api_key_from_env()
        self._client = openai.OpenAI(base_url=endpoint, api_key=key, timeout=timeout_s, max_retries=max_retries)
        self.model, self.cache, self.temperature = model, cache, temperature
        self._lock = threading.Lock()
        self.requests_sent = 0

    def request_of(self, content: list[dict], max_tokens: int) -> dict:
        return {"model": self.model, "messages": [{"role": "user", "content": content}],
                "temperature": self.temperature, "max_tokens": max_tokens}

    def chat(self, content: list[dict], max_tokens: int) -> Reply:
        request = self.request_of(content, max_tokens)
        key = request_key(request)
        cached = self.cache.get(key)
        if cached is not None:
            return Reply(cached, key, True)
        with self._lock:
            self.requests_sent += 1
        openai = self._openai
        try:
            completion = self._client.chat.completions.create(**request)
            choice = completion.choices[0]
            usage = completion.usage
            reply = CachedReply(
                text=choice.message.content or "",
                prompt_tokens=int(usage.prompt_tokens) if usage is not None else 0,
                completion_tokens=int(usage.completion_tokens) if usage is not None else 0,
                finish_reason=choice.finish_reason,
                refusal=getattr(choice.message, "refusal", None))
        except openai.APIStatusError as exc:
            raise RequestFailed(f"HTTP {exc.status_code} from the endpoint after retries: {_short(exc.message)}") from None
        except openai.APITimeoutError:
            raise RequestFailed("the request timed out after retries") from None
        except openai.APIConnectionError as exc:
            raise RequestFailed(f"could not reach the endpoint after retries: {_short(str(exc))}") from None
        except (openai.APIError, ValueError, TypeError, AttributeError, IndexError) as exc:
            # a 200 whose body is not a chat completion (not JSON, no choices)
            raise RequestFailed(f"malformed reply ({type(exc).__name__}: {_short(str(exc))})") from None
        self.cache.put(key, reply)  # before the frame is written: a crash after this costs no second request
        return Reply(reply, key, False)


def _short(text: str, limit: int = 200) -> str:
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[:limit] + "..."


def text_part(text: str) -> dict:
    return {"type": "text", "text": text}


def image_part(url: str, detail: str) -> dict:
    return {"type": "image_url", "image_url": {"url": url, "detail": detail}}
