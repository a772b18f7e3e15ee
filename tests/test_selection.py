"""The registry of selection rules (selection.py): every rule registered, validated at config time, and keeping
its contract; a rule registered here, in the test alone, is selectable, validated and served like the built-in
ones (adding a rule touches selection.py and its test, no other file)."""

from __future__ import annotations

from typing import get_args

import pytest
import torch
from helpers import ACTION_DIM, raw_batch, tiny_config

from lerobot_policy_advla import ADVLAPolicy, make_advla_pre_post_processors
from lerobot_policy_advla.configuration_advla import Selection
from lerobot_policy_advla.selection import (RULES, Acceptance, Candidates, Choice, RuleSettings, SelectionRule,
                                            register, rule_for, take)

# the smallest valid config of each built-in rule: a rule without an entry here fails `test_every_rule_...`
VALID = {
    "argmin": {}, "kth": {"selection_k": 2}, "random": {}, "first": {}, "verified_consensus": {},
    "verified_mean": {}, "draft_mean": {}, "fused": {"drafter": "both"},
    "coherent": {"n_action_steps": 4, "chunk_size": 8},
}


def _candidates(B=3, M=5, H=6, tail=False, seed=0) -> Candidates:
    g = torch.Generator().manual_seed(seed)
    drafts = torch.randn(B, M, H, ACTION_DIM, generator=g)
    confidence = torch.randn(B, M, generator=g)
    confidence[:, 0] = float("nan")  # a flow draft: no confidence of its own
    return Candidates(drafts, scores=torch.randn(B, M, generator=g), confidence=confidence,
                      tail=torch.randn(B, 2, ACTION_DIM, generator=g) if tail else None,
                      generator=torch.Generator().manual_seed(1))


def test_every_rule_is_registered_accepted_by_the_config_and_valid_in_its_smallest_config():
    assert tuple(RULES) == get_args(Selection) == tuple(VALID)  # the CLI's choices are the registry's
    for name, fields in VALID.items():
        cfg = tiny_config(selection=name, num_drafts=5, **fields)
        assert rule_for(cfg.selection).name == name
    with pytest.raises(ValueError, match=r"`selection` must be one of \['argmin', 'kth'.*Got 'best'"):
        tiny_config(selection="best")


@pytest.mark.parametrize("name", list(VALID))
@pytest.mark.parametrize("tail", [False, True])
def test_rule_contract(name, tail):
    """A pick is (B, H, A) actions; an index (B,) within the M drafts whose draft is what runs, unless the rule
    says it executes a mean; coherence only from a rule that reads the tail, and only with one."""
    rule = rule_for(name)
    cfg = tiny_config(selection=name, num_drafts=5, **VALID[name])
    c = _candidates(tail=tail)
    if not rule.verifies(c.tail):
        c.scores = None  # what the model hands a rule that skips the verify pass
    choice = rule.pick(c, cfg)
    B, M, H, A = c.drafts.shape
    assert isinstance(choice, Choice) and choice.actions.shape == (B, H, A)
    if choice.index is not None:
        assert choice.index.shape == (B,) and bool(((choice.index >= 0) & (choice.index < M)).all())
    if rule.executes_a_draft:
        assert choice.index is not None and torch.equal(choice.actions, take(c.drafts, choice.index))
    assert (choice.coherence is not None) == (rule.uses_tail and tail)
    assert rule.verifies(None) == (name != "draft_mean")  # an episode's first chunk is verified by all but one


def test_rules_pick_what_they_say():
    c = _candidates(M=6)
    best = c.scores.argsort(1, descending=True)
    cfg = tiny_config(num_drafts=6, selection_k=3, drafter="both", fusion_weight=0.0)
    assert torch.equal(rule_for("argmin").pick(c, cfg).index, best[:, 0])
    assert torch.equal(rule_for("kth").pick(c, cfg).index, best[:, 2])
    assert torch.equal(rule_for("first").pick(c, cfg).index, torch.zeros(3, dtype=torch.long))
    assert torch.equal(rule_for("fused").pick(c, cfg).index, best[:, 0])  # weight 0: argmin's choice
    half = c.drafts.gather(1, best[:, :3, None, None].expand(-1, -1, *c.drafts.shape[2:])).mean(1)
    torch.testing.assert_close(rule_for("verified_mean").pick(c, cfg).actions, half)
    torch.testing.assert_close(rule_for("draft_mean").pick(c, cfg).actions, c.drafts.mean(1))
    c.tail = c.drafts[:, 4, :2].clone()  # draft 4 continues the plan exactly
    coherent = rule_for("coherent").pick(c, cfg)
    assert coherent.index.tolist() == [4, 4, 4] and coherent.coherence.tolist() == [0.0, 0.0, 0.0]


