"""Selection rules: which of the M drafts runs (``--policy.selection``), one registry entry per rule.

A rule declares what it reads (`SelectionRule.verifies`: the verify pass's scores; `needs_confidence`: the
drafters' own confidence; `uses_tail`: the previous chunk's unexecuted steps), checks its own config fields at
config time (`validate`), picks among the drafts (`pick`) and, for adaptive M, says when the first drafts are
enough (`adaptive_test`). The model runs what the rule asks for and hands it a `Candidates`; the rule returns a
`Choice`. The math is pure torch (verifier.py); a rule never touches the model.

Adding a rule is one class here, decorated with `@register` (and its test): `ADVLAConfig.selection` accepts
every registered name and `validate` runs from `ADVLAConfig.__post_init__`.

The dependency runs one way: configuration_advla.py imports this module (to build its `Selection` literal and
validate), and this module never imports the config. A rule reads only the fields `RuleSettings` declares; the
config satisfies that protocol (tests/test_selection.py checks both, and that no rule reads anything else).

    rule = rule_for(config.selection)
    choice = rule.pick(Candidates(drafts, scores, confidence, tail), config)  # choice.actions (B, H, A)
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar, NamedTuple, Protocol

import torch
from torch import Tensor

from .verifier import coherence_distances, draft_spread, fused_scores, select_drafts



class RuleSettings(Protocol):
    """The config fields a rule reads (`ADVLAConfig` has each under the same name; docs/configuration.md)."""

    selection: str  # the rule's own name
    selection_k: int  # K of selection=kth
    num_drafts: int  # M
    adaptive_drafts: int  # m0 of adaptive M (0: off)
    draft_agreement: float  # adaptive M: mean pairwise squared distance that suffices
    coherence_threshold: float  # adaptive M with selection=coherent: distance to the tail that suffices
    fusion_weight: float  # w of selection=fused
    verify_rounds: int  # refine rounds after the verify pass
    drafter: str  # flow | masked | both
    chunk_size: int  # H
    n_action_steps: int  # steps executed per chunk
    action_frame: str  # absolute | chunk_relative


@dataclass
class Candidates:
    """What a rule picks from: the drafts of B samples and what the model measured of them."""

    drafts: Tensor  # (B, M, H, A) normalized actions
    scores: Tensor | None = None  # (B, M) verify scores, higher = better (None: the rule skipped the verify pass)
    confidence: Tensor | None = None  # (B, M) the drafter's own confidence (nats/token; NaN: a flow draft)
    tail: Tensor | None = None  # (B, T, A) the previous chunk's unexecuted steps (None: an episode's first chunk)
    generator: torch.Generator | None = None  # for rules that draw (``random``)


@dataclass
class Choice:
    """A rule's pick: the chunk to execute and, where it is one of the drafts, which."""

    actions: Tensor  # (B, H, A)
    index: Tensor | None = None  # (B,) the executed draft (None: a mean, not one of the drafts)
    margin: Tensor | None = None  # (B,) ranking score of the best minus the second best
    coherence: Tensor | None = None  # (B,) the executed draft's distance to the tail


class Acceptance(NamedTuple):
    """Adaptive M's verdict on the first m0 drafts of each sample."""

    agree: Tensor  # (B,) bool: these drafts are enough, no more are drafted for the sample
    index: Tensor | None  # (B,) which of them an agreeing sample runs (None: the first, unverified)
    coherence: Tensor | None  # (B,) that draft's distance to the tail (rules that read one)


AdaptiveTest = Callable[[Tensor], Acceptance]  # first drafts (B, m0, H, A) -> Acceptance


def take(drafts: Tensor, index: Tensor) -> Tensor:
    """drafts (B, M, H, A), index (B,) -> the indexed draft of each sample (B, H, A)."""
    return drafts[torch.arange(drafts.shape[0], device=drafts.device), index]


