"""The local LLM, through the official ``ollama`` client, with errors that say what to do.

* host: ``--host``, else ``OLLAMA_HOST``, else the client's default (``127.0.0.1:11434``);
* model: ``llama3.3`` by default; checked with ``/api/show`` before the first request, so a
  missing model fails fast with ``ollama pull <model>``;
* replies stream token by token to a callback (the CLI prints them with rich).

Deadlines (every request, ``ensure_model`` and ``chat`` alike; the client's own default waits
forever): ``connect_timeout_s`` for the TCP connect, ``first_byte_timeout_s`` (default: the total)
from sending the request to the response headers, and ``timeout_s`` for the *whole* request.
httpx's read timeout is per read, so a server that trickles a byte every few seconds would never
trip it; the total deadline is therefore enforced outside httpx: the request runs in a worker
thread that hands chunks over a queue, the caller waits on that queue only until the deadline
(checked between chunks too), and when it passes a watchdog shuts the response's socket down
(so the worker's blocked ``recv`` returns at once) and the client is replaced. ``chat`` thus
returns, or raises :class:`LLMTimeout`, within the deadline plus a few milliseconds.

Errors the client (ollama 0.6.5) raises, and what they become; it wraps a refused connection
only when not streaming:
``ConnectionError`` (non-streaming) / ``httpx.ConnectError`` (streaming, first iteration) ->
:class:`OllamaUnavailable`; ``ResponseError`` 404 -> :class:`ModelNotFound`;
``httpx.TimeoutException`` or a passed deadline -> :class:`LLMTimeout`; anything else from the
server -> :class:`LLMError`. Every message is one line.
"""

from __future__ import annotations

import contextlib
import os
import queue
import re
import socket
import threading
import time
from collections.abc import Callable, Generator, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import httpx
import ollama

DEFAULT_MODEL = "llama3.3"
DEFAULT_TIMEOUT_S = 600.0
DEFAULT_CONNECT_TIMEOUT_S = 10.0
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
    """``--host``, else ``$OLLAMA_HOST``, else the default, as a URL; a malformed one (a port that
    is not a number or out of range, spaces) is one LLMError naming it."""
    from urllib.parse import urlsplit

    h = (host or os.environ.get("OLLAMA_HOST") or DEFAULT_HOST).strip()
    url = h if "://" in h else f"http://{h}"
    where = "--host" if host else ("$OLLAMA_HOST" if os.environ.get("OLLAMA_HOST") else "the default host")
    try:
        parts = urlsplit(url)
        parts.port  # noqa: B018 - raises for a bad port
        if not parts.hostname or any(c.isspace() for c in h):
            raise ValueError("no host name")
    except ValueError as exc:
        raise LLMError(f"{where} {h!r} is not host[:port] ({exc}); pass e.g. --host 127.0.0.1:11434") from None
    return url


@dataclass
class LLMConfig:
    model: str = DEFAULT_MODEL
    host: str | None = None
    timeout_s: float = DEFAULT_TIMEOUT_S  # the whole request (connect + wait + every chunk)
    options: dict = field(default_factory=lambda: dict(DEFAULT_OPTIONS))
    connect_timeout_s: float = DEFAULT_CONNECT_TIMEOUT_S  # TCP connect (capped by timeout_s)
    first_byte_timeout_s: float | None = None  # request sent -> response headers; None = timeout_s

    def __post_init__(self) -> None:
        for name in ("timeout_s", "connect_timeout_s", "first_byte_timeout_s"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, int | float) and v > 0):
                raise ValueError(f"LLMConfig.{name} must be a positive number of seconds, got {v!r}")

    @property
    def first_byte_s(self) -> float:
        return min(self.first_byte_timeout_s or self.timeout_s, self.timeout_s)


@dataclass
class Reply:
    content: str
    model: str
    stats: dict


class _DeadlinePassed(Exception):
    def __init__(self, phase: str, elapsed: float) -> None:
        super().__init__(phase)
        self.phase, self.elapsed = phase, elapsed


_HEADERS = object()  # queue marker: the response headers arrived (the first byte)
_END = object()


class _Call:
    """One request running in a worker thread; chunks, the header marker, the end or an error
    arrive on ``q``. ``abort()`` is the watchdog: it stops the worker's blocked read."""

    def __init__(self) -> None:
        self.q: queue.Queue = queue.Queue()
        self.aborted = threading.Event()
        self.response: httpx.Response | None = None

    def on_response(self, response: httpx.Response) -> None:  # httpx event hook (worker thread)
        self.response = response
        self.q.put(_HEADERS)

    def abort(self) -> None:
        self.aborted.set()
        resp = self.response
        stream = resp.extensions.get("network_stream") if resp is not None else None
        sock = stream.get_extra_info("socket") if stream is not None else None
        if isinstance(sock, socket.socket):
            with contextlib.suppress(OSError):  # wakes a recv() blocked in the worker (close() alone does not)
                sock.shutdown(socket.SHUT_RDWR)


