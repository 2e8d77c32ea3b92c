"""Persistent ChromaDB index of the corpus, rebuilt when the corpus or the embedder changes.

One collection (``shift-corpus``) under ``<workspace>/data/rag/chroma``. Its metadata records the
corpus content hash and the embedder id; ``ensure`` compares both and rebuilds on any difference,
so an edited docstring, a newly approved rule or a different embedder never serves stale passages.
Telemetry is off and an explicit, registered embedding function is always passed (Chroma's default
one would try to download a model). A store Chroma cannot read (a corrupt or foreign
``chroma.sqlite3``) raises :class:`IndexUnreadable`, naming the file and the fix: the index is a
cache of the corpus, so deleting the folder loses nothing.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import chromadb
from chromadb.config import Settings
from chromadb.errors import InternalError

from pipeline.authoring.corpus import Corpus, Passage
from pipeline.authoring.embedders import embedder_id

COLLECTION = "shift-corpus"
INDEX_FORMAT = 2  # 2: passages embedded by their lead (Passage.embed_text)


class IndexUnreadable(RuntimeError):
    """The persistent index cannot be read; the message names the file and the fix."""


def unreadable(path: Path, exc: BaseException) -> IndexUnreadable:
    why = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
    return IndexUnreadable(
        f"the retrieval index {path / 'chroma.sqlite3'} cannot be read ({why}): delete {path} and "
        "re-run; it is rebuilt from the corpus (map API, schema, approved rules)")


@contextlib.contextmanager
def _panics_reported(path: Path):
    """Chroma's calls, with a Rust panic (and what Rust's panic hook writes straight to file
    descriptor 2) turned into the one :class:`IndexUnreadable` line; any other stderr output of
    the calls is passed on unchanged."""
    try:
        saved = os.dup(2)
    except OSError:  # no stderr to guard
        saved = None
    buf = tempfile.TemporaryFile() if saved is not None else None  # noqa: SIM115 (closed below)
    if buf is not None:
        sys.stderr.flush()
        os.dup2(buf.fileno(), 2)
    panicked = False
    try:
        yield
    except InternalError as exc:  # "file is not a database", "database disk image is malformed"
        raise unreadable(path, exc) from None
    except BaseException as exc:
        if not _is_panic(exc):
            raise
        panicked = True
        raise unreadable(path, exc) from None
    finally:
        if buf is not None:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            buf.seek(0)
            text = buf.read()
            buf.close()
            if text and not panicked:
                os.write(2, text)


def _is_panic(exc: BaseException) -> bool:
    """A Rust panic inside Chroma (e.g. non-UTF-8 text in ``chroma.sqlite3``): pyo3's
    ``PanicException`` derives from BaseException, so ``except Exception`` does not see it."""
    return type(exc).__name__ == "PanicException"


@dataclass(frozen=True)
class Hit:
    passage: Passage
    distance: float  # cosine distance (0 = identical direction)

    def to_dict(self) -> dict:
        return {"id": self.passage.id, "source": self.passage.source, "distance": self.distance,
                "layers": list(self.passage.layers), "title": self.passage.title,
                "text": self.passage.text}


class RetrievalIndex:
    """The corpus in a persistent Chroma collection.

    Args:
        path: directory of the persistent store (created if missing).
        embedding_function: a registered embedder from ``pipeline.authoring.embedders``.
    """

    def __init__(self, path: Path, embedding_function) -> None:
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True)
        self.ef = embedding_function
        self.embedder_id = embedder_id(embedding_function)
        with _panics_reported(self.path):
            self._client = chromadb.PersistentClient(
                path=str(self.path), settings=Settings(anonymized_telemetry=False, allow_reset=False))
        self._col = None
        self.rebuilt = False

    def _stored_metadata(self) -> dict | None:
        """The stored collection's metadata; None if absent, a marker if its embedder differs."""
        names = {c.name if hasattr(c, "name") else str(c) for c in self._client.list_collections()}
        if COLLECTION not in names:
            return None
        try:
            return dict(self._client.get_collection(COLLECTION, embedding_function=self.ef).metadata or {})
        except ValueError:  # Chroma refuses an EF that differs from the persisted one
            return {"embedder": "<another embedding function>"}

    def ensure(self, corpus: Corpus) -> RetrievalIndex:
        """Open the collection; rebuild it if the corpus hash or the embedder differ."""
        with _panics_reported(self.path):
            return self._ensure(corpus)

    def _ensure(self, corpus: Corpus) -> RetrievalIndex:
        meta = self._stored_metadata()
        want = {"corpus_sha256": corpus.content_hash, "embedder": self.embedder_id,
                "index_format": INDEX_FORMAT}
        if meta is not None and all(meta.get(k) == v for k, v in want.items()):
            self._col = self._client.get_collection(COLLECTION, embedding_function=self.ef)
            if self._col.count() == len(corpus):
                return self
        if meta is not None:
            self._client.delete_collection(COLLECTION)
        col = self._client.create_collection(
            COLLECTION, embedding_function=self.ef,
            metadata={**want, "n_passages": len(corpus)},
            configuration={"hnsw": {"space": "cosine"}},
        )
        ps = corpus.passages
        for i in range(0, len(ps), 64):
            batch = ps[i:i + 64]
            col.add(ids=[p.id for p in batch], documents=[p.text for p in batch],
                    embeddings=self.ef([p.embed_text for p in batch]),
                    metadatas=[{"source": p.source, "title": p.title, "ref": p.ref,
                                "layers": json.dumps(list(p.layers))} for p in batch])
        self._col = col
        self.rebuilt = True
        return self

    @property
    def metadata(self) -> dict:
        return dict(self._collection().metadata or {})

    def _collection(self):
        if self._col is None:
            raise RuntimeError("call ensure(corpus) before querying the index")
        return self._col

    def query(self, text: str, k: int = 8, sources: tuple[str, ...] | None = None) -> list[Hit]:
        col = self._collection()
        n = col.count()
        if n == 0:
            return []
        where = None
        if sources:
            where = {"source": sources[0]} if len(sources) == 1 else {"source": {"$in": list(sources)}}
        res = col.query(query_texts=[text], n_results=min(k, n), where=where,
                        include=["documents", "metadatas", "distances"])
        hits = []
        for pid, doc, md, dist in zip(res["ids"][0], res["documents"][0], res["metadatas"][0],
                                      res["distances"][0], strict=True):
            p = Passage(pid, md["source"], md["title"], doc, tuple(json.loads(md["layers"])),
                        md.get("ref", ""))
            hits.append(Hit(p, float(dist)))
        return hits


#: How many passages of each kind a prompt gets: map/API knowledge, and worked example rules.
DEFAULT_K_KNOWLEDGE = 8
DEFAULT_K_EXAMPLES = 2


def retrieve(index: RetrievalIndex, rule_text: str, k_knowledge: int = DEFAULT_K_KNOWLEDGE,
             k_examples: int = DEFAULT_K_EXAMPLES) -> list[Hit]:
    """Stratified retrieval: the nearest knowledge passages (devkit, schema, api, mapfacts) and,
    separately, the nearest approved rules, so examples never crowd the map knowledge out."""
    knowledge = index.query(rule_text, k_knowledge, sources=("devkit", "schema", "api", "mapfacts"))
    examples = index.query(rule_text, k_examples, sources=("rule",)) if k_examples else []
    return knowledge + examples
