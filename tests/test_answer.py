"""The answer a model writes (``agent.answer``): the schema sent is the schema checked.

Answers are drawn around valid ones with every field mutated toward the wrong; each is
judged three ways, which must agree: by a specification written here from the issue
(independent of the code), by the pydantic model the validator uses, and by the JSON
schema the server is sent (``jsonschema``). Whatever is accepted becomes an L_H that is
in shape for the situation."""

from __future__ import annotations

import json
import math
import zlib
from types import SimpleNamespace

import numpy as np
import pytest
from test_agent import _estimate, _situation

from air_embodied.agent import answer as A
from air_embodied.agent.schema import Understanding

jsonschema = pytest.importorskip("jsonschema", reason="the property test checks the sent schema with jsonschema")


def _situations():
    tall = _estimate("tall_box")
    block = _estimate("block")
    return {
        "tall, all open": _situation(tall, {"+y": 0.9, "contact": 0.7}, views_taken=6),
        "no manipulation left": _situation(tall, {"+y": 0.9}, views_taken=6, manipulations_left=0),
        "two views left": _situation(block, {"-x": 0.5}, views_taken=18),
        "nothing observable": _situation(block, {}, observable=lambda d: False, views_taken=3),
        "squat, after a knock": _situation(
            block,
            {"contact": 0.9},
            views_taken=8,
            last_manipulation={"kind": "knock_over", "outcome": "slid", "direction": [1.0, 0.0, 0.0]},
        ),
    }


def _spec(obj, s) -> bool:
    """The issue's rules for an answer in shape, from the situation alone."""
    if not isinstance(obj, dict) or not isinstance(obj.get("decision"), str):
        return False
    observable = {r["name"] for r in s.regions if r["observable"] and not r["contact"]}
    reason = obj.get("reason")
    if not (
        isinstance(reason, str)
        and len(reason) <= 160
        and all(ch.isascii() and (ch.isalnum() or ch in " ,.;:()+-/%'=<>") for ch in reason)
    ):
        return False

    def num(v, allowed):
        return isinstance(v, (int, float)) and not isinstance(v, bool) and any(v == a for a in allowed)

    d = obj["decision"]
    if d == "views":
        t = obj.get("targets")
        return (
            set(obj) == {"decision", "targets", "n_views", "distance_m", "min_spacing_m", "reason"}
            and bool(observable)
            and s.views_left >= 1
            and isinstance(t, list)
            and 1 <= len(t) <= min(4, len(observable))
            and all(isinstance(x, str) and x in observable for x in t)
            and num(obj["n_views"], range(1, min(4, s.views_left) + 1))
            and num(obj["distance_m"], [round(min(max(f * s.kappa_r, 0.15), 0.5), 2) for f in (0.8, 1.0, 1.25)])
            and num(obj["min_spacing_m"], [round(min(f * s.kappa_m, 0.3), 2) for f in (0.5, 1.0, 2.0)])
        )
    if d == "manipulation":
        allowed = s.manipulation_allowed and s.manipulations_left > 0 and s.views_left > s.reperception_views
        kinds = {"push"} | ({"knock_over"} if s.can_topple else set()) | ({"reorient"} if s.can_reorient else set())
        dirs = {"auto", "+x", "-x", "+y", "-y"} | ({"last"} if (s.last_manipulation or {}).get("direction") else set())
        return (
            allowed
            and set(obj) == {"decision", "kind", "direction", "contact_height", "reason"}
            and isinstance(obj["kind"], str)
            and obj["kind"] in kinds
            and isinstance(obj["direction"], str)
            and obj["direction"] in dirs
            and num(obj["contact_height"], [0.5, 0.67, 0.8, 0.9])
        )
    return d == "stop" and set(obj) == {"decision", "reason"}


_REASONS = ["most uncertain", "", "x" * 160, "x" * 161, 'say "hi"', "naïve", "a\nb", "r_1", "ok (omega 0.9)"]
_EXTRA = [None, ("note", "x"), ("constraints", {})]


