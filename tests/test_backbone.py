"""The SmolVLM-family adapter through the same code path as a Hub id: a local folder with config, weights and
the real SmolLM2 tokenizer (what SmolVLM2 builds on), loaded by AutoConfig / AutoModelForImageTextToText /
AutoTokenizer. The folder stands in for `HuggingFaceTB/SmolVLM2-500M-Video-Instruct` (no Hub here)."""

from __future__ import annotations

import pytest
import torch
from helpers import raw_batch, tiny_config

from lerobot_policy_advla import make_advla_pre_post_processors
from lerobot_policy_advla.backbone import SmolVLMBackbone, VLMBackbone, build_backbone, tiny_vlm_config
from lerobot_policy_advla.modeling_advla import ADVLAPolicy


@pytest.fixture(scope="module")
def smolvlm_dir(tmp_path_factory, smollm2_tokenizer):
    from transformers import SmolVLMForConditionalGeneration

    folder = tmp_path_factory.mktemp("smolvlm_local")
    tok = smollm2_tokenizer
    cfg = tiny_config(tiny_hidden_size=64, tiny_num_layers=2)
    vlm_cfg = tiny_vlm_config(cfg, len(tok), {"pad_token_id": tok.pad_token_id, "bos_token_id": tok.bos_token_id,
                                              "eos_token_id": tok.eos_token_id})
    torch.manual_seed(123)
    SmolVLMForConditionalGeneration(vlm_cfg).save_pretrained(folder)
    tok.save_pretrained(folder)
    return folder


def test_local_smolvlm_folder_loads_pretrained_weights_and_trains(smolvlm_dir):
    from transformers import AutoModelForImageTextToText

    reference = AutoModelForImageTextToText.from_pretrained(smolvlm_dir)
    cfg = tiny_config(vlm_model_name=str(smolvlm_dir), load_vlm_weights=True, image_size=32)
    policy = ADVLAPolicy(cfg)
    assert isinstance(policy.model.backbone, SmolVLMBackbone) and isinstance(policy.model.backbone, VLMBackbone)
    ours = policy.model.backbone.vlm.state_dict()
    assert all(torch.equal(ours[k], v) for k, v in reference.state_dict().items())  # pretrained, not random
    pre, _ = make_advla_pre_post_processors(cfg, dataset_stats=None)
    batch = pre(raw_batch(2, cfg.chunk_size))
    ids, mask = batch["observation.language.tokens"][0], batch["observation.language.attention_mask"][0]
    assert policy.tokenizer.decode(ids[mask]) == batch["advla_prompt"][0]  # left padded, exact round trip
    loss, logs = policy.forward(batch)
    assert torch.isfinite(loss) and logs["action_text_len"] > 0
    assert policy.predict_action_chunk(batch).shape == (2, cfg.chunk_size, 4)


def test_random_init_from_config_differs_from_pretrained(smolvlm_dir):
    from transformers import AutoModelForImageTextToText

    cfg = tiny_config(vlm_model_name=str(smolvlm_dir), load_vlm_weights=False)
    backbone = build_backbone(cfg.vlm_model_name, load_weights=False)
    reference = AutoModelForImageTextToText.from_pretrained(smolvlm_dir).state_dict()
    mine = backbone.vlm.state_dict()
    assert mine.keys() == reference.keys()
    assert not torch.equal(mine["lm_head.weight"], reference["lm_head.weight"])


def test_checkpoint_reload_does_not_reload_base_weights(smolvlm_dir, tmp_path):
    cfg = tiny_config(vlm_model_name=str(smolvlm_dir), load_vlm_weights=True)
    policy = ADVLAPolicy(cfg)
    with torch.no_grad():
        policy.model.backbone.vlm.lm_head.weight.add_(1.0)  # "fine-tuned": differs from the base folder
    policy.save_pretrained(tmp_path / "ckpt")
    loaded = ADVLAPolicy.from_pretrained(tmp_path / "ckpt")
    assert torch.equal(loaded.model.backbone.vlm.lm_head.weight, policy.model.backbone.vlm.lm_head.weight)


def test_unsupported_family_names_the_supported_ones(tmp_path):
    from transformers import LlamaConfig

    LlamaConfig(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64).save_pretrained(tmp_path)
    with pytest.raises(NotImplementedError, match="smolvlm"):
        build_backbone(str(tmp_path))