class SelectionRule:
    """One value of ``--policy.selection``. Subclasses set `name` and implement `pick`."""

    name: ClassVar[str] = ""
    needs_confidence: ClassVar[bool] = False  # reads Candidates.confidence (the drafters' own)
    uses_tail: ClassVar[bool] = False  # reads Candidates.tail: the policy keeps the previous chunk's rest for it
    executes_a_draft: ClassVar[bool] = True  # Choice.actions is the draft Choice.index names (False: a mean)
    min_adaptive_drafts: ClassVar[int] = 2  # the smallest `adaptive_drafts` its adaptive test can decide on
    adaptive_reason: ClassVar[str] = "agreement needs two drafts;"

    def verifies(self, tail: Tensor | None) -> bool:
        """Whether the model runs the verify pass (and `verify_rounds`) before `pick`."""
        return True

    def validate(self, config: RuleSettings) -> None:
        """Refuse field values this rule cannot run, naming the field and the fix (`ADVLAConfig.__post_init__`)."""
        self.validate_adaptive(config)
        if config.coherence_threshold:
            raise ValueError(
                f"`coherence_threshold`={config.coherence_threshold} applies to selection='coherent' with "
                f"adaptive_drafts only; got selection={config.selection!r}. Set --policy.coherence_threshold=0 or "
                "--policy.selection=coherent."
            )

    def validate_adaptive(self, config: RuleSettings) -> None:
        low, m = self.min_adaptive_drafts, config.adaptive_drafts
        if m and not low <= m < config.num_drafts:
            raise ValueError(
                f"`adaptive_drafts` must be 0 (off) or in [{low}, num_drafts) ({self.adaptive_reason} at num_drafts "
                f"it would never save one). Got adaptive_drafts={m}, num_drafts={config.num_drafts}."
            )

    def pick(self, c: Candidates, config: RuleSettings) -> Choice:
        raise NotImplementedError

    def adaptive_test(self, config: RuleSettings, tail: Tensor | None) -> AdaptiveTest | None:
        """Adaptive M's acceptance test (None: draft all M). Default: the drafts agree, mean pairwise squared
        distance <= `draft_agreement`; an agreeing sample runs its first draft unverified."""
        return lambda first: Acceptance(draft_spread(first) <= config.draft_agreement, None, None)

    def chunk_refusal(self, config: RuleSettings) -> str | None:
        """Why plain served chunks (`ExecutionMode.CHUNK`) cannot run this rule, with the fix; None: they can."""
        return None


RULES: dict[str, SelectionRule] = {}


def register(cls: type[SelectionRule]) -> type[SelectionRule]:
    """Class decorator: make `cls.name` a value of ``--policy.selection``."""
    if not cls.name or cls.name in RULES:
        raise ValueError(f"A selection rule needs a new, non-empty `name`; got {cls.name!r} (taken: {list(RULES)}).")
    RULES[cls.name] = cls()
    return cls


def rule_for(name: str) -> SelectionRule:
    """The registered rule called `name`; raises naming the registered ones."""
    rule = RULES.get(name)
    if rule is None:
        raise ValueError(f"`selection` must be one of {list(RULES)}. Got {name!r}.")
    return rule


# ---- rules that rank the drafts by the verifier ---------------------------------------------------------------


class RankingRule(SelectionRule):
    """Pick by `verifier.select_drafts(ranking, order)` over the verify scores (`ranking` may re-weight them)."""

    order: ClassVar[str] = "argmin"

    def ranking(self, c: Candidates, config: RuleSettings) -> Tensor:
        return c.scores  # (B, M)

    def pick(self, c: Candidates, config: RuleSettings) -> Choice:
        sel = select_drafts(self.ranking(c, config), self.order, k=config.selection_k, generator=c.generator,
                            drafts=c.drafts)
        return Choice(actions=take(c.drafts, sel.index), index=sel.index, margin=sel.margin)


@register
class Argmin(RankingRule):
    """The lowest perplexity (the paper's rule)."""

    name = "argmin"


@register
class Kth(RankingRule):
    """The `selection_k`-th lowest perplexity (1 = argmin)."""

    name, order = "kth", "kth"

    def validate(self, config: RuleSettings) -> None:
        super().validate(config)
        if config.selection_k > config.num_drafts:
            raise ValueError(
                f"`selection_k` must be <= `num_drafts` for selection='kth'. Got selection_k={config.selection_k}, "
                f"num_drafts={config.num_drafts}; raise --policy.num_drafts or lower --policy.selection_k."
            )


@register
class Random(RankingRule):
    """A uniformly random draft (the generator's), verification logged only."""

    name, order = "random", "random"


@register
class First(RankingRule):
    """Draft 0: diffusion-only with verification logged."""

    name, order = "first", "first"


@register
class VerifiedConsensus(RankingRule):
    """The most central draft among the better half by perplexity (`verifier.select_drafts`)."""

    name, order = "verified_consensus", "verified_consensus"


