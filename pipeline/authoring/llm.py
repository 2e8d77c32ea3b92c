"""The local LLM, through the official ``ollama`` client, with errors that say what to do.

* host: ``--host``, else ``OLLAMA_HOST``, else the client's default (``127.0.0.1:11434``);
* model: ``llama3.3`` by default; checked with ``/api/show`` before the first request, so a
  missing model fails fast with ``ollama pull <model>``;
* every client has an explicit timeout (the client's own default waits forever);
* replies stream token by token to a callback (the CLI prints them with rich).

Errors the client raises, and what they become (see shared ecosystem notes):
``ConnectionError`` (non-streaming) / ``httpx.ConnectError`` (streaming, first iteration) ->
:class:`OllamaUnavailable`; ``ResponseError`` 404 -> :class:`ModelNotFound`;
``httpx.TimeoutException`` -> :class:`LLMTimeout`; anything else from the server -> :class:`LLMError`.
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import httpx
import ollama

DEFAULT_MODEL = "llama3.3"
DEFAULT_TIMEOUT_S = 600.0
DEFAULT_HOST = "http://127.0.0.1:11434"
#: Low temperature and a fixed seed: repeatable drafts; ``num_ctx`` fits the retrieved passages.
DEFAULT_OPTIONS = {"temperature": 0.2, "seed": 0, "num_ctx": 16384}


class LLMError(RuntimeError):
    """A failure talking to the LLM; the message names the problem and the fix."""


class OllamaUnavailable(LLMError):
    pass


class ModelNotFound(LLMError):
    pass


class LLMTimeout(LLMError):
    pass


def resolve_host(host: str | None) -> str:
    h = host or os.environ.get("OLLAMA_HOST") or DEFAULT_HOST
    return h if "://" in h else f"http://{h}"


@dataclass
class LLMConfig:
    model: str = DEFAULT_MODEL
    host: str | None = None
    timeout_s: float = DEFAULT_TIMEOUT_S
    options: dict = field(default_factory=lambda: dict(DEFAULT_OPTIONS))


@dataclass
class Reply:
    content: str
    model: str
    stats: dict


class LLM:
    def __init__(self, cfg: LLMConfig) -> None:
        self.cfg = cfg
        self.host = resolve_host(cfg.host)
        self.client = ollama.Client(host=self.host, timeout=cfg.timeout_s)

    @contextmanager
    def _errors(self) -> Iterator[None]:
        model, host = self.cfg.model, self.host
        try:
            yield
        except (ConnectionError, httpx.ConnectError) as e:
            raise OllamaUnavailable(
                f"no Ollama server answers at {host}. Start one with `ollama serve` (and set "
                f"OLLAMA_HOST=<host:port> or pass --host if it runs elsewhere), then retry."
            ) from e
        except httpx.TimeoutException as e:
            raise LLMTimeout(
                f"the Ollama server at {host} did not answer within {self.cfg.timeout_s:g} s "
                f"({type(e).__name__}). Loading {model!r} the first time can take minutes: retry "
                f"with a larger --timeout, or check the server's log."
            ) from e
        except ollama.ResponseError as e:
            if e.status_code == 404:
                raise ModelNotFound(
                    f"the model {model!r} is not available on the Ollama server at {host}: "
                    f"run `ollama pull {model}` (or choose an installed one with --model; "
                    f"`ollama list` shows them). Server said: {e.error}"
                ) from e
            raise LLMError(f"the Ollama server at {host} returned an error "
                           f"(status {e.status_code}): {e.error}") from e
        except httpx.HTTPError as e:
            raise LLMError(f"the connection to the Ollama server at {host} failed: "
                           f"{type(e).__name__}: {e}") from e

    def ensure_model(self) -> dict:
        """Fail fast if the server is down or lacks the model; returns the model's details."""
        with self._errors():
            info = self.client.show(self.cfg.model)
        details = getattr(info, "details", None)
        return details.model_dump() if details is not None else {}

    def chat(self, messages: list[dict], on_token: Callable[[str], None] | None = None) -> Reply:
        """One streamed chat completion; ``on_token`` gets each fragment as it arrives."""
        parts: list[str] = []
        stats: dict = {}
        with self._errors():
            stream = self.client.chat(model=self.cfg.model, messages=messages, stream=True,
                                      options=self.cfg.options)
            for chunk in stream:
                frag = (chunk.message.content or "") if chunk.message else ""
                if frag:
                    parts.append(frag)
                    if on_token:
                        on_token(frag)
                if chunk.done:
                    stats = {k: getattr(chunk, k, None) for k in (
                        "done_reason", "total_duration", "load_duration", "prompt_eval_count",
                        "eval_count", "eval_duration")}
        return Reply("".join(parts), self.cfg.model, stats)


_FENCE = re.compile(r"```[ \t]*(?P<lang>[\w+-]*)[^\n]*\n(?P<body>.*?)(?:```|\Z)", re.S)


def extract_code(reply: str) -> str | None:
    """The Python module in a reply: the fenced block that defines ``check`` (``python`` fences
    preferred, then any fence, then a bare reply that is itself code); None if there is none."""
    blocks = [(m.group("lang").lower(), m.group("body")) for m in _FENCE.finditer(reply)]
    for want in (lambda lang: lang in ("python", "py", "python3"), lambda lang: True):
        found = [b for lang, b in blocks if want(lang) and re.search(r"^def check\(", b, re.M)]
        if found:
            return max(found, key=len).strip() + "\n"
    if not blocks and re.search(r"^def check\(", reply, re.M):
        return reply.strip() + "\n"
    return None
