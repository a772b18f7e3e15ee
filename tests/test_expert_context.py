"""`expert_context`: the expert cross-attends to the VLM's final prefix states (``final``, the paper) or, block by
block, to its own VLM layer's prefix states (``layers``, SmolVLA / pi0-style)."""

from __future__ import annotations

import pytest
import torch
from helpers import ACTION_DIM, randomize_expert, raw_batch, tiny_config

from lerobot_policy_advla import ADVLAConfig, make_advla_pre_post_processors
from lerobot_policy_advla import flow_matching as fm
from lerobot_policy_advla.expert import context_layers
from lerobot_policy_advla.modeling_advla import ADVLAPolicy

TOL = 1e-5  # float32 agreement of two computations of the same velocity / loss
MUTATION_MARGIN = 100  # a mutated context must move the output by >= this many tolerances
# 4 VLM layers and 4 expert blocks: every block on a different layer (context_layers -> [1, 2, 3, 4])
LAYERS = dict(expert_context="layers", tiny_num_layers=4, expert_num_layers=4)


def _policy(seed: int = 0, **overrides) -> ADVLAPolicy:
    torch.manual_seed(seed)
    policy = ADVLAPolicy(tiny_config(**overrides)).eval()
    randomize_expert(policy.model.expert)  # adaLN-Zero gates and out_proj start at 0: make the velocity non-trivial
    return policy


def _inputs(policy: ADVLAPolicy, seed: int = 1):
    pre, _ = make_advla_pre_post_processors(policy.config, dataset_stats=None)
    batch = pre(raw_batch(2, policy.config.chunk_size, seed=seed))
    return batch, tuple(policy.prepare_inputs(batch))


def _layer_states(policy: ADVLAPolicy, images, ids, mask) -> tuple[list[torch.Tensor], torch.Tensor]:
    """Independently of the model's code path: transformers' own per-layer outputs over the prefix (VLM layers
    1 .. L, the last one after the final norm), and the prefix pad mask."""
    model = policy.model
    embeds, pad_mask = model.embed_prefix(images, ids, mask)
    out = model.backbone.text_model(inputs_embeds=embeds, attention_mask=pad_mask.long(),
                                    position_ids=model.positions(pad_mask), output_hidden_states=True)
    return [*out.hidden_states[1:-1], out.last_hidden_state], pad_mask


def _velocity(expert, ctx, seed: int = 3) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    B = ctx.attn_mask.shape[0]
    x_t = torch.randn(B * 2, expert.step_embed.shape[0], ACTION_DIM, generator=g)  # 2 drafts per sample
    return expert(x_t, torch.rand(B * 2, generator=g), ctx)  # (B*2, H, A)


def test_context_layers_are_evenly_spaced_and_end_at_the_final_layer():
    assert context_layers(4, 4) == [1, 2, 3, 4]
    assert context_layers(24, 4) == [6, 12, 18, 24]
    assert context_layers(2, 4) == [1, 1, 2, 2]
    assert context_layers(32, 6) == [6, 11, 16, 22, 27, 32]
    with pytest.raises(ValueError, match="Expected >= 1"):
        context_layers(0, 4)


def test_bad_expert_context_is_rejected_naming_the_allowed_values():
    with pytest.raises(ValueError, match=r"`expert_context` must be one of \['final', 'layers'\]\. Got 'per_layer'"):
        ADVLAConfig(expert_context="per_layer")
    assert ADVLAConfig().expert_context == "final"  # the paper's design stays the default


def test_per_block_expert_refuses_a_single_context_tensor():
    policy = _policy(**LAYERS)
    f_c = torch.randn(2, 5, policy.model.backbone.hidden_size)
    with pytest.raises(ValueError, match="expected 4, got one tensor"):
        policy.model.expert.encode_context(f_c, torch.ones(2, 5, dtype=torch.bool))


@torch.no_grad()
def test_layers_expert_with_every_block_on_the_final_layer_equals_final():
    """Same weights (each block's projection = the shared one) and every block fed f_c: the two designs agree."""
    final, layers = _policy(seed=0), _policy(seed=0, expert_context="layers")
    state = dict(final.state_dict())
    shared = {k: v for k, v in state.items() if k.startswith("model.expert.ctx_proj.")}
    for k, v in shared.items():
        state.pop(k)
        for i in range(len(layers.model.expert.blocks)):
            state[k.replace("ctx_proj.", f"ctx_projs.{i}.")] = v
    layers.load_state_dict(state, strict=True)
    _, (images, ids, mask) = _inputs(final)
    f_c, pad_mask = _layer_states(final, images, ids, mask)
    f_c = f_c[-1]
    v_final = _velocity(final.model.expert, final.model.expert.encode_context(f_c, pad_mask))
    n = len(layers.model.expert.blocks)
    v_layers = _velocity(layers.model.expert, layers.model.expert.encode_context([f_c] * n, pad_mask))
    torch.testing.assert_close(v_layers, v_final, atol=TOL, rtol=0)
    assert v_final.abs().max() > MUTATION_MARGIN * TOL  # a non-trivial velocity, not two zeros


