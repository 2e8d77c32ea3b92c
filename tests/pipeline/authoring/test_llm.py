"""The Ollama client wrapper against the loopback stub: streaming, and one clear error per failure."""

from __future__ import annotations

import socket

import pytest

from pipeline.authoring.embedders import OllamaEmbedding, make_embedder
from pipeline.authoring.llm import (
    LLM,
    LLMConfig,
    LLMTimeout,
    ModelNotFound,
    OllamaUnavailable,
    extract_code,
)
from tests.pipeline.authoring.ollama_stub import OllamaStub


def free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def test_streams_fragments_and_records_options():
    with OllamaStub(script="x" * 130, chunk_chars=40) as s:
        got: list[str] = []
        reply = LLM(LLMConfig(host=s.url, timeout_s=5)).chat([{"role": "user", "content": "hi"}], got.append)
        assert reply.content == "x" * 130 and got == ["x" * 40] * 3 + ["x" * 10]
        body = s.chat_requests[0]
        assert body["stream"] is True and body["model"] == "llama3.3"
        assert body["options"]["seed"] == 0 and body["messages"][0]["content"] == "hi"
        assert reply.stats["done_reason"] == "stop"


def test_host_from_environment(monkeypatch):
    with OllamaStub() as s:
        monkeypatch.setenv("OLLAMA_HOST", s.url.removeprefix("http://"))
        llm = LLM(LLMConfig(timeout_s=5))
        assert llm.host == s.url
        llm.ensure_model()
        assert s.requests[-1]["path"] == "/api/show"


def test_no_server_says_ollama_serve():
    llm = LLM(LLMConfig(host=f"127.0.0.1:{free_port()}", timeout_s=5))
    for call in (llm.ensure_model, lambda: llm.chat([{"role": "user", "content": "x"}])):
        with pytest.raises(OllamaUnavailable, match="ollama serve"):
            call()


def test_missing_model_says_ollama_pull():
    with OllamaStub(models=["llama3.3"]) as s:
        llm = LLM(LLMConfig(model="qwen2.5-coder", host=s.url, timeout_s=5))
        with pytest.raises(ModelNotFound, match="ollama pull qwen2.5-coder"):
            llm.ensure_model()
        with pytest.raises(ModelNotFound, match="ollama pull qwen2.5-coder"):
            llm.chat([{"role": "user", "content": "x"}])  # streaming: 404 on first iteration


def test_timeout_is_clear():
    with OllamaStub(delay_s=1.0) as s, pytest.raises(LLMTimeout, match="did not answer within 0.2 s"):
        LLM(LLMConfig(host=s.url, timeout_s=0.2)).chat([{"role": "user", "content": "x"}])


def test_ollama_embedder_and_auto_choice():
    with OllamaStub(embed_models=["nomic-embed-text"]) as s:
        vecs = OllamaEmbedding(host=s.url)(["stop line", "crosswalk"])
        assert len(vecs) == 2 and len(vecs[0]) == 64
        assert s.requests[-1]["path"] == "/api/embed"
        assert make_embedder("auto", host=s.url).name() == "shift-ollama"
    # No server: auto falls back to the offline MiniLM embedder, not Chroma's default.
    assert make_embedder("auto", host=f"127.0.0.1:{free_port()}").name() == "shift-minilm"


@pytest.mark.parametrize("reply, expected", [
    ("Sure:\n```python\ndef check(ctx):\n    return 1\n```\nDone.", "def check(ctx):\n    return 1\n"),
    ("```\ndef check(ctx):\n    return 2\n```", "def check(ctx):\n    return 2\n"),
    ("```python\nimport numpy\n```\n```python\ndef check(ctx):\n    return 3\n```", "def check(ctx):\n    return 3\n"),
    ("```python\ndef check(ctx):\n    return 4\n", "def check(ctx):\n    return 4\n"),  # unterminated fence
    ("I cannot do that.", None),
])
def test_extract_code(reply, expected):
    assert extract_code(reply) == expected
