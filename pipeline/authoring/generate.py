"""The generate loop: retrieve -> prompt -> LLM (streamed) -> extract -> static check -> sandboxed
trial -> repair rounds -> a stored candidate (pending when it passed, failed when not).

Everything an auditor needs goes into the candidate: rule text, retrieved passages (with
distances, the embedder and the corpus hash), the exact chat sent, model and options, every raw
reply, the extracted code, the static findings and the trial report of each attempt.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.authoring.candidates import Candidate, CandidateError, CandidateStore
from pipeline.authoring.corpus import build_corpus
from pipeline.authoring.embedders import embedder_id, make_embedder
from pipeline.authoring.index import RetrievalIndex, retrieve
from pipeline.authoring.llm import LLM, LLMConfig, LLMError, extract_code
from pipeline.authoring.prompting import PromptSet
from pipeline.authoring.render import pick_sample, render_trial_png
from pipeline.authoring.sandbox import SandboxLimits
from pipeline.authoring.static_check import Finding, check_source, errors
from pipeline.authoring.trial import TrialWorld, run_trial
from pipeline.authoring.workspace import Workspace, ensure_world


@dataclass
class GenerateConfig:
    rule_text: str
    workspace: Workspace
    dataroot: Path
    version: str
    llm: LLMConfig = field(default_factory=LLMConfig)
    max_attempts: int = 3
    embedder: str = "auto"
    embed_model: str = "nomic-embed-text"
    k_knowledge: int = 8
    k_examples: int = 2
    limits: SandboxLimits = field(default_factory=SandboxLimits)
    trial_scenes: int = 3
    trial_per_scene: int = 3
    dataroot_is_default: bool = False  # the embedded world: generated on demand if missing


@dataclass
class Progress:
    """Callbacks the CLI uses to show what happens (all optional)."""

    status: Callable[[str], None] = lambda msg: None
    token: Callable[[str], None] | None = None
    attempt_done: Callable[[int, list[Finding], dict | None], None] = lambda n, f, t: None


def build_corpus_for(rules_dir: Path, dataroot: Path | None):
    """The corpus of a generate run: all sources, map facts from the trial world's dataroot."""
    return build_corpus(rules_dir, dataroot=dataroot,
                        sources=("devkit", "schema", "api", "rule", "mapfacts"))


def build_index(ws: Workspace, embedder: str, host: str | None, embed_model: str,
                dataroot: Path | None = None) -> tuple[RetrievalIndex, object]:
    ef = make_embedder(embedder, host=host, ollama_model=embed_model)
    corpus = build_corpus_for(ws.rules_dir, dataroot)
    return RetrievalIndex(ws.index_dir, ef).ensure(corpus), corpus


def check_and_trial(code: str, world: TrialWorld, rules_dir: Path, limits: SandboxLimits,
                    png_path: Path | None = None) -> tuple[list[Finding], dict]:
    """Static check, then (only if it passes) the sandboxed trial; optionally the PNG."""
    findings = check_source(code)
    if errors(findings):
        return findings, {"ok": False, "skipped": "static check failed"}
    trial, contexts = run_trial(code, world, rules_dir, limits)
    findings = findings + [Finding(**f) for f in trial["findings"]]
    if trial["ok"] and png_path is not None:
        i = pick_sample(trial["per_sample"])
        row = trial["per_sample"][i]
        import numpy as np

        lab = np.array([c == "1" for c in row["compliant"]], dtype=bool)
        render_trial_png(contexts[i], lab, png_path,
                         title=f"{row['scene']} ({row['location']}) sample {row['sample_token'][:8]}")
        trial["png"] = {"file": png_path.name, "sample_index": i}
    return findings, trial


def world_record(world: TrialWorld, ws: Workspace) -> dict:
    root = world.dataroot
    try:
        shown = str(root.relative_to(ws.root))  # relative when inside the workspace
    except ValueError:
        shown = str(root)
    return {"dataroot": shown, "version": world.version, "split": world.split,
            "scenes": world.n_scenes, "per_scene": world.per_scene,
            "anchors": f"trial lattice, K={len(world.anchors)}"}


