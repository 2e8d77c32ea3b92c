"""RAG + local-LLM rule authoring with a human in the loop (``shift-rules generate`` / ``review``).

Pipeline: corpus (``corpus.py``) -> persistent index (``index.py``, ``embedders.py``) ->
prompt (``prompting.py``, files in ``prompts/``) -> Ollama (``llm.py``) -> static checks
(``static_check.py``) -> sandboxed trial on real scenes (``sandbox.py``, ``trial.py``) -> repair
rounds -> pending candidate (``candidates.py``) -> review and approval into ``rules/``
(``review.py``). Orchestrated by ``generate.py``.
"""
