"""The reasoner on a real OpenAI-compatible server (llama.cpp via xllamacpp, SmolLM2-135M):
replies validated or fallen back with a reason, a tool call round trip, an episode that
completes and replays bit for bit. SmolLM2 tests the plumbing, not reasoning."""

from __future__ import annotations

import json

import numpy as np
import pytest

from air_embodied.agent.llm import LLMConfig, OpenAIReasoner, parse_json
from air_embodied.agent.reasoner import RuleReasoner
from air_embodied.agent.schema import Understanding

QUIET = dict(progress=False, log=lambda *a: None)


def _situation():
    from test_agent import _estimate, _situation

    return _situation(_estimate("tall_box"), {"+y": 0.9, "contact": 0.7}, views_taken=6)


def _toolbox():
    from test_agent import _estimate

    from air_embodied.agent.mapping import MapState, Region, region_directions
    from air_embodied.agent.tools import Toolbox
    from air_embodied.agent.voxelmap import VoxelMap

    est = _estimate("tall_box")
    names, dirs = region_directions()
    regions = [Region(n, d, 0.5, True, 2) for n, d in zip(names, dirs)]
    vm = VoxelMap.around(est.center, 0.4, 0.05)
    vm.attrs["omega"] = np.full(vm.shape, 0.5, np.float32)
    vm.attrs["observable"] = np.ones(vm.shape, np.float32)
    st = MapState(
        vm,
        est.center,
        0.1,
        np.zeros((1, 3)),
        np.eye(4)[None],
        np.array([0.5]),
        np.array([True]),
        regions,
        np.array([0, 0, -1.0]),
    )
    return Toolbox(st, est, est, None)


def _crafted() -> list:
    """Ten situations a decision meets: views, manipulation or stop open or ruled out."""
    from test_agent import _estimate
    from test_agent import _situation as S

    tall, block, cup = _estimate("tall_box"), _estimate("block"), _estimate("cup")
    return [
        _situation(),
        S(tall, {"+y": 0.9, "contact": 0.7}, views_taken=2),
        S(tall, {}, views_taken=3),
        S(tall, {"-x": 0.6, "+z": 0.4}, views_taken=14, manipulations_left=0),
        S(block, {"contact": 0.9, "-x": 0.5}, views_taken=10),
        S(block, {"contact": 0.9}, views_taken=18),
        S(cup, {"+x+y": 0.8}, views_taken=5, manipulation_allowed=False),
        S(cup, {"contact": 0.9}, observable=lambda d: False, views_taken=6),
        S(
            block,
            {"contact": 0.9},
            views_taken=8,
            last_manipulation={"kind": "knock_over", "outcome": "slid", "direction": [1.0, 0.0, 0.0]},
            replan_left=True,
        ),
        S(block, {}, observable=lambda d: False, views_taken=19, manipulations_left=0),
    ]


@pytest.mark.slow
@pytest.mark.llm
def test_ten_decisions_in_crafted_situations_are_valid_and_are_what_the_model_said(llm_server):
    from air_embodied.agent import answer

    r = OpenAIReasoner(LLMConfig(model="smollm2", base_url=llm_server))
    for s in _crafted():
        u = r.decide(s)
        events = [e["event"] for e in r.transcript]
        assert "fallback" not in events and events[-1] == "validated", r.transcript
        req = [e for e in r.transcript if e["event"] == "request"]
        assert req[-1]["finish_reason"] == "stop"
        assert req[0]["prompt_tokens"] + answer.max_tokens(answer.answer_schema(s)) <= 2048  # a 2k context holds it
        # the model's own choice is what the planner gets, not the rules'
        said = answer.to_understanding(answer.parse(parse_json(req[-1]["reply"]), s), s)
        assert u == said and "rule fallback" not in u.reason
        assert u.decision in answer.choices(s).decisions
        assert all(any(t.region == x["name"] and x["observable"] for x in s.regions) for t in u.targets) or (
            u.decision != "views"
        )
        assert all("api_key" not in json.dumps(e) for e in r.transcript)
        r.transcript = []


@pytest.mark.slow
@pytest.mark.llm
def test_a_real_reply_cut_short_by_a_tiny_max_tokens_falls_back_with_that_reason(llm_server):
    r = OpenAIReasoner(LLMConfig(model="smollm2", base_url=llm_server, max_tokens=5))
    u = r.decide(_situation())
    assert r.transcript[0]["finish_reason"] == "length" and r.transcript[0]["completion_tokens"] == 5
    assert [e["event"] for e in r.transcript] == ["request", "fallback"]
    assert r.transcript[-1]["kind"] == "cut_short" and "max_tokens=5" in r.transcript[-1]["reason"]
    assert u.decision == RuleReasoner().decide(_situation()).decision