def generate(cfg: GenerateConfig, progress: Progress | None = None) -> Candidate:
    """Run the loop and store the candidate. Raises LLMError (with the fix in the message) when
    the server or the model is missing before anything was generated."""
    p = progress or Progress()
    ws = cfg.workspace
    prompts = PromptSet.load(ws.prompts_dir)
    llm = LLM(cfg.llm)
    p.status(f"checking model {cfg.llm.model!r} on {llm.host}")
    model_details = llm.ensure_model()
    # After the model check: a missing server is reported before minutes of world generation.
    ensure_world(cfg.dataroot, cfg.version, is_default=cfg.dataroot_is_default)

    p.status("building / opening the retrieval index")
    index, corpus = build_index(ws, cfg.embedder, cfg.llm.host, cfg.embed_model, cfg.dataroot)
    hits = retrieve(index, cfg.rule_text, cfg.k_knowledge, cfg.k_examples)
    messages = prompts.messages(cfg.rule_text, hits)

    store = CandidateStore(ws.candidates_dir)
    cand = Candidate(id=store.new_id(cfg.rule_text), rule_text=cfg.rule_text, status="failed")
    cand.llm = {"model": cfg.llm.model, "host": llm.host, "options": cfg.llm.options,
                "timeout_s": cfg.llm.timeout_s, "details": model_details}
    cand.retrieval = {"embedder": embedder_id(index.ef), "corpus_sha256": corpus.content_hash,
                      "index_rebuilt": index.rebuilt, "k_knowledge": cfg.k_knowledge,
                      "k_examples": cfg.k_examples, "passages": [h.to_dict() for h in hits],
                      "corpus_skipped": corpus.skipped}
    cand.prompt = {"prompts_sha256": prompts.sha256, "prompts_dir": str(prompts.directory),
                   "messages": list(messages)}
    world = TrialWorld(cfg.dataroot, cfg.version, cfg.trial_scenes, cfg.trial_per_scene)
    p.status(f"loading {world.n_scenes * world.per_scene} trial samples from {cfg.dataroot}")
    world.contexts()  # fail here, before any LLM time is spent, if the world is broken
    cand.trial_world = world_record(world, ws)
    try:
        _run_attempts(cfg, p, llm, prompts, messages, world, store, cand)
    except KeyboardInterrupt:
        raise KeyboardInterrupt(interrupted_note(store, cand.id)) from None
    return cand


def interrupted_note(store: CandidateStore, cid: str) -> str:
    """What a Ctrl-C during the attempts leaves behind: the attempts stored so far, or nothing."""
    try:
        kept = store.load(cid)
    except CandidateError:
        return "stopped before the first attempt finished; nothing was stored: re-run the same command"
    return (f"{len(kept.attempts)} finished attempt(s) are kept as candidate {cid} ({kept.status}): "
            f"`shift-rules review {cid}` shows them; re-run the same command to start again")


def _run_attempts(cfg: GenerateConfig, p: Progress, llm: LLM, prompts: PromptSet, messages: list,
                  world: TrialWorld, store: CandidateStore, cand: Candidate) -> None:
    """Generation + repair rounds; the candidate is saved after every attempt and at the end."""
    png = store.png_path(cand.id)
    for n in range(1, cfg.max_attempts + 1):
        p.status(f"attempt {n}/{cfg.max_attempts}: asking {cfg.llm.model}")
        try:
            reply = llm.chat(messages, on_token=p.token)
        except LLMError as e:
            if n == 1:
                raise  # nothing generated yet: no candidate to keep
            cand.log("llm-error", "generate", error=str(e))
            break
        code = extract_code(reply.content)
        attempt = {"n": n, "raw_reply": reply.content, "stats": reply.stats, "code": code}
        if code is None:
            findings = [Finding("no-code-block", "the reply has no ```python block defining check(ctx)")]
            trial: dict = {"ok": False, "skipped": "no code"}
        else:
            p.status(f"attempt {n}: static check and sandboxed trial")
            findings, trial = check_and_trial(code, world, cfg.workspace.rules_dir, cfg.limits, png)
        attempt["findings"] = [f.to_dict() for f in findings]
        attempt["trial"] = trial
        cand.attempts.append(attempt)
        if code is not None:
            cand.set_code(code, attempt["findings"], trial)
        p.attempt_done(n, findings, trial)
        if cand.passed and cand.code == code:
            cand.status = "pending"
            break
        messages = messages + [{"role": "assistant", "content": reply.content},
                               prompts.repair_message(cfg.rule_text, findings)]
        cand.prompt["repair_messages"] = messages[len(cand.prompt["messages"]):]
        store.save(cand)  # keep what we have after every attempt
    cand.log("generated", "generate", attempts=len(cand.attempts), status=cand.status)
    store.save(cand)
