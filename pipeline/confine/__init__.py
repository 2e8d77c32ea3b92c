"""Confined execution of rule code (LLM-written or shipped): see :mod:`pipeline.confine.executor`."""

from pipeline.confine.executor import (
    ConfinementError,
    ExecLimits,
    RuleExecutor,
    RuleLoadError,
    RuleSource,
)
from pipeline.confine.lockdown import Limits
from pipeline.confine.wire import BatchResult, escape_text

__all__ = ["BatchResult", "ConfinementError", "ExecLimits", "Limits", "RuleExecutor", "RuleLoadError",
           "RuleSource", "escape_text"]