@pytest.mark.parametrize("fields, match", [
    ({"selection": "kth", "selection_k": 5, "num_drafts": 4}, "selection_k"),
    ({"selection": "fused"}, "drafter='flow'"),
    ({"selection": "fused", "drafter": "both", "verify_rounds": 1}, "verify_rounds"),
    ({"selection": "draft_mean", "verify_rounds": 1}, "never verifies"),
    ({"selection": "coherent", "n_action_steps": 8, "chunk_size": 8}, "n_action_steps"),
    ({"selection": "coherent", "n_action_steps": 4, "chunk_size": 8, "action_frame": "chunk_relative"},
     "action_frame"),
    ({"selection": "coherent", "n_action_steps": 4, "chunk_size": 8, "verify_rounds": 1}, "verify_rounds"),
    ({"selection": "coherent", "n_action_steps": 4, "chunk_size": 8, "adaptive_drafts": 2}, "coherence_threshold"),
    ({"selection": "argmin", "coherence_threshold": 0.1}, "coherence_threshold"),
    ({"selection": "argmin", "adaptive_drafts": 1}, r"in \[2, num_drafts\)"),
    ({"selection": "argmin", "adaptive_drafts": 8, "num_drafts": 8}, r"in \[2, num_drafts\)"),
])
def test_each_rule_refuses_its_own_bad_fields_at_config_time(fields, match):
    with pytest.raises(ValueError, match=match) as err:
        tiny_config(**fields)
    assert "--policy." in str(err.value) or "must be" in str(err.value)  # names the flag to change


def test_coherent_adaptive_m_may_start_from_one_draft():
    cfg = tiny_config(selection="coherent", n_action_steps=4, chunk_size=8, adaptive_drafts=1,
                      coherence_threshold=0.3)
    assert rule_for(cfg.selection).min_adaptive_drafts == 1


class _Last(SelectionRule):
    """A throwaway rule: the last draft, verified; reads the tail to show the policy keeps it for such a rule."""

    name = "test_last"
    uses_tail = True
    seen_tails: list = []

    def validate(self, config):
        super().validate(config)
        if config.num_drafts < 3:
            raise ValueError(f"selection='test_last' needs num_drafts >= 3. Got {config.num_drafts}; raise "
                             "--policy.num_drafts.")

    def pick(self, c, config):
        self.seen_tails.append(c.tail)
        index = torch.full((c.drafts.shape[0],), c.drafts.shape[1] - 1, dtype=torch.long)
        return Choice(actions=take(c.drafts, index), index=index)

    def chunk_refusal(self, config):
        return "test_last reads the tail; serve it with RTC."


@pytest.fixture
def last_rule():
    register(_Last)
    _Last.seen_tails = []
    yield RULES["test_last"]
    del RULES["test_last"]


def test_a_rule_registered_in_a_test_alone_is_selectable_validated_and_served(last_rule):
    with pytest.raises(ValueError, match="num_drafts >= 3"):
        tiny_config(selection="test_last", num_drafts=2)
    cfg = tiny_config(selection="test_last", num_drafts=4, chunk_size=8, n_action_steps=4)
    policy = ADVLAPolicy(cfg).eval()
    pre, _ = make_advla_pre_post_processors(cfg, dataset_stats=None)
    batch = pre(raw_batch(2, cfg.chunk_size, seed=1))
    out = policy.model.sample_actions(*policy.prepare_inputs(batch))
    assert out.chosen.tolist() == [3, 3] and out.scores.shape == (2, 4) and out.verify_passes == 1
    assert torch.equal(out.actions, out.drafts[:, 3])
    # the policy keeps the previous chunk's rest for a rule that reads it: none at the first chunk, then the tail
    for _ in range(cfg.n_action_steps + 1):
        policy.select_action(batch)
    assert last_rule.seen_tails[-2] is None and last_rule.seen_tails[-1].shape == (2, 4, ACTION_DIM)
    assert policy.serving_refusals()["chunk"] == "test_last reads the tail; serve it with RTC."
    with pytest.raises(ValueError, match="new, non-empty `name`"):
        register(_Last)  # a name is registered once


class _SecondOfFirst(_Last):
    """A throwaway rule whose adaptive test accepts sample 0's first drafts (running their second) and not sample 1's."""

    name = "test_second_of_first"

    def adaptive_test(self, config, tail):
        return lambda first: Acceptance(torch.tensor([True, False]), torch.tensor([1, 1]), None)


@pytest.fixture
def second_rule():
    register(_SecondOfFirst)
    yield RULES["test_second_of_first"]
    del RULES["test_second_of_first"]


