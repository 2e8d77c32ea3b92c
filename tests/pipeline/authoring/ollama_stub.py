"""A loopback HTTP server that speaks the Ollama API (the subset the official client uses).

Endpoints: ``POST /api/chat`` (stream=true -> ndjson fragments, stream=false -> one JSON),
``POST /api/generate`` (same envelope with ``response``), ``POST /api/embed`` (hash vectors),
``POST /api/show``, ``GET /api/tags``, ``GET /api/version``. An unknown model gets HTTP 404
``{"error": "model \\"x\\" not found, try pulling it first"}`` like the real server.

    with OllamaStub(models=["llama3.3"], script=lambda model, messages: "```python ...```") as s:
        ollama.Client(host=s.url).chat(...)

``script`` may also be a list of replies (used in order, the last one repeats). Every request is
recorded in ``stub.requests`` (path + JSON body); ``delay_s`` sleeps before answering.
"""

from __future__ import annotations

import hashlib
import json
import threading
import time
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np

Script = Callable[[str, list], str] | list[str] | str


def hash_vector(text: str, dim: int = 64) -> list[float]:
    v = np.zeros(dim)
    for w in text.lower().split():
        h = int.from_bytes(hashlib.blake2b(w.encode(), digest_size=8).digest(), "little")
        v[h % dim] += 1.0 if h >> 63 else -1.0
    n = np.linalg.norm(v)
    return (v / n if n else np.full(dim, dim ** -0.5)).tolist()


class OllamaStub:
    def __init__(self, models=("llama3.3",), script: Script = "", delay_s: float = 0.0,
                 chunk_chars: int = 40, embed_models=("nomic-embed-text",)) -> None:
        self.models = list(models)
        self.embed_models = list(embed_models)
        self.script = script
        self.delay_s = delay_s
        self.chunk_chars = chunk_chars
        self.requests: list[dict] = []
        self._n_chat = 0
        self._lock = threading.Lock()
        self._server: ThreadingHTTPServer | None = None

    # -- lifecycle
    def __enter__(self) -> OllamaStub:
        stub = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *a):  # keep test output clean
                pass

            def do_GET(self):
                stub._handle(self, "GET")

            def do_POST(self):
                stub._handle(self, "POST")

        self._server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self._server.daemon_threads = True
        threading.Thread(target=self._server.serve_forever, daemon=True).start()
        return self

    def __exit__(self, *exc) -> None:
        assert self._server is not None
        self._server.shutdown()
        self._server.server_close()

    @property
    def url(self) -> str:
        assert self._server is not None
        host, port = self._server.server_address[:2]
        return f"http://{host}:{port}"

    @property
    def chat_requests(self) -> list[dict]:
        return [r["body"] for r in self.requests if r["path"] == "/api/chat"]

    # -- replies
    def _reply_for(self, model: str, messages) -> str:
        with self._lock:
            n = self._n_chat
            self._n_chat += 1
        s = self.script
        if callable(s):
            return s(model, messages)
        if isinstance(s, list):
            return s[min(n, len(s) - 1)]
        return s

    def _known(self, model: str, embed: bool = False) -> bool:
        names = self.models + (self.embed_models if embed else [])
        return model in names or model.split(":")[0] in names

    def _handle(self, h: BaseHTTPRequestHandler, method: str) -> None:
        length = int(h.headers.get("Content-Length") or 0)
        raw = h.rfile.read(length) if length else b""
        try:
            body = json.loads(raw) if raw else {}
        except json.JSONDecodeError:
            return self._json(h, 400, {"error": "invalid JSON"})
        path = h.path.split("?")[0]
        self.requests.append({"method": method, "path": path, "body": body})
        if self.delay_s:
            time.sleep(self.delay_s)
        if path == "/api/tags":
            return self._json(h, 200, {"models": [self._tag(m) for m in self.models + self.embed_models]})
        if path == "/api/version":
            return self._json(h, 200, {"version": "0.0.0-stub"})
        model = body.get("model", "")
        if path == "/api/show":
            if not self._known(model, embed=True):
                return self._not_found(h, model)
            return self._json(h, 200, {"modelfile": "", "parameters": "", "template": "",
                                       "details": self._tag(model)["details"],
                                       "model_info": {"general.architecture": "stub"},
                                       "capabilities": ["completion"], "modified_at": "2025-01-01T00:00:00Z"})
        if path == "/api/embed":
            if not self._known(model, embed=True):
                return self._not_found(h, model)
            inp = body.get("input", [])
            inp = [inp] if isinstance(inp, str) else inp
            return self._json(h, 200, {"model": model, "embeddings": [hash_vector(t) for t in inp]})
        if path in ("/api/chat", "/api/generate"):
            if not self._known(model):
                return self._not_found(h, model)
            text = self._reply_for(model, body.get("messages") or body.get("prompt", ""))
            key = "message" if path == "/api/chat" else "response"
            wrap = (lambda t: {"role": "assistant", "content": t}) if key == "message" else (lambda t: t)
            final = {"model": model, "created_at": "2025-01-01T00:00:00Z", "done": True,
                     "done_reason": "stop", "total_duration": 1, "load_duration": 1,
                     "prompt_eval_count": 1, "prompt_eval_duration": 1,
                     "eval_count": max(1, len(text) // 4), "eval_duration": 1}
            if body.get("stream", True):
                parts = [text[i:i + self.chunk_chars] for i in range(0, len(text), self.chunk_chars)]
                lines = [{"model": model, "created_at": "2025-01-01T00:00:00Z", key: wrap(p),
                          "done": False} for p in parts]
                lines.append({**final, key: wrap("")})
                return self._ndjson(h, lines)
            return self._json(h, 200, {**final, key: wrap(text)})
        return self._json(h, 404, {"error": f"unknown endpoint {path}"})

    def _tag(self, m: str) -> dict:
        return {"name": m, "model": m, "modified_at": "2025-01-01T00:00:00Z", "size": 1,
                "digest": hashlib.sha256(m.encode()).hexdigest(),
                "details": {"parent_model": "", "format": "gguf", "family": "stub",
                            "families": ["stub"], "parameter_size": "0B",
                            "quantization_level": "Q0"}}

    def _not_found(self, h, model: str) -> None:
        self._json(h, 404, {"error": f'model "{model}" not found, try pulling it first'})

    @staticmethod
    def _json(h, status: int, obj: dict) -> None:
        data = json.dumps(obj).encode()
        h.send_response(status)
        h.send_header("Content-Type", "application/json")
        h.send_header("Content-Length", str(len(data)))
        h.end_headers()
        h.wfile.write(data)

    @staticmethod
    def _ndjson(h, lines: list[dict]) -> None:
        data = b"".join(json.dumps(x).encode() + b"\n" for x in lines)
        h.send_response(200)
        h.send_header("Content-Type", "application/x-ndjson")
        h.send_header("Content-Length", str(len(data)))
        h.end_headers()
        h.wfile.write(data)