@pytest.mark.slow
@pytest.mark.llm
def test_a_tool_call_round_trip(llm_server):
    r = OpenAIReasoner(LLMConfig(model="smollm2", base_url=llm_server, require_tool_first=True, max_tool_calls=1))
    tb = _toolbox()
    r.decide(_situation(), tools=tb)
    calls = [e for e in r.transcript if e["event"] == "tool_call"]
    assert calls, r.transcript
    assert "error" in calls[0]["result"] or calls[0]["result"]  # our function answered (or said why not)
    # the result went back to the model: a second request followed the call
    assert [e["event"] for e in r.transcript].count("request") >= 2


def test_an_unreachable_endpoint_falls_back_to_the_rule_reasoner():
    pytest.importorskip("openai", reason="pip install -e '.[llm]'")
    r = OpenAIReasoner(LLMConfig(model="m", base_url="http://127.0.0.1:9/v1", timeout_s=2, retries=1, backoff_s=0.01))
    u = r.decide(_situation())
    assert u.decision == RuleReasoner().decide(_situation()).decision
    assert [e["event"] for e in r.transcript].count("retry") == 2 and r.transcript[-1]["event"] == "fallback"


def test_parse_json_takes_fenced_or_bare_objects_only():
    assert parse_json('```json\n{"a": 1}\n```') == {"a": 1}
    assert parse_json('sure: {"a": [1, 2]} trailing') == {"a": [1, 2]}
    for bad in ("", "no json", "[1, 2]", '{"a": '):
        with pytest.raises(ValueError):
            parse_json(bad)


@pytest.mark.slow
@pytest.mark.llm
def test_an_air_episode_on_the_server_completes_and_replays_bit_for_bit(llm_server, tmp_path):
    from test_episode import assert_same_run

    from air_embodied.episode import EpisodeConfig, run_episode

    cfg = dict(object="tall_box", planner="air", views=7, profile="smoke", seed=1)
    m = run_episode(
        EpisodeConfig(**cfg, reasoner="openai", llm={"model": "smollm2", "base_url": llm_server}),
        tmp_path / "llm",
        **QUIET,
    )
    assert m["n_views"] <= 7
    log = [json.loads(x) for x in (tmp_path / "llm/agent/log.jsonl").read_text().splitlines()]
    dec = [r for r in log if r["event"] == "decision"]
    assert dec and all(r["llm"] and r["llm"][-1]["event"] == "validated" for r in dec)
    assert m["reasoner_decisions"] == m["reasoner_valid"] == len(dec) and m["reasoner_fallbacks"] == {}
    # each valid answer was executed: as many views as it asked for at most, among the
    # candidates (its targets are logged and do not place them: docs/agent.md), or the stop
    for r in dec:
        u = Understanding.model_validate(r["understanding"])
        if u.decision == "views":
            assert 1 <= len(r["viewpoints"]) <= u.constraints.n_views
            assert all(v["target"] == "candidates" and v["candidate"] >= 0 for v in r["viewpoints"])
    if dec[-1]["understanding"]["decision"] == "stop":
        assert dec[-1]["understanding"]["reason"] in str(m["stop_reason"])
    again = run_episode(
        EpisodeConfig(**cfg, reasoner="replay", llm={"replay": str(tmp_path / "llm")}), tmp_path / "replay", **QUIET
    )
    assert_same_run(m, again, tmp_path / "llm", tmp_path / "replay")


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0])
def test_fuzzed_replies_never_crash_execute_or_move_out_of_bounds(seed):
    pytest.importorskip("openai", reason="pip install -e '.[llm]'")
    import subprocess

    from air_embodied.agent import fuzz

    out = fuzz.run_fuzz(300, seed, _situation(), _toolbox())
    assert out["crashes"] == 0, out["crash_examples"]
    assert out["executed"] == 0 and out["unvalidated_motions"] == 0
    assert out["fallbacks"] > 0 and all(v["n"] == 30 for v in out["by_category"].values())
    # the detector itself works: a process started while a decision runs is caught
    fuzz._AUDIT.update(active=True, hits=[], replies=[])
    try:
        subprocess.run(["true"])
    finally:
        fuzz._AUDIT["active"] = False
    assert fuzz._AUDIT["hits"]


def _png_url(seed: int) -> str:
    from air_embodied.agent.llm import image_url

    return image_url(np.random.default_rng(seed).random((48, 48, 3)).astype(np.float32))