class LLM:
    def __init__(self, cfg: LLMConfig) -> None:
        self.cfg = cfg
        self.host = resolve_host(cfg.host)
        self.client = self._new_client()

    def _new_client(self) -> ollama.Client:
        c = self.cfg
        connect = min(c.connect_timeout_s, c.timeout_s)
        # read: the longest silence allowed (per read); the total is enforced by _run
        timeout = httpx.Timeout(connect=connect, read=c.first_byte_s, write=c.first_byte_s, pool=connect)
        current: list[_Call | None] = [None]  # the call this client serves (its own: an aborted
        #                                       client's late headers never reach a newer call)

        def on_response(response: httpx.Response) -> None:
            call = current[0]
            if call is not None:
                call.on_response(response)

        client = ollama.Client(host=self.host, timeout=timeout, event_hooks={"response": [on_response]})
        client._shift_current_call = current  # type: ignore[attr-defined]
        return client

    def _run(self, produce: Callable[[ollama.Client], Iterable[Any]]) -> Iterator[Any]:
        """Iterate ``produce(client)`` in a worker thread, yielding its items here, under the
        first-byte and total deadlines (raises :class:`_DeadlinePassed`)."""
        call = _Call()
        client = self.client
        current = getattr(client, "_shift_current_call", [None])
        current[0] = call
        t0 = time.monotonic()
        deadline = t0 + self.cfg.timeout_s
        first_byte = t0 + self.cfg.first_byte_s

        def work() -> None:
            try:
                for item in produce(client):
                    if call.aborted.is_set():
                        return
                    call.q.put(("item", item))
                call.q.put(_END)
            except BaseException as e:  # handed to the caller's thread
                if not call.aborted.is_set():
                    call.q.put(("error", e))
            finally:
                if call.aborted.is_set():
                    client.close()  # the caller already moved on to a fresh client

        threading.Thread(target=work, name="ollama-request", daemon=True).start()
        got_headers = finished = False
        try:
            while True:
                now = time.monotonic()
                limit = deadline if got_headers else min(deadline, first_byte)
                if now >= limit:
                    raise _DeadlinePassed("total" if got_headers else "first_byte", now - t0)
                try:
                    msg = call.q.get(timeout=limit - now)
                except queue.Empty:
                    continue  # the loop head raises
                if msg is _HEADERS:
                    got_headers = True
                elif msg is _END:
                    finished = True
                    return
                elif msg[0] == "error":
                    finished = True  # the worker is done; its client stays usable
                    raise msg[1]
                else:
                    got_headers = True  # an item implies headers (even without the hook)
                    yield msg[1]
                    if time.monotonic() >= deadline:  # the consumer's time counts too
                        raise _DeadlinePassed("total", time.monotonic() - t0)
        except BaseException:
            if not finished and not call.aborted.is_set():
                call.abort()
                self.client = self._new_client()  # the old one is closed by its worker
            raise
        finally:
            if current[0] is call:
                current[0] = None

    @contextmanager
    def _errors(self) -> Generator[None]:
        model, host, cfg = self.cfg.model, self.host, self.cfg
        try:
            yield
        except _DeadlinePassed as e:
            if e.phase == "first_byte":
                raise LLMTimeout(
                    f"the Ollama server at {host} did not answer within {cfg.first_byte_s:g} s "
                    f"(no response headers yet). Loading {model!r} the first time can take minutes: retry with a larger "
                    f"--timeout, or check the server's log."
                ) from None
            raise LLMTimeout(
                f"the Ollama server at {host} did not finish within the {cfg.timeout_s:g} s deadline for the "
                f"whole request (stopped after {e.elapsed:.1f} s while it was still sending): retry with a "
                f"larger --timeout, or check the server's log (a slow or stuck model)."
            ) from None
        except (ConnectionError, httpx.ConnectError) as e:
            raise OllamaUnavailable(
                f"no Ollama server answers at {host}. Start one with `ollama serve` (and set "
                f"OLLAMA_HOST=<host:port> or pass --host if it runs elsewhere), then retry."
            ) from e
        except httpx.TimeoutException as e:
            what = "connect" if isinstance(e, httpx.ConnectTimeout | httpx.PoolTimeout) else "answer"
            limit = min(cfg.connect_timeout_s, cfg.timeout_s) if what == "connect" else cfg.first_byte_s
            raise LLMTimeout(
                f"the Ollama server at {host} did not {what} within {limit:g} s "
                f"({type(e).__name__}). Loading {model!r} the first time can take minutes: retry "
                f"with a larger --timeout, or check the server's log."
            ) from e
        except ollama.ResponseError as e:
            if e.status_code == 404:
                raise ModelNotFound(
                    f"the model {model!r} is not available on the Ollama server at {host}: "
                    f"run `ollama pull {model}` (or choose an installed one with --model; "
                    f"`ollama list` shows them). Server said: {_one_line(e.error)}"
                ) from e
            raise LLMError(f"the Ollama server at {host} returned an error "
                           f"(status {e.status_code}): {_one_line(e.error)}") from e
        except httpx.HTTPError as e:
            raise LLMError(f"the connection to the Ollama server at {host} failed: "
                           f"{type(e).__name__}: {_one_line(str(e))}") from e

    def ensure_model(self) -> dict:
        """Fail fast if the server is down or lacks the model; returns the model's details."""
        with self._errors():
            (info,) = list(self._run(lambda c: [c.show(self.cfg.model)]))
        details = getattr(info, "details", None)
        return details.model_dump() if details is not None else {}

    def chat(self, messages: list[dict], on_token: Callable[[str], None] | None = None) -> Reply:
        """One streamed chat completion; ``on_token`` gets each fragment as it arrives (in the
        caller's thread). Raises :class:`LLMTimeout` once ``timeout_s`` has passed."""
        parts: list[str] = []
        stats: dict = {}

        def produce(client: ollama.Client):
            return client.chat(model=self.cfg.model, messages=messages, stream=True, options=self.cfg.options)

        with self._errors():
            for chunk in self._run(produce):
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


def _one_line(text: Any) -> str:
    return " ".join(str(text).split())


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
