"""The built-in offline tokenizer for the "tiny" backbone: one token per UTF-8 byte, built in code.

[Contract] ids 0..3 are the special tokens SPECIAL_TOKENS (pad, bos, eos, unk); byte b is id NUM_SPECIAL + b.
    EXAMPLE =>> "12 -3 |" -> bytes 0x31 0x32 0x20 0x2d 0x33 0x20 0x7c -> ids [53, 54, 36, 49, 55, 36, 128].
    There are no merges, so every character of the action grammar (digit, space, "-", "|") is exactly one token,
    tokenizing a concatenation equals concatenating the tokenizations, and decode(encode(text)) == text for any
    UTF-8 text. A non-ASCII character is several byte tokens.
NOTE =>> encoding never adds special tokens, with or without `add_special_tokens` (there is no post-processor):
    the model adds BOS/EOS itself. The SmolLM2 GGUF tokenizer, by contrast, prepends BOS when
    add_special_tokens=True, so always call `tokenizer(texts, add_special_tokens=False)`.
A literal "<eos>" in the text is matched as the special token (the usual added-token behaviour).
"""

from __future__ import annotations

from tokenizers import AddedToken, Tokenizer, decoders, models, pre_tokenizers
from transformers import PreTrainedTokenizerFast

PAD, BOS, EOS, UNK = "<pad>", "<bos>", "<eos>", "<unk>"
SPECIAL_TOKENS = (PAD, BOS, EOS, UNK)
NUM_SPECIAL = len(SPECIAL_TOKENS)
VOCAB_SIZE = NUM_SPECIAL + 256


def _byte_to_unicode() -> dict[int, str]:
    """GPT-2's printable stand-in character for every byte (the alphabet of tokenizers' ByteLevel)."""
    printable = [*range(ord("!"), ord("~") + 1), *range(ord("¡"), ord("¬") + 1), *range(ord("®"), ord("ÿ") + 1)]
    extra = iter(range(256, 512))
    return {b: chr(b) if b in printable else chr(next(extra)) for b in range(256)}


def build_tiny_tokenizer() -> PreTrainedTokenizerFast:
    """A deterministic byte-level tokenizer, VOCAB_SIZE = 260 tokens; pad/bos/eos/unk ids are 0/1/2/3."""
    byte_chars = _byte_to_unicode()
    assert set(byte_chars.values()) == set(pre_tokenizers.ByteLevel.alphabet()), "GPT-2 byte alphabet drifted"
    vocab = {tok: i for i, tok in enumerate(SPECIAL_TOKENS)}
    vocab.update({byte_chars[b]: NUM_SPECIAL + b for b in range(256)})
    tok = Tokenizer(models.BPE(vocab=vocab, merges=[], unk_token=UNK))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False)
    tok.decoder = decoders.ByteLevel()
    tok.add_special_tokens([AddedToken(t, special=True, normalized=False) for t in SPECIAL_TOKENS])
    fast = PreTrainedTokenizerFast(
        tokenizer_object=tok,
        pad_token=PAD,
        bos_token=BOS,
        eos_token=EOS,
        unk_token=UNK,
        clean_up_tokenization_spaces=False,  # else decode would rewrite "a ." as "a."
    )
    # No BPE word cache. With no merges it saves nothing, and with use_regex=False a whole action text is one
    # "word": every new draft's text would be cached (up to 10,000 entries), so resident memory would grow with
    # every `adv` chunk until the cache is full (benchmarks/memory_growth.py; its results, with and without the
    # cache: benchmarks/results/memory_growth_cpu_tiny*.md). Set on the wrapped tokenizer:
    # PreTrainedTokenizerFast copies `tokenizer_object` through its JSON form, which drops `cache_capacity`.
    fast.backend_tokenizer.model = models.BPE(vocab=vocab, merges=[], unk_token=UNK, cache_capacity=0)
    return fast
