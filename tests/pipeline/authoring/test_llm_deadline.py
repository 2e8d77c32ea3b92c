"""Whole-request deadlines of the Ollama client wrapper against a loopback server that trickles.

httpx's read timeout is per read: a server that sends one byte a second never trips it. These
tests check that ``LLM.chat`` / ``ensure_model`` still fail within the total (or first-byte)
deadline plus a small slack, with one clear line, and that the worker's blocked read is woken.
"""

from __future__ import annotations

import json
import socket
import threading
import time

import pytest

from pipeline.authoring.llm import LLM, LLMConfig, LLMTimeout

SLACK_S = 0.6

_LINE = (json.dumps({"model": "llama3.3", "created_at": "2025-01-01T00:00:00Z",
                     "message": {"role": "assistant", "content": "x"}, "done": False}) + "\n").encode()


class Trickle:
    """A loopback HTTP server that answers every request slowly.

    mode "body": headers at once, then the ndjson body one byte every ``every_s``;
    mode "headers": the status line and headers themselves one byte every ``every_s``;
    mode "lines": headers at once, then one complete chunk line every ``every_s``, forever.
    """

    def __init__(self, mode: str = "body", every_s: float = 1.0) -> None:
        self.mode, self.every_s = mode, every_s
        self.stop = threading.Event()
        self.sock = socket.socket()
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(8)
        self.sock.settimeout(0.1)
        self.closed_by_peer = threading.Event()
        self.threads: list[threading.Thread] = []

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.sock.getsockname()[1]}"

    def __enter__(self) -> Trickle:
        t = threading.Thread(target=self._accept, daemon=True)
        t.start()
        self.threads.append(t)
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        for t in self.threads:
            t.join(timeout=3)
        self.sock.close()

    def _accept(self) -> None:
        while not self.stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            t = threading.Thread(target=self._serve, args=(conn,), daemon=True)
            t.start()
            self.threads.append(t)

    def _send_slowly(self, conn: socket.socket, data: bytes) -> bool:
        for i in range(len(data)):
            if self.stop.wait(self.every_s):
                return False
            try:
                conn.sendall(data[i:i + 1])
            except OSError:
                self.closed_by_peer.set()
                return False
        return True

    def _serve(self, conn: socket.socket) -> None:
        with conn:
            conn.settimeout(5)
            buf = b""
            while b"\r\n\r\n" not in buf:  # request head; the small JSON body follows, ignored
                chunk = conn.recv(65536)
                if not chunk:
                    return
                buf += chunk
            head = b"HTTP/1.1 200 OK\r\nContent-Type: application/x-ndjson\r\nConnection: close\r\n\r\n"
            if self.mode == "headers":
                self._send_slowly(conn, head)
                return
            conn.sendall(head)
            if self.mode == "body":
                while self._send_slowly(conn, _LINE * 1000):
                    pass
                return
            while not self.stop.wait(self.every_s):  # "lines"
                try:
                    conn.sendall(_LINE)
                except OSError:
                    self.closed_by_peer.set()
                    return


def _workers() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name == "ollama-request"]


def _one_line(msg: str) -> None:
    assert "\n" not in msg and "Traceback" not in msg


def test_a_trickling_body_cannot_outlast_the_total_deadline():
    with Trickle("body", every_s=1.0) as srv:
        llm = LLM(LLMConfig(host=srv.url, timeout_s=2.0))
        got: list[str] = []
        t0 = time.monotonic()
        with pytest.raises(LLMTimeout) as e:
            llm.chat([{"role": "user", "content": "x"}], got.append)
        took = time.monotonic() - t0
        assert 2.0 <= took < 2.0 + SLACK_S, took
        msg = str(e.value)
        _one_line(msg)
        assert "2 s deadline for the whole request" in msg and "--timeout" in msg
        assert got == []  # no full line ever arrived
        # the watchdog woke the worker's blocked read: it ends now, not at the next byte
        t1 = time.monotonic()
        while _workers() and time.monotonic() - t1 < 2.0:
            time.sleep(0.02)
        assert not _workers() and time.monotonic() - t1 < 0.5
        # the LLM object stays usable (a fresh client), and the deadline holds again
        t0 = time.monotonic()
        with pytest.raises(LLMTimeout):
            llm.ensure_model()
        assert time.monotonic() - t0 < 2.0 + SLACK_S


def test_complete_chunks_forever_still_stop_at_the_deadline():
    with Trickle("lines", every_s=0.2) as srv:
        got: list[str] = []
        t0 = time.monotonic()
        with pytest.raises(LLMTimeout, match="1.5 s deadline"):
            LLM(LLMConfig(host=srv.url, timeout_s=1.5)).chat([{"role": "user", "content": "x"}], got.append)
        assert 1.5 <= time.monotonic() - t0 < 1.5 + SLACK_S
        assert 3 <= len(got) <= 9 and set(got) == {"x"}  # streamed until the deadline


def test_trickled_headers_hit_the_first_byte_deadline():
    with Trickle("headers", every_s=0.5) as srv:
        t0 = time.monotonic()
        with pytest.raises(LLMTimeout) as e:
            LLM(LLMConfig(host=srv.url, timeout_s=10.0, first_byte_timeout_s=1.0)).chat(
                [{"role": "user", "content": "x"}])
        assert 1.0 <= time.monotonic() - t0 < 1.0 + SLACK_S
        _one_line(str(e.value))
        assert "did not answer within 1 s" in str(e.value)


def test_deadlines_must_be_positive():
    with pytest.raises(ValueError, match="timeout_s"):
        LLMConfig(timeout_s=0)
    with pytest.raises(ValueError, match="connect_timeout_s"):
        LLMConfig(connect_timeout_s=-1)