def test_adaptive_m_runs_the_rules_own_acceptance_test(second_rule):
    """One adaptive-M routine for every rule: the accepted sample runs the draft the rule's test names among the
    first m0 (not the first draft), the other drafts all M and gets the rule's pick among them."""
    cfg = tiny_config(selection="test_second_of_first", num_drafts=4, adaptive_drafts=2)
    policy = ADVLAPolicy(cfg).eval()
    pre, _ = make_advla_pre_post_processors(cfg, dataset_stats=None)
    batch = pre(raw_batch(2, cfg.chunk_size, seed=1))
    out = policy.model.sample_actions(*policy.prepare_inputs(batch))
    assert out.agreed.tolist() == [True, False] and out.num_drafted.tolist() == [2, 4]
    assert out.chosen.tolist() == [1, 3] and out.drafts.shape[1] == 4
    assert torch.equal(out.actions[0], out.drafts[0, 1]) and torch.equal(out.actions[1], out.drafts[1, 3])


def test_adaptive_agreement_includes_its_threshold():
    """Adaptive M's tests accept at the threshold itself (`<=`): drafts at exactly the threshold's spread or
    distance agree. Exact arithmetic (values of 0, 1 and 2 in float32: spreads and distances are exact on any CPU),
    so this is the boundary test the golden cases cannot be (a threshold on a value there is a near-tie).
    Fails with `<` in either test (injected: `draft_spread(first) < config.draft_agreement` and
    `dist.min(1).values < config.coherence_threshold`)."""
    first = torch.zeros(2, 2, 3, ACTION_DIM)
    first[0, 1] = 1.0  # sample 0: drafts 0 and 1 apart everywhere, mean pairwise squared distance 1
    first[1, 1] = 2.0  # sample 1: 2 apart, spread 4
    flow = rule_for("argmin").adaptive_test(tiny_config(adaptive_drafts=2, draft_agreement=1.0), None)
    assert flow(first).agree.tolist() == [True, False]

    tail = torch.ones(2, 2, ACTION_DIM)  # sample 0's second draft continues it exactly; distances 1 and 0
    tail[1] = 3.0  # sample 1: distances 9 and 1
    coherent = rule_for("coherent").adaptive_test(
        tiny_config(selection="coherent", adaptive_drafts=1, coherence_threshold=1.0), tail)
    verdict = coherent(first)
    assert verdict.agree.tolist() == [True, True] and verdict.index.tolist() == [1, 1]
    assert verdict.coherence.tolist() == [0.0, 1.0]


# ---- the one-way dependency: the config imports the rules, the rules read a protocol ---------------------------


def test_selection_module_never_imports_the_config():
    """selection.py imports neither configuration_advla nor the package's config under any guard (TYPE_CHECKING
    included): the config knows the rules, the rules know only `RuleSettings`."""
    import ast
    import inspect

    import lerobot_policy_advla.selection as selection

    tree = ast.parse(inspect.getsource(selection))
    imported = [(n.module or "") for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
    imported += [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
    assert not [m for m in imported if "configuration" in m], imported
    assert "ADVLAConfig" not in {n.id for n in ast.walk(tree) if isinstance(n, ast.Name)}


def test_the_config_satisfies_rule_settings():
    """Every field `RuleSettings` declares is an `ADVLAConfig` field of that name (so the protocol stays true)."""
    import dataclasses

    from lerobot_policy_advla import ADVLAConfig

    fields = {f.name for f in dataclasses.fields(ADVLAConfig)}
    assert set(RuleSettings.__annotations__) <= fields, sorted(set(RuleSettings.__annotations__) - fields)


class _OnlySettings:
    """A config seen through `RuleSettings` alone: reading any other field raises AttributeError."""

    def __init__(self, cfg):
        for name in RuleSettings.__annotations__:
            setattr(self, name, getattr(cfg, name))


def _rule_configs(name):
    """The rule's smallest config, and its adaptive-M config where the rule has one."""
    rule = rule_for(name)
    yield tiny_config(selection=name, num_drafts=5, **VALID[name])
    extra = {"coherence_threshold": 0.5} if rule.uses_tail else {}
    try:
        yield tiny_config(selection=name, num_drafts=5, adaptive_drafts=rule.min_adaptive_drafts, **extra,
                          **VALID[name])
    except ValueError:
        pass  # the rule refuses adaptive M: nothing more to drive


@pytest.mark.parametrize("name", list(VALID))
def test_rules_read_only_the_settings_they_declare(name):
    """Each rule's validate, pick, adaptive test and chunk refusal run on a config that exposes only
    `RuleSettings`: a rule reading an undeclared field fails here with AttributeError naming it."""
    rule = rule_for(name)
    for cfg in _rule_configs(name):
        view = _OnlySettings(cfg)
        rule.validate(view)
        rule.chunk_refusal(view)
        for tail in (False, True):
            c = _candidates(tail=tail)
            rule.pick(c, view)
            test = rule.adaptive_test(view, c.tail)
            if test is not None and cfg.adaptive_drafts:
                test(c.drafts[:, : cfg.adaptive_drafts])
