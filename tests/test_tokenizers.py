"""Action text through every tokenizer the project supports: the built-in tiny one and the real SmolLM2 one."""

from __future__ import annotations

import re

import pytest
import torch
from transformers import AutoTokenizer, PreTrainedTokenizerFast

from lerobot_policy_advla.textual_fast import BinTextCodec, TextualFastCodec
from lerobot_policy_advla.tiny_tokenizer import NUM_SPECIAL, VOCAB_SIZE, build_tiny_tokenizer

PROMPT = "Task: pick up the red cube, State: 128 3 255 0 17;\nAction: "  # method.md section 2 (ours)


def _action_texts() -> list[str]:
    g = torch.Generator().manual_seed(0)
    x = torch.rand(6, 10, 7, generator=g) * 2 - 1
    x[0] = 0.0  # all-zero chunk -> "|"
    x[1] = -x[1].abs()  # a chunk that starts with a minus
    fast = TextualFastCodec(10, 7).encode(x)
    assert fast[0] == "|" and fast[1].startswith("-")
    return fast + BinTextCodec(10, 7).encode(x) + ["0 1 2 3 4 5 6 7 8 9 10 99 -100 12345 |"]


ACTION_TEXTS = _action_texts()


@pytest.fixture(scope="module")
def tiny_tokenizer():
    return build_tiny_tokenizer()


@pytest.fixture(params=["tiny", "smollm2"])
def tokenizer(request):
    return request.getfixturevalue(f"{request.param}_tokenizer")


def _ids(tok, text: str) -> list[int]:
    return tok(text, add_special_tokens=False).input_ids


def test_action_text_round_trips(tokenizer):
    batch = tokenizer(ACTION_TEXTS, add_special_tokens=False).input_ids
    for text, ids in zip(ACTION_TEXTS, batch, strict=True):
        assert ids == _ids(tokenizer, text)
        assert tokenizer.decode(ids) == text


def test_every_digit_is_its_own_token(tokenizer):
    for text in ACTION_TEXTS:
        pieces = [tokenizer.decode([i]) for i in _ids(tokenizer, text)]
        assert "".join(pieces) == text
        assert all(len(re.findall(r"[0-9]", p)) <= 1 for p in pieces), pieces
        assert sum(p.isdigit() for p in pieces) == len(re.findall(r"[0-9]", text))
    # stronger: no token in the whole vocabulary holds two digits
    vocab_pieces = tokenizer.backend_tokenizer.decode_batch([[i] for i in range(len(tokenizer))])
    assert not [p for p in vocab_pieces if len(re.findall(r"[0-9]", p)) >= 2]


def test_prompt_then_action_concatenates(tokenizer):
    prompt_ids = _ids(tokenizer, PROMPT)
    assert tokenizer.decode(prompt_ids) == PROMPT
    for text in ACTION_TEXTS:
        assert tokenizer.decode(prompt_ids + _ids(tokenizer, text)) == PROMPT + text


def test_special_token_ids_are_set(tokenizer):
    ids = {tokenizer.pad_token_id, tokenizer.bos_token_id, tokenizer.eos_token_id}
    assert None not in ids and len(ids) == 3  # pad, bos and eos are distinct tokens


# ----------------------------------------------------------------------------------------- tiny tokenizer


def test_tiny_tokenizer_is_one_token_per_byte(tiny_tokenizer):
    assert len(tiny_tokenizer) == VOCAB_SIZE == 260
    assert (tiny_tokenizer.pad_token_id, tiny_tokenizer.bos_token_id, tiny_tokenizer.eos_token_id) == (0, 1, 2)
    assert _ids(tiny_tokenizer, "12 -3 |") == [53, 54, 36, 49, 55, 36, 128]  # the module docstring's EXAMPLE
    text = "héllo 世界 🤖 a . b ,\n\t  <x>\x00~"
    ids = _ids(tiny_tokenizer, text)
    assert ids == [NUM_SPECIAL + b for b in text.encode("utf-8")]
    assert tiny_tokenizer.decode(ids) == text
    # no merges: tokenizing a concatenation is concatenating the tokenizations
    for action in ACTION_TEXTS:
        assert _ids(tiny_tokenizer, PROMPT + action) == _ids(tiny_tokenizer, PROMPT) + _ids(tiny_tokenizer, action)


def test_tiny_tokenizer_never_adds_special_tokens(tiny_tokenizer):
    assert tiny_tokenizer("12 |").input_ids == _ids(tiny_tokenizer, "12 |")


def test_tiny_tokenizer_is_deterministic(tiny_tokenizer):
    assert build_tiny_tokenizer().backend_tokenizer.to_str() == tiny_tokenizer.backend_tokenizer.to_str()


@pytest.mark.parametrize("loader", [AutoTokenizer, PreTrainedTokenizerFast])
def test_tiny_tokenizer_survives_save_and_reload(tiny_tokenizer, tmp_path, loader):
    tiny_tokenizer.save_pretrained(tmp_path)
    reloaded = loader.from_pretrained(tmp_path)
    assert isinstance(reloaded, PreTrainedTokenizerFast)
    texts = [*ACTION_TEXTS, PROMPT, "héllo 世界 🤖 <eos>"]
    assert reloaded(texts, add_special_tokens=False).input_ids == tiny_tokenizer(texts, add_special_tokens=False).input_ids
    assert reloaded("12 |").input_ids == tiny_tokenizer("12 |").input_ids
    for name in ("pad_token_id", "bos_token_id", "eos_token_id", "unk_token_id"):
        assert getattr(reloaded, name) == getattr(tiny_tokenizer, name)
    assert reloaded.decode(_ids(reloaded, PROMPT)) == PROMPT


# ----------------------------------------------------------------------------------------- SmolLM2 pins


def test_smollm2_merges_a_space_with_the_minus_and_the_end_marker(smollm2_tokenizer):
    # Pinned facts the AR decoder and the verifier rely on: " -" and " |" are single tokens, so the text is
    # tokenized by characters only between them; and token boundaries differ between a prompt+action joint
    # tokenization and the concatenation when the action starts with "-" (the model must tokenize separately).
    tok = smollm2_tokenizer
    pieces = [tok.decode([i]) for i in _ids(tok, "12 -3 0 |")]
    assert pieces == ["1", "2", " -", "3", " ", "0", " |"]
    assert [tok.decode([i]) for i in _ids(tok, "|")] == ["|"]
    assert _ids(tok, "Action: -3 |") != _ids(tok, "Action: ") + _ids(tok, "-3 |")
    # add_special_tokens=True adds nothing: the GGUF says `tokenizer.ggml.add_bos_token = False` and transformers
    # 5.22's conversion honours it (5.5's prepended BOS); the plugin always encodes with add_special_tokens=False
    assert tok("12 |").input_ids == _ids(tok, "12 |")
    assert (tok.pad_token_id, tok.bos_token_id, tok.eos_token_id) == (0, 1, 2)