@torch.no_grad()
def test_layers_prefill_feeds_each_block_its_own_vlm_layer_not_the_final_one():
    """The bug: every block fed the final layer (the `final` design under a `layers` name), or two layers swapped.

    The prefill's cached expert context must equal the one built from transformers' own per-layer outputs at
    `context_layers`, and both mutations must change the drafts' velocity by far more than the tolerance."""
    policy = _policy(**LAYERS)
    model = policy.model
    _, (images, ids, mask) = _inputs(policy)
    states, pad_mask = _layer_states(policy, images, ids, mask)
    picked = [states[i - 1] for i in context_layers(len(states), len(model.expert.blocks))]
    assert context_layers(len(states), len(model.expert.blocks)) == [1, 2, 3, 4]
    prefix = model.prefill(images, ids, mask)
    expected = model.expert.encode_context(picked, pad_mask)
    for got_k, want_k in zip(prefix.context.keys, expected.keys, strict=True):
        torch.testing.assert_close(got_k, want_k, atol=TOL, rtol=0)
    v = _velocity(model.expert, prefix.context)
    torch.testing.assert_close(v, _velocity(model.expert, expected), atol=TOL, rtol=0)
    all_final = model.expert.encode_context([states[-1]] * len(picked), pad_mask)
    swapped = model.expert.encode_context([picked[1], picked[0], *picked[2:]], pad_mask)
    for name, ctx in (("every block on the final layer", all_final), ("layers 1 and 2 swapped", swapped)):
        moved = (_velocity(model.expert, ctx) - v).abs().max()
        assert moved > MUTATION_MARGIN * TOL, f"{name}: the velocity moved by only {moved:.2e}"


def test_layers_training_loss_uses_the_per_layer_context():
    """L_FM of `compute_loss` (fixed noise and time) equals the loss recomputed from transformers' per-layer
    outputs; fed every block the final layer instead, it differs by far more than the tolerance."""
    policy = _policy(**LAYERS)
    model = policy.model
    batch, (images, ids, mask) = _inputs(policy)
    actions = batch["action"]
    g = torch.Generator().manual_seed(5)
    noise, time = torch.randn(actions.shape, generator=g), torch.rand(actions.shape[0], generator=g)
    with torch.no_grad():
        loss = model.compute_loss(images, ids, mask, actions, batch["action_is_pad"], noise=noise, time=time)["loss_fm"]
        states, pad_mask = _layer_states(policy, images, ids, mask)
        picked = [states[i - 1] for i in context_layers(len(states), len(model.expert.blocks))]

        def fm_loss(context):
            v = model.expert(fm.interpolate(actions, noise, time), time, model.expert.encode_context(context, pad_mask))
            return fm.masked_mse(v, fm.velocity_target(actions, noise), batch["action_is_pad"])

        torch.testing.assert_close(loss, fm_loss(picked), atol=TOL, rtol=0)
        assert (loss - fm_loss([states[-1]] * len(picked))).abs() > MUTATION_MARGIN * TOL


def test_layers_checkpoint_round_trip_keeps_the_field_and_is_bit_exact(tmp_path):
    policy = _policy(**LAYERS)
    batch, _ = _inputs(policy)
    policy.save_pretrained(tmp_path)
    loaded = ADVLAPolicy.from_pretrained(tmp_path)
    assert loaded.config.expert_context == "layers"
    sd0, sd1 = policy.state_dict(), loaded.state_dict()
    assert sd0.keys() == sd1.keys() and any(".ctx_projs.3." in k for k in sd0)
    assert all(torch.equal(sd0[k], sd1[k]) for k in sd0)
    noise = torch.randn(2, policy.config.num_drafts, policy.config.chunk_size, ACTION_DIM,
                        generator=torch.Generator().manual_seed(11))
    with torch.no_grad():
        torch.testing.assert_close(loaded.predict_action_chunk(batch, noise=noise),
                                   policy.predict_action_chunk(batch, noise=noise), atol=0, rtol=0)


def test_lerobot_train_parser_accepts_expert_context_and_rejects_a_bad_value(tmp_path, capsys):
    """What `lerobot-train --policy.expert_context=...` parses to (LeRobot's own parser, in-process)."""
    from lerobot.configs.train import TrainPipelineConfig

    (tmp_path / "empty.json").write_text("{}")
    args = ["--policy.type=advla", "--dataset.repo_id=local/x"]
    parsed = TrainPipelineConfig.from_pretrained(str(tmp_path / "empty.json"),
                                                 cli_args=[*args, "--policy.expert_context=layers"])
    assert parsed.policy.expert_context == "layers"
    with pytest.raises(SystemExit):  # draccus checks the Literal itself, argparse-style
        TrainPipelineConfig.from_pretrained(str(tmp_path / "empty.json"), cli_args=[*args, "--policy.expert_context=x"])
    assert "--policy.expert_context: invalid choice: 'x' (choose from 'final', 'layers')" in capsys.readouterr().err