@register
class VerifiedMean(RankingRule):
    """The mean of the better half, ceil(M/2) drafts, by perplexity: not one of the drafts."""

    name = "verified_mean"
    executes_a_draft = False

    def pick(self, c: Candidates, config: RuleSettings) -> Choice:
        sel = select_drafts(c.scores, "argmin", k=config.selection_k, generator=c.generator, drafts=c.drafts)
        keep = sel.rank_order[:, : (c.drafts.shape[1] + 1) // 2]  # (B, ceil(M/2))
        actions = c.drafts.gather(1, keep[..., None, None].expand(-1, -1, *c.drafts.shape[2:])).mean(1)
        return Choice(actions=actions, index=sel.index, margin=sel.margin)


# ---- rules that skip the verify pass, or read more than its scores ------------------------------------------


@register
class DraftMean(SelectionRule):
    """The mean of all M drafts, no verify pass (a baseline that averages the drafter's noise)."""

    name = "draft_mean"
    executes_a_draft = False

    def verifies(self, tail: Tensor | None) -> bool:
        return False

    def pick(self, c: Candidates, config: RuleSettings) -> Choice:
        return Choice(actions=c.drafts.mean(1))

    def validate(self, config: RuleSettings) -> None:
        super().validate(config)
        if config.verify_rounds:
            raise ValueError(
                "`verify_rounds` needs verified drafts, but selection='draft_mean' never verifies. Set "
                "--policy.verify_rounds=0 or another --policy.selection."
            )


@register
class Fused(RankingRule):
    """The highest verify score + `fusion_weight` * the drafter's own confidence (`verifier.fused_scores`)."""

    name = "fused"
    needs_confidence = True

    def ranking(self, c: Candidates, config: RuleSettings) -> Tensor:
        if c.confidence is None:
            raise ValueError("selection='fused' needs the drafts' confidence (draft_with_confidence).")
        return fused_scores(c.scores, c.confidence, config.fusion_weight)

    def validate(self, config: RuleSettings) -> None:
        super().validate(config)
        if config.drafter == "flow":
            raise ValueError(
                "`selection='fused'` combines the verifier with the drafter's own confidence, and flow drafts have "
                "none (the expert gives no likelihood of its draft). Got drafter='flow'; use --policy.drafter=both "
                "or masked (a checkpoint trained with them), or another --policy.selection."
            )
        if config.verify_rounds:
            raise ValueError(
                "`verify_rounds` re-drafts with the flow expert, whose drafts have no confidence for "
                "selection='fused'. Set --policy.verify_rounds=0 or another --policy.selection."
            )


@register
class Coherent(Argmin):
    """Backward coherence: an episode's first chunk by the verifier (argmin), every later one the draft nearest
    the previous chunk's unexecuted steps (`verifier.coherence_distances`), with no verify pass."""

    name = "coherent"
    uses_tail = True
    min_adaptive_drafts = 1
    adaptive_reason = "with selection='coherent' one draft can agree with the plan;"

    def verifies(self, tail: Tensor | None) -> bool:
        return tail is None

    def pick(self, c: Candidates, config: RuleSettings) -> Choice:
        if c.tail is None:
            return super().pick(c, config)
        dist = coherence_distances(c.drafts, c.tail.to(c.drafts.device))  # (B, M)
        index = dist.argmin(1)
        return Choice(actions=take(c.drafts, index), index=index, coherence=take(dist, index))

    def adaptive_test(self, config: RuleSettings, tail: Tensor | None) -> AdaptiveTest | None:
        """After the first chunk: the nearest of the first drafts runs if it is within `coherence_threshold` of
        the tail. An episode's first chunk (no tail) drafts all M and is verified."""
        if tail is None:
            return None

        def test(first: Tensor) -> Acceptance:
            dist = coherence_distances(first, tail.to(first.device))  # (B, m0)
            index = dist.argmin(1)
            return Acceptance(dist.min(1).values <= config.coherence_threshold, index, take(dist, index))

        return test

    def validate(self, config: RuleSettings) -> None:
        self.validate_adaptive(config)
        if config.n_action_steps >= config.chunk_size:
            raise ValueError(
                "selection='coherent' picks the draft nearest the previous chunk's unexecuted steps, and with "
                f"n_action_steps={config.n_action_steps} >= chunk_size={config.chunk_size} nothing is left "
                "unexecuted. Lower --policy.n_action_steps (e.g. chunk_size // 2) or pick another --policy.selection."
            )
        if config.action_frame != "absolute":
            raise ValueError(
                f"selection='coherent' compares a draft with the previous chunk's tail, which needs one action frame "
                f"for both; action_frame={config.action_frame!r} makes each chunk relative to its own start state. "
                "Use --policy.action_frame=absolute or pick another --policy.selection."
            )
        if config.verify_rounds:
            raise ValueError(
                f"selection='coherent' does not combine with `verify_rounds`={config.verify_rounds} (coherent chunks "
                "are chosen without a verify pass). Set --policy.verify_rounds=0 or pick another --policy.selection."
            )
        if config.adaptive_drafts and not config.coherence_threshold:
            raise ValueError(
                f"selection='coherent' with adaptive_drafts={config.adaptive_drafts} needs `coherence_threshold` > 0 "
                "(the distance to the plan under which the first drafts are enough; at 0 they never are). Set "
                "--policy.coherence_threshold (e.g. a high quantile of the `coherence_distance` diagnostics of a "
                "fixed-M coherent run) or --policy.adaptive_drafts=0."
            )

    def chunk_refusal(self, config: RuleSettings) -> str | None:
        return (
            "selection='coherent' runs the draft nearest the previous chunk's unexecuted steps, and plain chunks "
            "never tell the policy which steps those are (the engine may replace the queue from the new "
            "observation's cursor). Serve it with RTC, where they arrive as prev_chunk_left_over: "
            "`lerobot-rollout --inference.type=rtc`, or `lerobot-policy-server --execution.supported_modes="
            "'[rtc_guided]'` with `lerobot-rollout --inference.type=remote --inference.mode=rtc_guided`; or run "
            "`--inference.type=sync`, or pick another --policy.selection."
        )


__all__ = ["RULES", "Acceptance", "AdaptiveTest", "Candidates", "Choice", "RankingRule", "RuleSettings",
           "SelectionRule", "register", "rule_for", "take"]
