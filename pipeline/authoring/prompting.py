"""Prompt rendering from the editable files in ``prompts/``.

Files (``string.Template`` syntax, ``$name``; Python braces need no escaping):

* ``system.md``         — the system message: the rule contract and the code rules;
* ``rule_to_code.md``   — the user message: ``$rule_text``, ``$knowledge``, ``$examples``;
* ``repair.md``         — the follow-up after a rejected attempt: ``$rule_text``, ``$findings``;
* ``fewshot/<name>.md`` + ``fewshot/<name>.py`` — one-shot examples (rule text, module), sent as
  a user/assistant exchange before the real request.

The chat is: system, [few-shot user, few-shot assistant]..., user (request); each repair round
appends the model's reply and the repair message, so the model sees its own code and the findings.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from string import Template

from pipeline.authoring.index import Hit
from pipeline.authoring.static_check import Finding

REQUIRED = ("system.md", "rule_to_code.md", "repair.md")


class PromptError(RuntimeError):
    """The prompt files are missing or a template uses an unknown placeholder."""


@dataclass(frozen=True)
class FewShot:
    name: str
    rule_text: str
    code: str


@dataclass(frozen=True)
class PromptSet:
    directory: Path
    system: str
    rule_to_code: Template
    repair: Template
    fewshots: tuple[FewShot, ...]
    sha256: str  # over all prompt files: recorded with each candidate

    @staticmethod
    def load(directory: Path) -> PromptSet:
        directory = Path(directory)
        missing = [f for f in REQUIRED if not (directory / f).is_file()]
        if missing:
            raise PromptError(f"prompt files {missing} are missing in {directory}; restore them "
                              "(git checkout prompts/) or pass --prompts DIR")
        h = hashlib.sha256()
        for f in sorted(directory.rglob("*")):
            if f.is_file():
                h.update(f.relative_to(directory).as_posix().encode() + b"\0" + f.read_bytes())
        shots = []
        for md in sorted((directory / "fewshot").glob("*.md")):
            py = md.with_suffix(".py")
            if py.is_file():
                shots.append(FewShot(md.stem, md.read_text().strip(), py.read_text().rstrip() + "\n"))
        return PromptSet(directory, (directory / "system.md").read_text().strip(),
                         Template((directory / "rule_to_code.md").read_text()),
                         Template((directory / "repair.md").read_text()), tuple(shots),
                         h.hexdigest())

    def _sub(self, template: Template, name: str, **values: str) -> str:
        try:
            return template.substitute(**values).strip()
        except (KeyError, ValueError) as e:
            raise PromptError(f"{self.directory / name}: unknown or malformed placeholder {e}; "
                              f"available: {', '.join('$' + k for k in values)}") from e

    def request_text(self, rule_text: str, hits: list[Hit]) -> str:
        knowledge = [h for h in hits if h.passage.source != "rule"]
        examples = [h for h in hits if h.passage.source == "rule"]
        return self._sub(self.rule_to_code, "rule_to_code.md", rule_text=rule_text.strip(),
                         knowledge=_format_passages(knowledge) or "(none retrieved)",
                         examples=_format_passages(examples) or "(no approved rules yet)")

    def messages(self, rule_text: str, hits: list[Hit]) -> list[dict]:
        """The initial chat for one rule."""
        msgs = [{"role": "system", "content": self.system}]
        for shot in self.fewshots:
            msgs.append({"role": "user", "content": self._sub(
                self.rule_to_code, "rule_to_code.md", rule_text=shot.rule_text,
                knowledge="(as below)", examples="(as below)")})
            msgs.append({"role": "assistant", "content": f"```python\n{shot.code}```"})
        msgs.append({"role": "user", "content": self.request_text(rule_text, hits)})
        return msgs

    def repair_message(self, rule_text: str, findings: list[Finding]) -> dict:
        lines = "\n".join(f"- {f}" for f in findings) or "- (no details)"
        return {"role": "user", "content": self._sub(self.repair, "repair.md",
                                                     rule_text=rule_text.strip(), findings=lines)}


def _format_passages(hits: list[Hit]) -> str:
    return "\n\n".join(f"[{i + 1}] {h.passage.title} ({h.passage.id})\n{h.passage.text}"
                       for i, h in enumerate(hits))
