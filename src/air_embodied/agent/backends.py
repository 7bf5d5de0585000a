"""The reasoner backends by name: ``rule`` (offline, ``reasoner``), ``openai`` (any
OpenAI-compatible endpoint, ``llm``) and ``replay`` (a recorded run's answers, ``llm``)."""

from __future__ import annotations

from .config import RuleConfig
from .llm import LLMConfig, OpenAIReasoner, ReplayReasoner
from .reasoner import Reasoner, RuleReasoner

REASONERS = ("rule", "openai", "replay")


def make_reasoner(name: str, options: dict | None = None, rules: RuleConfig | None = None) -> Reasoner:
    """A reasoner by name: ``rule``; ``openai`` with ``options`` the ``llm.LLMConfig``
    fields; ``replay`` with ``options["replay"]`` a run directory."""
    options = dict(options or {})
    if name == "rule":
        return RuleReasoner(rules or RuleConfig())
    if name == "openai":
        return OpenAIReasoner(LLMConfig(**options), fallback=RuleReasoner(rules or RuleConfig()))
    if name == "replay":
        return ReplayReasoner(options.get("replay", ""))
    raise ValueError(f"unknown reasoner {name!r}; available: {', '.join(REASONERS)}")