def _draw(rng: np.random.Generator, s) -> dict:
    c = A.choices(s)
    names = [r["name"] for r in s.regions]
    pick = lambda xs: xs[int(rng.integers(len(xs)))]
    d = pick(["views", "manipulation", "stop", "stop", "VIEWS", "look", None])
    obj: dict = {"decision": d, "reason": pick(_REASONS)}
    if d in ("views", "VIEWS", "look") or rng.uniform() < 0.1:
        k = int(rng.integers(0, 7))
        obj["targets"] = pick(
            [[pick(list(c.regions) or names) for _ in range(k)], [pick(names) for _ in range(k)], "+x", [[1, 0, 0]]]
        )
        obj["n_views"] = pick([1, 2, 3, 4, 0, 5, s.views_left, s.views_left + 1, 2.0, True, "2", None])
        obj["distance_m"] = pick([*c.distances, *c.distances, 0.31, 0.0, math.nan, 1, None])
        obj["min_spacing_m"] = pick([*c.spacings, *c.spacings, 0.07, -0.1, False])
    if d == "manipulation" or rng.uniform() < 0.1:
        obj["kind"] = pick(["knock_over", "push", "reorient", "throw", 1])
        obj["direction"] = pick(["auto", "last", "+x", "-y", "+z", [1.0, 0.0, 0.0], None])
        obj["contact_height"] = pick([0.5, 0.67, 0.8, 0.9, 0.66, 1.0, True])
    if rng.uniform() < 0.15 and len(obj) > 2:
        obj.pop(pick([k for k in obj if k != "decision"]))
    extra = pick(_EXTRA)
    if extra:
        obj[extra[0]] = extra[1]
    return obj


def _in_shape(u: Understanding, s) -> bool:
    """What the planner relies on: observable targets with the situation's directions, counts
    within the budget, a manipulation the object allows."""
    by_name = {r["name"]: r for r in s.regions}
    if u.decision == "views":
        return (
            bool(u.targets)
            and all(
                by_name[t.region]["observable"] and np.allclose(t.direction, by_name[t.region]["direction"])
                for t in u.targets
            )
            and 1 <= u.constraints.n_views <= min(4, s.views_left)
        )
    if u.decision == "manipulation":
        return u.manipulation.kind != "knock_over" or s.can_topple
    return True


@pytest.mark.parametrize("name", list(_situations()))
def test_the_sent_schema_the_validator_and_the_spec_agree(name):
    s = _situations()[name]
    schema = A.answer_schema(s)
    jsonschema.Draft202012Validator.check_schema(schema)
    check = jsonschema.Draft202012Validator(schema)
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    accepted = 0
    for _ in range(800):
        obj = _draw(rng, s)
        want = _spec(obj, s)
        sent_ok = check.is_valid(obj)
        try:
            u = A.to_understanding(A.parse(obj, s), s)
            valid = True
        except ValueError:
            valid = False
        assert want == sent_ok == valid, (obj, want, sent_ok, valid)
        if valid:
            accepted += 1
            assert _in_shape(Understanding.model_validate(u.model_dump()), s), obj
    assert 15 < accepted < 700  # both sides of the boundary were drawn


def test_decisions_the_situation_rules_out_are_not_offered():
    S = _situations()
    assert A.choices(S["tall, all open"]).decisions == ("views", "manipulation", "stop")
    assert A.choices(S["no manipulation left"]).decisions == ("views", "stop")
    assert A.choices(S["nothing observable"]).decisions == ("manipulation", "stop")
    assert A.choices(S["two views left"]).n_views == (1, 2)
    assert A.choices(S["squat, after a knock"]).directions[:2] == ("auto", "last")
    assert "knock_over" not in A.choices(S["squat, after a knock"]).kinds  # the block cannot topple
    only_stop = _situation(_estimate("block"), {}, observable=lambda d: False, manipulations_left=0)
    assert A.answer_schema(only_stop)["properties"]["decision"] == {"const": "stop", "type": "string"}