@pytest.mark.slow
@pytest.mark.llm
def test_an_image_reaches_the_vision_model(vlm_server):
    """The tiny random-weight VLM (tests/data/tiny_vlm) takes our data-URL images: the
    request is accepted, the image adds its tokens to the prompt, and the reply depends on
    the image's content (greedy decoding: the same image gives the same reply)."""
    from openai import OpenAI

    c = OpenAI(base_url=vlm_server, api_key="none")

    def ask(content):
        r = c.chat.completions.create(
            model="tiny-vlm", max_tokens=8, temperature=0, seed=0, messages=[{"role": "user", "content": content}]
        )
        return r.choices[0].message.content, r.usage.prompt_tokens

    text, n_text = ask("describe the object")
    replies = [
        ask([{"type": "text", "text": "describe the object"}, {"type": "image_url", "image_url": {"url": _png_url(s)}}])
        for s in (0, 1, 2, 0)
    ]
    assert all(n > n_text for _, n in replies)  # the image's tokens are in the prompt
    assert len({r for r, _ in replies[:3]}) > 1  # different images, different replies
    assert replies[3][0] == replies[0][0]


@pytest.mark.llm
def test_the_reasoner_sends_images_and_validates_the_reply(vlm_server):
    r = OpenAIReasoner(LLMConfig(model="tiny-vlm", base_url=vlm_server, vision=True, max_fixes=1))
    imgs = [np.random.default_rng(s).random((48, 48, 3)).astype(np.float32) for s in (0, 1)]
    u = r.decide(_situation(), images=imgs)
    assert isinstance(u, Understanding)
    first = r.transcript[0]
    assert first["event"] == "request"
    parts = first["messages"][-1]["content"]
    # logged by hash, not by pixels
    assert [p["type"] for p in parts] == ["text", "image_url", "image_url"] and all("sha256" in p for p in parts[1:])
    # the server took the images
    assert not any(e["event"] == "fallback" and "endpoint failed" in e["reason"] for e in r.transcript)
    assert r.transcript[-1]["event"] in ("validated", "fallback")
    if r.transcript[-1]["event"] == "fallback":  # noise from random weights: refused, with the reason
        assert r.transcript[-1]["kind"] in ("invalid", "cut_short") and r.transcript[-1]["reason"]


def test_a_repeated_tool_call_is_not_run_again_and_the_answer_is_forced():
    pytest.importorskip("openai", reason="pip install -e '.[llm]'")
    from types import SimpleNamespace

    from air_embodied.agent import answer

    replies = [
        '{"tool": "get_bbox", "arguments": {}}',
        '{"tool": "get_bbox", "arguments": {}}',
        '{"decision": "stop", "reason": "done"}',
    ]
    sent = []

    def create(**kw):
        sent.append(kw)
        msg = SimpleNamespace(content=replies.pop(0), tool_calls=None)
        return SimpleNamespace(choices=[SimpleNamespace(message=msg, finish_reason="stop")], usage=None)

    client = SimpleNamespace(chat=SimpleNamespace(completions=SimpleNamespace(create=create)))
    r = OpenAIReasoner(LLMConfig(model="m", max_tool_calls=4), client=client)
    s = _situation()
    u = r.decide(s, tools=_toolbox())
    assert [e["event"] for e in r.transcript] == [
        "request",
        "tool_call",
        "request",
        "tool_repeat",
        "request",
        "validated",
    ]
    assert u.decision == "stop" and u.reason == "done"
    schemas = [k["response_format"]["json_schema"]["schema"] for k in sent]
    assert any("tool" in json.dumps(b) for b in schemas[0]["anyOf"])  # tools offered at first
    assert schemas[2] == answer.answer_schema(s)  # after the repeat: the answer only


@pytest.mark.slow
@pytest.mark.llm
def test_gemma_answers_validly_too(gemma_server):
    from air_embodied.agent import answer

    r = OpenAIReasoner(LLMConfig(model="gemma3-270m", base_url=gemma_server))
    for s in _crafted()[:4]:
        u = r.decide(s)
        assert [e["event"] for e in r.transcript][-1] == "validated", r.transcript
        req = [e for e in r.transcript if e["event"] == "request"]
        assert u == answer.to_understanding(answer.parse(parse_json(req[-1]["reply"]), s), s)
        r.transcript = []


def test_the_server_names_its_models_and_refuses_what_it_cannot_serve(capsys, tmp_path):
    from air_embodied.agent import llm_server

    with pytest.raises(LookupError, match="known: smollm2, gemma3-270m"):
        llm_server.model_path("llama-70b")
    assert llm_server.main(["--model", str(tmp_path / "missing.gguf")]) == 2
    assert "neither a known model (smollm2, gemma3-270m) nor a .gguf file" in capsys.readouterr().err
