"""The reasoner on any OpenAI-compatible endpoint (a hosted model, vLLM, Ollama, a
llama.cpp server), through the official ``openai`` client.

One decision is a short conversation: the system prompt (``prompts/system.md``), the
situation (``prompts/situation.md``), and, with ``vision``, renders of the model as base64
PNG data URLs. The model answers in the situation's own answer schema (``answer``: built
per decision, sent as ``response_format`` so that a server's grammar can only produce
answers the validator accepts in shape) or with a tool request (``tools.ToolRequest``;
servers that return native ``tool_calls`` are served too); tool results go back as
messages, at most ``max_tool_calls`` per decision (a repeated call ends them), after
which the schema allows the answer only. ``max_tokens`` is derived from the longest
answer the schema allows. The answer is validated and turned into L_H
(``answer.to_understanding``); a failure is explained to the model up to ``max_fixes``
times, then the decision falls back to the ``rule`` reasoner with the reason recorded
(``FALLBACKS``); a reply cut short at ``max_tokens`` falls back at once. Timeouts and
connection errors are retried with exponential backoff. Every request, reply and tool
call is recorded (``transcript``) with SHA-256 hashes, timings and token counts; the API
key is never recorded. Nothing the model writes is executed.
"""

from __future__ import annotations

import base64
import hashlib
import io
import json
import os
import re
import time
from dataclasses import dataclass, field

import numpy as np
from pydantic import ValidationError

from . import answer
from .reasoner import Reasoner, RuleReasoner, Situation, prompt
from .schema import Understanding
from .tools import Toolbox, ToolRequest, openai_tools, tool_request_schema

# Why a decision fell back to the rules (the ``kind`` of a transcript's ``fallback`` event).
FALLBACKS = ("cut_short", "invalid", "endpoint")


class LLMError(RuntimeError):
    """The endpoint cannot be used (no ``openai`` package, no model name, unreachable)."""


@dataclass
class LLMConfig:
    """model / base_url: the endpoint (``OPENAI_BASE_URL`` when empty); the API key comes from
    ``api_key`` or ``OPENAI_API_KEY`` and is never stored in a run directory. vision: send
    images. timeout_s per request; retries with backoff_s x 2^k between them. max_tokens
    per reply: 0 derives it from the longest reply the schema sent allows
    (``answer.max_tokens``); a reply cut short falls back. require_tool_first: the first
    reply must be a tool request (a server-independent way to make the model look before it
    answers)."""

    model: str = ""
    base_url: str = ""
    api_key: str = field(default="", repr=False)
    vision: bool = False
    timeout_s: float = 60.0
    retries: int = 2
    backoff_s: float = 1.0
    max_tokens: int = 0
    max_tool_calls: int = 4
    max_fixes: int = 2
    temperature: float = 0.0
    seed: int = 0
    require_tool_first: bool = False


def _sha(x) -> str:
    return hashlib.sha256(json.dumps(x, sort_keys=True, default=str).encode()).hexdigest()[:16]