def test_region_names_become_the_situations_directions_and_last_the_last_direction():
    s = _situations()["squat, after a knock"]
    obs = [r for r in s.regions if r["observable"] and not r["contact"]]
    u = A.to_understanding(
        A.parse(
            {
                "decision": "views",
                "targets": [obs[1]["name"], obs[0]["name"], obs[1]["name"]],
                "n_views": 2,
                "distance_m": A.choices(s).distances[0],
                "min_spacing_m": A.choices(s).spacings[-1],
                "reason": "r",
            },
            s,
        ),
        s,
    )
    assert [t.region for t in u.targets] == [obs[1]["name"], obs[0]["name"]]  # a repeat adds nothing
    assert np.allclose(u.targets[0].direction, np.asarray(obs[1]["direction"]) / np.linalg.norm(obs[1]["direction"]))
    assert u.constraints.distance_m == A.choices(s).distances[0]
    m = A.to_understanding(
        A.parse(
            {"decision": "manipulation", "kind": "push", "direction": "last", "contact_height": 0.8, "reason": ""}, s
        ),
        s,
    )
    assert m.manipulation.direction == [1.0, 0.0, 0.0] and m.targets[0].region == "contact"
    auto = A.parse(
        {"decision": "manipulation", "kind": "reorient", "direction": "auto", "contact_height": 0.5, "reason": ""}, s
    )
    assert A.to_understanding(auto, s).manipulation.direction is None


def test_the_longest_answer_bounds_every_reply_and_is_reached():
    s = _situations()["tall, all open"]
    schema = A.answer_schema(s)
    c = A.choices(s)
    widest = max(c.regions, key=len)
    biggest = {
        "decision": "views",
        "targets": [widest] * 4,
        "n_views": max(c.n_views),
        "distance_m": max(c.distances, key=lambda v: len(json.dumps(v))),
        "min_spacing_m": max(c.spacings, key=lambda v: len(json.dumps(v))),
        "reason": "x" * A.REASON_CHARS,
    }
    assert A.parse(biggest, s)
    # by hand: the views branch is the longest; one space after each ':' and ','
    assert A.longest(schema) == len(json.dumps(biggest)) == len(json.dumps(biggest, separators=(", ", ": ")))
    rng = np.random.default_rng(0)
    for _ in range(300):
        obj = _draw(rng, s)
        try:
            A.parse(obj, s)
        except ValueError:
            continue
        assert len(json.dumps(obj)) <= A.longest(schema)
    assert A.max_tokens(schema) >= A.longest(schema)
    with pytest.raises(ValueError, match="unbounded"):
        A.longest({"type": "string"})


def test_a_reply_cut_short_falls_back_at_once_with_that_reason():
    pytest.importorskip("openai", reason="pip install -e '.[llm]'")
    from air_embodied.agent.llm import LLMConfig, OpenAIReasoner
    from air_embodied.agent.planner import reasoner_summary

    sent = []

    def create(**kw):
        sent.append(kw)
        msg = SimpleNamespace(content='{"decision": "views", "targ', tool_calls=None)
        return SimpleNamespace(choices=[SimpleNamespace(message=msg, finish_reason="length")], usage=None)

    client = SimpleNamespace(chat=SimpleNamespace(completions=SimpleNamespace(create=create)))
    s = _situations()["tall, all open"]
    r = OpenAIReasoner(LLMConfig(model="m"), client=client)
    u = r.decide(s)
    assert len(sent) == 1  # no fix round: the same limit would cut the answer again
    assert sent[0]["max_tokens"] == A.max_tokens(A.answer_schema(s))
    assert sent[0]["response_format"]["json_schema"]["schema"] == A.answer_schema(s)
    fb = r.transcript[-1]
    assert fb["event"] == "fallback" and fb["kind"] == "cut_short" and "max_tokens" in fb["reason"]
    assert "rule fallback" in u.reason
    summary = reasoner_summary([{"llm": r.transcript, "reason_s": 1.0}, {"reason_s": 3.0}], "openai")
    assert summary["reasoner_valid"] == 1 and summary["reasoner_fallbacks"] == {"cut_short": 1}
    assert summary["reasoner_s_median"] == 2.0
