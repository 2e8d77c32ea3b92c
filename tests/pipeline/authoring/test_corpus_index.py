"""The corpus is built from its sources; the index persists, rebuilds on a change of corpus or
embedder, never uses Chroma's default embedding; retrieval finds the layers each rule needs."""

from __future__ import annotations

import shutil

import pytest

from pipeline.authoring.corpus import build_corpus
from pipeline.authoring.embedders import HashingEmbedding
from pipeline.authoring.index import RetrievalIndex, retrieve
from tests.pipeline.authoring.conftest import GOOD_RULE


def test_corpus_sources_are_introspected(shipped_rules_copy):
    c = build_corpus(shipped_rules_copy)
    ids = c.by_id()
    # The installed devkit's methods, with their real signatures.
    assert "devkit:NuScenesMap.get_records_in_patch" in ids
    assert "box_coords" in ids["devkit:NuScenesMap.get_records_in_patch"].text
    assert "devkit:NuScenesMapExplorer.extract_polygon" in ids
    # The schema table, with stop-line types and cues.
    sl = ids["schema:stop_line"].text
    for t in ("PED_CROSSING", "TURN_STOP", "TRAFFIC_LIGHT", "STOP_SIGN", "YIELD", "traffic_light_tokens"):
        assert t in sl
    assert "is_intersection" in ids["schema:road_segment"].text
    # The rule-context API from its docstrings.
    assert "anchors_global" in ids["api:pipeline.rulekit.api.RuleContext"].text
    # The approved rules, as examples.
    assert {p.id for p in c.passages if p.source == "rule"} == {
        f"rule:{p.stem}" for p in shipped_rules_copy.glob("*.py")}
    assert len(ids) == len(c.passages)


def test_tampered_rule_is_not_an_example(tmp_path, shipped_rules_copy):
    rules = tmp_path / "rules"
    shutil.copytree(shipped_rules_copy, rules)
    (rules / "drivable_area.py").write_text("# edited after approval\n" + (rules / "drivable_area.py").read_text())
    c = build_corpus(rules)
    assert "rule:drivable_area" not in c.by_id()
    assert any("drivable_area.py: not an approved rule" in s and "hash mismatch" in s for s in c.skipped)


def test_hand_rehashed_rule_is_not_an_example(tmp_path, shipped_rules_copy):
    # Re-hashing the .py into its .toml by hand is an edit, not an approval: no example.
    import hashlib

    rules = tmp_path / "rules"
    shutil.copytree(shipped_rules_copy, rules)
    py, toml = rules / "drivable_area.py", rules / "drivable_area.toml"
    old = hashlib.sha256(py.read_bytes()).hexdigest()
    py.write_text("# edited after approval\n" + py.read_text())
    toml.write_text(toml.read_text().replace(old, hashlib.sha256(py.read_bytes()).hexdigest()))
    c = build_corpus(rules)
    assert "rule:drivable_area" not in c.by_id()
    assert any("drivable_area.py: not an approved rule" in s for s in c.skipped)


def test_index_persists_and_rebuilds_on_change(tmp_path, shipped_rules_copy):
    from pipeline.rulekit.loader import write_rule

    rules = tmp_path / "rules"
    shutil.copytree(shipped_rules_copy, rules)
    store = tmp_path / "chroma"
    c1 = build_corpus(rules)
    idx = RetrievalIndex(store, HashingEmbedding()).ensure(c1)
    assert idx.rebuilt and idx.metadata["corpus_sha256"] == c1.content_hash
    assert idx.metadata["embedder"] == "hashing:blake2b-v1:512"

    again = RetrievalIndex(store, HashingEmbedding()).ensure(build_corpus(rules))
    assert not again.rebuilt  # same sources, same embedder: reused from disk

    write_rule(rules, "stay_on_road", GOOD_RULE, {"text": "Stay on the road.", "rule_set": "drivability",
               "provenance": {"source": "llm", "author": "t", "approved_by": "t"}})
    c2 = build_corpus(rules)
    assert c2.content_hash != c1.content_hash
    idx2 = RetrievalIndex(store, HashingEmbedding()).ensure(c2)
    assert idx2.rebuilt
    assert [h.passage.id for h in idx2.query("Stay on the road", 1, sources=("rule",))] == ["rule:stay_on_road"]

    other = RetrievalIndex(store, HashingEmbedding(dim=256)).ensure(c2)
    assert other.rebuilt and other.metadata["embedder"] == "hashing:blake2b-v1:256"


def test_no_default_embedding_function_and_telemetry_off(tmp_path, shipped_rules_copy):
    idx = RetrievalIndex(tmp_path / "c", HashingEmbedding()).ensure(build_corpus(shipped_rules_copy))
    assert idx._client.get_settings().anonymized_telemetry is False
    col = idx._collection()
    assert col.configuration_json["embedding_function"]["name"] == "shift-hashing"


# What each shipped rule needs from the map (the layers it reads) and a fact it depends on.
NEEDS = {
    "drivable_area": ({"drivable_area"}, []),
    "red_light": ({"stop_line", "traffic_light"}, ["TRAFFIC_LIGHT"]),
    "right_of_way": ({"stop_line", "road_segment"}, ["STOP_SIGN", "YIELD", "is_intersection"]),
    "pedestrian_crossing": ({"ped_crossing"}, []),
}


@pytest.mark.parametrize("rule_id", sorted(NEEDS))
def test_retrieval_finds_the_layers_each_shipped_rule_needs(minilm_index, shipped_rules_copy, rule_id):
    import tomllib

    idx, _ = minilm_index
    text = tomllib.loads((shipped_rules_copy / f"{rule_id}.toml").read_text())["text"]
    hits = retrieve(idx, text)
    knowledge = [h for h in hits if h.passage.source != "rule"]
    schema_layers = {h.passage.layers[0] for h in knowledge if h.passage.source == "schema"}
    layers, facts = NEEDS[rule_id]
    assert layers <= schema_layers, (text, [h.passage.id for h in knowledge])
    joined = "\n".join(h.passage.text for h in knowledge)
    for fact in facts:
        assert fact in joined
    # Examples are retrieved separately and never crowd out the map knowledge.
    assert len(knowledge) == 8 and sum(h.passage.source == "rule" for h in hits) == 2


def test_switching_embedder_family_rebuilds(tmp_path):
    from pipeline.authoring.embedders import OllamaEmbedding
    from tests.pipeline.authoring.ollama_stub import OllamaStub

    corpus = build_corpus(tmp_path / "no-rules", sources=("schema",))
    store = tmp_path / "chroma"
    assert RetrievalIndex(store, HashingEmbedding()).ensure(corpus).rebuilt
    with OllamaStub() as s:
        idx = RetrievalIndex(store, OllamaEmbedding(host=s.url)).ensure(corpus)
        assert idx.rebuilt and idx.metadata["embedder"] == "ollama:nomic-embed-text"
        assert idx.query("stop sign", 1)[0].passage.id == "schema:stop_line"
        assert not RetrievalIndex(store, OllamaEmbedding(host=s.url)).ensure(corpus).rebuilt
        assert any(r["path"] == "/api/embed" for r in s.requests)
    back = RetrievalIndex(store, HashingEmbedding()).ensure(corpus)
    assert back.rebuilt and back.metadata["embedder"].startswith("hashing:")