def image_url(img: np.ndarray) -> str:
    """An [H,W,3] float image in [0,1] as a PNG data URL."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray((np.clip(img, 0, 1) * 255).astype(np.uint8)).save(buf, format="PNG")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def parse_json(text: str):
    """The JSON object in a reply (bare, or in a ``` fence); raises ValueError."""
    if text is None:
        raise ValueError("empty reply")
    m = re.search(r"```(?:json)?\s*(.*?)```", text, re.S)
    s = (m.group(1) if m else text).strip()
    if not s.startswith("{"):
        i = s.find("{")
        if i < 0:
            raise ValueError("no JSON object in the reply")
        s = s[i:]
    obj, _ = json.JSONDecoder().raw_decode(s)
    if not isinstance(obj, dict):
        raise ValueError("the reply is not a JSON object")
    return obj


def _schema(situation: Situation, allow_tool: bool, tool_only: bool) -> dict:
    if tool_only:
        return tool_request_schema()
    u = answer.answer_schema(situation)
    if not allow_tool:
        return u
    return {"anyOf": [*u.get("anyOf", [u]), *tool_request_schema()["anyOf"]]}


class OpenAIReasoner:
    """``Reasoner`` on an OpenAI-compatible endpoint (module docstring)."""

    name = "openai"

    def __init__(self, cfg: LLMConfig, fallback: Reasoner | None = None, client=None) -> None:
        self.cfg = cfg
        self.fallback = fallback or RuleReasoner()
        self.transcript: list[dict] = []  # the planner takes and logs it after each decision
        self.structured = True  # use response_format until the server refuses it
        self._client = client
        if not cfg.model:
            raise LLMError("--reasoner openai needs --model (the model name the server serves)")

    @property
    def wants_images(self) -> bool:
        return self.cfg.vision

    def client(self):
        if self._client is None:
            try:
                from openai import OpenAI
            except ImportError as e:
                raise LLMError("the openai reasoner needs the `openai` package: pip install -e '.[llm]'") from e
            base = self.cfg.base_url or os.environ.get("OPENAI_BASE_URL") or None
            key = self.cfg.api_key or os.environ.get("OPENAI_API_KEY") or "none"
            self._client = OpenAI(base_url=base, api_key=key, timeout=self.cfg.timeout_s, max_retries=0)
        return self._client

    def _record(self, **ev) -> None:
        self.transcript.append({"t": time.time(), **ev})

    def _request(self, messages: list[dict], schema: dict, tools: bool, max_tokens: int):
        """One chat completion with retries; returns (choice, usage, seconds)."""
        import openai

        kw = dict(
            model=self.cfg.model,
            messages=messages,
            max_tokens=max_tokens,
            temperature=self.cfg.temperature,
            seed=self.cfg.seed,
        )
        if self.structured:
            kw["response_format"] = {"type": "json_schema", "json_schema": {"name": "answer", "schema": schema}}
        if tools:
            kw["tools"] = openai_tools()
        for attempt in range(self.cfg.retries + 1):
            t0 = time.perf_counter()
            try:
                r = self.client().chat.completions.create(**kw)
                return r.choices[0], getattr(r, "usage", None), time.perf_counter() - t0
            except openai.BadRequestError as e:
                if "response_format" in kw:  # a server without structured output: JSON in text
                    self.structured = False
                    kw.pop("response_format")
                    self._record(event="structured_output_refused", detail=str(e)[:300])
                    continue
                raise
            except (
                openai.APITimeoutError,
                openai.APIConnectionError,
                openai.InternalServerError,
                openai.RateLimitError,
            ) as e:
                self._record(event="retry", attempt=attempt, error=type(e).__name__, detail=str(e)[:200])
                if attempt == self.cfg.retries:
                    raise
                time.sleep(self.cfg.backoff_s * 2**attempt)

    def decide(
        self, situation: Situation, images: list[np.ndarray] | None = None, tools: Toolbox | None = None
    ) -> Understanding:
        system = prompt("system")
        if not self.structured:  # the server does not enforce the schema: show it
            system += "\n\nAnswer schema (JSON):\n" + json.dumps(answer.answer_schema(situation), separators=(",", ":"))
        if tools is not None:
            system += '\n\nTo call a tool instead, answer {"tool": NAME, "arguments": {...}}. Tools: ' + "; ".join(
                f"{t['function']['name']}: {t['function']['description']}" for t in openai_tools()
            )
        content: list | str = situation.text()
        if self.cfg.vision and images:
            content = [{"type": "text", "text": situation.text()}] + [
                {"type": "image_url", "image_url": {"url": image_url(im)}} for im in images
            ]
        messages = [{"role": "system", "content": system}, {"role": "user", "content": content}]
        calls = fixes = 0
        done: set[str] = set()  # the tool calls made, to catch a repeat
        try:
            while True:
                tool_only = tools is not None and self.cfg.require_tool_first and calls == 0
                allow_tool = tools is not None and calls < self.cfg.max_tool_calls
                logged = [
                    m
                    if not isinstance(m["content"], list)
                    else {
                        **m,
                        "content": [
                            p if p["type"] == "text" else {"type": "image_url", "sha256": _sha(p)} for p in m["content"]
                        ],
                    }
                    for m in messages
                ]
                schema = _schema(situation, allow_tool, tool_only)
                limit = self.cfg.max_tokens or answer.max_tokens(schema)
                choice, usage, dt = self._request(messages, schema, allow_tool and not self.structured, limit)
                msg = choice.message
                reply = msg.content or ""
                native = [
                    {"name": c.function.name, "arguments": c.function.arguments, "id": c.id}
                    for c in (msg.tool_calls or [])
                ]
                self._record(
                    event="request",
                    messages_sha256=_sha(logged),
                    messages=logged[-1:] if len(messages) > 2 else logged,
                    reply=reply[:4000],
                    reply_sha256=_sha(reply),
                    native_tool_calls=native,
                    seconds=dt,
                    finish_reason=getattr(choice, "finish_reason", None),
                    prompt_tokens=getattr(usage, "prompt_tokens", None),
                    completion_tokens=getattr(usage, "completion_tokens", None),
                )
                if getattr(choice, "finish_reason", None) == "length" and not native:
                    return self._fall_back(situation, f"the reply was cut short at max_tokens={limit}", "cut_short")
                if native and tools is not None and allow_tool:
                    messages.append(
                        {
                            "role": "assistant",
                            "content": reply,
                            "tool_calls": [
                                {
                                    "id": c["id"],
                                    "type": "function",
                                    "function": {"name": c["name"], "arguments": c["arguments"]},
                                }
                                for c in native
                            ],
                        }
                    )
                    for c in native:
                        res, calls = self._tool(tools, c["name"], c["arguments"], done, calls)
                        messages.append({"role": "tool", "tool_call_id": c["id"], "content": json.dumps(res)})
                    continue
                try:
                    obj = parse_json(reply)
                    if "tool" in obj and tools is not None and allow_tool:
                        req = ToolRequest.model_validate(obj)
                        res, calls = self._tool(tools, req.tool, req.arguments, done, calls)
                        messages += [
                            {"role": "assistant", "content": reply},
                            {"role": "user", "content": f"Result of {req.tool}: {json.dumps(res)}"},
                        ]
                        continue
                    u = answer.to_understanding(answer.parse(obj, situation), situation)
                    self._record(event="validated", decision=u.decision, fixes=fixes)
                    return u
                except (ValueError, ValidationError) as e:  # pydantic's ValidationError is a ValueError too
                    fixes += 1
                    err = str(e)[:600]
                    self._record(event="invalid", attempt=fixes, error=err)
                    if fixes > self.cfg.max_fixes:
                        return self._fall_back(situation, f"{fixes} invalid replies, the last: {err[:200]}", "invalid")
                    messages += [
                        {"role": "assistant", "content": reply[:2000]},
                        {
                            "role": "user",
                            "content": f"Your reply was not valid: {err}. Answer again with JSON in the schema only.",
                        },
                    ]
        except LLMError:
            raise
        except Exception as e:  # the endpoint failed after its retries: decide offline, say why
            return self._fall_back(situation, f"the endpoint failed: {type(e).__name__}: {str(e)[:200]}", "endpoint")

    def _tool(self, tools: Toolbox, name: str, arguments, done: set[str], calls: int) -> tuple[dict, int]:
        """Run one tool call; (its result, the calls made). A call repeated with the same
        arguments is not run again: the model is told so and must answer next (small models
        otherwise repeat one call until the limit)."""
        key = json.dumps([name, arguments], sort_keys=True, default=str)
        if key in done:
            self._record(event="tool_repeat", tool=name, arguments=str(arguments)[:500])
            return {"error": f"{name} was already called with these arguments; its result is above. Answer now."}, (
                self.cfg.max_tool_calls
            )
        done.add(key)
        res = tools.call(name, arguments)
        self._record(event="tool_call", tool=name, arguments=str(arguments)[:500], result=res)
        return res, calls + 1

    def _fall_back(self, situation: Situation, why: str, kind: str) -> Understanding:
        why = " ".join(why.split())
        u = self.fallback.decide(situation)
        self._record(event="fallback", kind=kind, reason=why, decision=u.decision)
        return u.model_copy(update={"reason": f"[rule fallback: {why[:150]}] {u.reason}"[:500]})


class ReplayReasoner:
    """Answers with the decisions recorded in a run's ``agent/log.jsonl``, in order, so an
    episode is rerun without a server (``--replay RUN_DIR``)."""

    name = "replay"

    def __init__(self, run_dir: str) -> None:
        from pathlib import Path

        path = Path(run_dir) / "agent" / "log.jsonl"
        if not path.exists():
            raise LLMError(f"--replay {run_dir}: no agent/log.jsonl there (is it an air run directory?)")
        self.answers = {
            r["decision_index"]: Understanding.model_validate(r["understanding"])
            for r in map(json.loads, path.read_text().splitlines())
            if r.get("event") == "decision"
        }

    def decide(self, situation: Situation, images=None, tools=None) -> Understanding:
        i = situation.decision_index
        if i not in self.answers:
            raise LLMError(
                f"the replayed run has no decision {i} (it has {len(self.answers)}); this episode differs from the "
                "recorded one"
            )
        return self.answers[i]
