"""The action codecs: exact integer round trips, the quantization error bound, the grammar, the bins ablation."""

from __future__ import annotations

import dataclasses
import itertools
import math
import re

import numpy as np
import pytest
import scipy.fft
import torch

from lerobot_policy_advla import textual_fast as tf
from lerobot_policy_advla.textual_fast import BinTextCodec, TextualFastCodec, make_codec


def _uniform(*shape, seed=0, low=-1.0, high=1.0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(*shape, generator=g, dtype=torch.float64) * (high - low) + low


def _ints(*shape, seed=0, high=200):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(-high, high + 1, shape, generator=g, dtype=torch.int64)


# ----------------------------------------------------------------------------------------- DCT and layout


@pytest.mark.parametrize("n", [1, 2, 7, 50])
def test_dct_matrix_is_orthonormal_and_matches_scipy(n):
    c = tf.dct_matrix(n)
    assert c.dtype == torch.float64 and c.shape == (n, n)
    torch.testing.assert_close(c @ c.T, torch.eye(n, dtype=torch.float64), atol=1e-12, rtol=0)
    # scipy's DCT of the identity's columns is the matrix itself
    ref = scipy.fft.dct(np.eye(n), type=2, norm="ortho", axis=0)
    np.testing.assert_allclose(c.numpy(), ref, atol=1e-12, rtol=0)
    assert tf.dct_matrix(n, dtype=torch.float32, device="cpu").dtype == torch.float32


def test_quantize_matches_scipy_reference_frequency_major():
    x = _uniform(4, 10, 3, seed=1)
    scale = 10.0
    # scipy DCT over time (axis 1) -> (B, K, A); row-major flatten of (K, A) is exactly index k*A + d
    ref = np.rint(scipy.fft.dct(x.numpy(), type=2, norm="ortho", axis=1) * scale).reshape(4, 30)
    assert torch.equal(tf.quantize(x, scale), torch.from_numpy(ref).to(torch.int64))
    assert torch.equal(tf.quantize(x.float(), scale), tf.quantize(x, scale))


def test_frequency_major_order_hand_example():
    # H=2, A=2: C = [[r, r], [r, -r]] with r = 1/sqrt(2). Pick the coefficients c[k, d] = [[7, -2], [3, 5]]:
    # x[t, d] = sum_k C[k, t] * c[k, d] / scale, written out by hand.
    r, scale = 1 / math.sqrt(2), 10.0
    x = torch.tensor([[[r * (7 + 3), r * (-2 + 5)], [r * (7 - 3), r * (-2 - 5)]]], dtype=torch.float64) / scale
    assert torch.equal(tf.quantize(x, scale), torch.tensor([[7, -2, 3, 5]]))  # k0d0 k0d1 k1d0 k1d1
    assert tf.encode(x, scale) == ["7 -2 3 5 |"]  # dim-major would have been "7 3 -2 5 |"
    torch.testing.assert_close(tf.decode(["7 -2 3 5 |"], 2, 2, scale).actions, x.float())


# ----------------------------------------------------------------------------------------- render / parse


def test_render_drops_trailing_zeros_only():
    c = torch.tensor([[12, -3, 0, 5, 1, 0, 0], [0, 0, 4, 0, 0, 0, 0], [0] * 7])
    assert tf.render(c) == ["12 -3 0 5 1 |", "0 0 4 |", "|"]
    assert tf.encode(torch.zeros(1, 5, 3), 10.0) == ["|"]
    assert tf.encode(torch.full((1, 5, 3), 0.004), 10.0) == ["|"]  # DC coefficient 0.004*sqrt(5)*10 rounds to 0


def test_parse_render_exact_round_trip():
    c = _ints(50, 21, seed=2, high=1000)
    c[::3, 10:] = 0  # trailing zero runs
    c[1] = 0
    c[2, 0], c[2, 1] = tf.MAX_ABS_INT, -tf.MAX_ABS_INT
    coeffs, valid = tf.parse(tf.render(c), horizon=7, action_dim=3)
    assert valid.all()
    assert torch.equal(coeffs, c)


@pytest.mark.parametrize("scale", [10.0, 3.7, 100.0])
def test_quantize_dequantize_exact_round_trip(scale):
    c = _ints(32, 16 * 7, seed=3, high=200)
    assert torch.equal(tf.quantize(tf.dequantize(c, 16, 7, scale), scale), c)


def test_padding_invariance():
    c = _ints(8, 12, seed=4)
    padded = torch.cat([c, torch.zeros(8, 9, dtype=torch.int64)], dim=1)
    assert tf.render(padded) == tf.render(c)
    # explicit trailing zeros in the text are accepted and mean the same chunk
    assert torch.equal(tf.parse(["5 0 0 |"], 3, 2)[0], tf.parse(["5 |"], 3, 2)[0])
    # a chunk with no energy in its high frequencies renders only the low ones
    x = tf.dequantize(torch.cat([c[:, :6], torch.zeros(8, 6, dtype=torch.int64)], dim=1), 4, 3, 10.0)
    assert tf.encode(x, 10.0) == tf.render(c[:, :6])


def test_batch_invariance():
    x = _uniform(9, 10, 7, seed=5)
    texts = tf.encode(x, 10.0)
    assert texts == [tf.encode(x[i : i + 1], 10.0)[0] for i in range(9)]
    batch = tf.decode(texts, 10, 7, 10.0).actions
    rows = torch.cat([tf.decode([t], 10, 7, 10.0).actions for t in texts])
    assert torch.equal(batch, rows)


def test_empty_batch():
    assert tf.encode(torch.zeros(0, 4, 2), 10.0) == []
    out = tf.decode([], 4, 2, 10.0)
    assert out.actions.shape == (0, 4, 2) and out.valid.shape == (0,)


# ----------------------------------------------------------------------------------------- continuous error bound


@pytest.mark.parametrize(("horizon", "scale"), [(20, 10.0), (50, 10.0), (8, 2.5)])
def test_continuous_round_trip_within_quantization_bound(horizon, scale):
    # Bound: each coefficient's rounding error is <= 0.5/scale after dividing by scale. The inverse DCT is
    # orthonormal, so per action dim the L2 error over time equals the L2 norm of the H coefficient errors:
    #   ||x_hat[:, d] - x[:, d]||_2 <= sqrt(H) * 0.5 / scale,  and max_t |error| <= that L2 norm.
    bound = math.sqrt(horizon) * 0.5 / scale
    f32 = 1e-5  # decoded actions are float32
    x = _uniform(64, horizon, 7, seed=6)
    err = tf.decode(tf.encode(x, scale), horizon, 7, scale).actions.double() - x  # (B, H, A)
    assert err.norm(dim=1).max() <= bound + f32
    assert err.abs().max() <= bound + f32
    # Tightness 1: rounding errors are ~uniform, so the mean squared error per element is 1/(12 scale^2).
    assert err.pow(2).mean().item() == pytest.approx(1 / (12 * scale**2), rel=0.1)
    # Tightness 2: coefficients 0.499 away from an integer make the L2 bound nearly an equality.
    c = _ints(16, horizon * 7, seed=7, high=5).double()
    signs = torch.where(_uniform(16, horizon * 7, seed=8) > 0, 1.0, -1.0).double()
    x_adv = tf.dct_matrix(horizon).T @ ((c + 0.499 * signs) / scale).reshape(16, horizon, 7)
    err_adv = tf.decode(tf.encode(x_adv, scale), horizon, 7, scale).actions.double() - x_adv
    assert err_adv.norm(dim=1).min() >= 0.99 * bound


# ----------------------------------------------------------------------------------------- malformed text

VALID_TEXTS = {  # horizon=2, action_dim=2: at most 4 numbers
    "1 2 3 4 |": [1, 2, 3, 4],
    "|": [0, 0, 0, 0],
    " |": [0, 0, 0, 0],
    "  12 -3 |\n": [12, -3, 0, 0],  # surrounding whitespace is allowed
    "5 0 0 |": [5, 0, 0, 0],
    "0 0 0 -7 |": [0, 0, 0, -7],
}
MALFORMED_TEXTS = [
    "",  # empty
    "   ",  # whitespace only
    "12 -3",  # truncated: no end marker
    "12 -3 ",  # truncated
    "12 -",  # truncated inside a number
    "12 -3|",  # marker without its separator
    "12 -3 |x",  # text after the marker
    "12 -3 | 4 |",  # text after the marker
    "12 -3 ||",  # double marker
    "1 2 3 4 5 |",  # too many numbers
    "12  -3 |",  # double space
    "12\t-3 |",  # tab as a separator
    "12 a |",  # non-numeric
    "12.5 |",  # not an integer
    "+3 |",  # explicit plus
    "-0 |",  # non-canonical zero
    "007 |",  # leading zeros
    "- 3 |",  # dangling minus
    "１２ |",  # full-width digits
    "99999999999999999999 |",  # beyond int64
    "Action: 1 |",  # the prompt is not part of the action text
]


def test_valid_texts_parse():
    coeffs, valid = tf.parse(list(VALID_TEXTS), 2, 2)
    assert valid.all()
    assert coeffs.tolist() == list(VALID_TEXTS.values())


def test_malformed_texts_are_invalid_and_nan():
    texts = ["1 2 |", *MALFORMED_TEXTS, "3 |"]  # valid rows around them stay valid
    out = tf.decode(texts, 2, 2, 10.0)
    assert out.valid.tolist() == [True] + [False] * len(MALFORMED_TEXTS) + [True]
    assert torch.isnan(out.actions[1:-1]).all()
    assert torch.isfinite(out.actions[[0, -1]]).all()
    assert tf.parse(MALFORMED_TEXTS, 2, 2)[0].eq(0).all()


# ----------------------------------------------------------------------------------------- prefixes


def test_is_valid_prefix_agrees_with_parse_on_every_prefix():
    cases = [(t, 10, 7) for t in tf.encode(_uniform(6, 10, 7, seed=9), 10.0)] + [(t, 2, 2) for t in VALID_TEXTS]
    for text, horizon, action_dim in cases:
        for i in range(len(text) + 1):
            prefix = text[:i]
            assert tf.is_valid_prefix(prefix, horizon, action_dim), prefix
            complete = tf.is_complete(prefix, horizon, action_dim)
            assert complete == tf.parse([prefix], horizon, action_dim)[1].item(), prefix
        assert tf.is_complete(text, horizon, action_dim)


@pytest.mark.parametrize("text", MALFORMED_TEXTS[5:] + ["a", "12a", "12  ", "+", "1|", "00", "-0"])
def test_bad_prefixes_are_rejected_and_stay_rejected(text):
    dead = next(i for i in range(len(text) + 1) if not tf.is_valid_prefix(text[:i], 2, 2))
    assert all(not tf.is_valid_prefix(text[:j], 2, 2) for j in range(dead, len(text) + 1))
    assert all(not tf.is_valid_prefix(text[:dead] + tail, 2, 2) for tail in [" |", "1 |", "|", " "])
    assert not tf.parse([text], 2, 2)[1].item()


def _brute_force_check(is_valid_prefix, is_complete, pattern, alphabet, max_len, prefix_len):
    """Reference: a prefix is valid iff it starts some string (length <= max_len) the regex fully matches."""
    regex = re.compile(pattern)
    prefixes = set()
    for n in range(max_len + 1):
        for chars in itertools.product(alphabet, repeat=n):
            s = "".join(chars)
            full = regex.fullmatch(s) is not None
            assert is_complete(s) == full, s
            if full:
                prefixes.update(s[:i] for i in range(len(s) + 1))
    for n in range(prefix_len + 1):
        for chars in itertools.product(alphabet, repeat=n):
            s = "".join(chars)
            assert is_valid_prefix(s) == (s in prefixes), s


def test_grammar_matches_regex_reference_exhaustively():
    # One number at most (H = A = 1). Any open prefix completes within 3 more characters ("-" -> "-1 |"),
    # so prefixes up to length 3 are fully decided by complete strings up to length 6.
    codec = TextualFastCodec(1, 1, max_action=1e6)  # bound 1e7: above every number of <= 6 characters (the
    ws = r"[ \t\n\r]*"                              # magnitude bound has its own test below)
    pattern = ws + r"(?:(?:0|-?[1-9][0-9]*) )?\|" + ws
    _brute_force_check(codec.is_valid_prefix, codec.is_complete, pattern, "01- |\n", max_len=6, prefix_len=3)


def test_bins_grammar_matches_regex_reference_exhaustively():
    # Exactly one number in 0..num_bins-1 = 0..1; "2" and "-" are never allowed. A prefix of length <= 3
    # completes within 3 more characters ("" -> "0 |", "\n\n\n" -> "\n\n\n0 |").
    codec = BinTextCodec(1, 1, num_bins=2)
    ws = r"[ \t\n\r]*"
    pattern = ws + r"[01] \|" + ws
    _brute_force_check(codec.is_valid_prefix, codec.is_complete, pattern, "012 |\n-", max_len=6, prefix_len=3)


# ----------------------------------------------------------------------------------------- bins codec


def test_bins_hand_example_time_major_and_clipping():
    # num_bins=4: edges -1, -0.5, 0, 0.5, 1; values x[t, d]; time-major order t0d0 t0d1 t1d0 t1d1
    x = torch.tensor([[[0.0, 1.0], [-1.0, -0.3]], [[7.0, -7.0], [0.49, 0.51]]])
    assert tf.bins_encode(x, 4) == ["2 3 0 1 |", "3 0 2 3 |"]
    out = tf.bins_decode(["2 3 0 1 |", "3 0 2 3 |"], 2, 2, 4)
    assert out.valid.all()
    assert out.actions.tolist() == [[[0.25, 0.75], [-0.75, -0.25]], [[0.75, -0.75], [0.25, 0.75]]]
    assert tf.bins_encode(torch.zeros(1, 2, 2) - 1, 4) == ["0 0 0 0 |"]  # zeros are never dropped


@pytest.mark.parametrize("num_bins", [256, 7])
def test_bins_round_trip_within_half_a_bin(num_bins):
    codec = make_codec("bins", 10, 7, num_bins=num_bins)
    x = _uniform(32, 10, 7, seed=10)
    x[0, 0, :] = torch.tensor([-1.0, 1.0, 0.0, -0.999999, 0.999999, 2 / num_bins - 1, 0.5])  # edges
    out = codec.decode(codec.encode(x))
    half_bin = 1.0 / num_bins
    assert out.valid.all()
    assert (out.actions.double() - x).abs().max() <= half_bin + 1e-6
    # clipping: far outside [-1, 1] decodes to the outermost bin centres
    far = codec.decode(codec.encode(torch.full((1, 10, 7), 5.0)) + codec.encode(torch.full((1, 10, 7), -5.0)))
    torch.testing.assert_close(far.actions[0], torch.full((10, 7), 1 - half_bin))
    torch.testing.assert_close(far.actions[1], torch.full((10, 7), -1 + half_bin))


def test_bins_grammar_fixed_count_and_range():
    codec = BinTextCodec(2, 2, num_bins=256)
    good = ["0 1 255 3 |", " 0 0 0 0 |\n"]
    bad = ["0 1 255 |", "0 1 2 3 4 |", "0 1 256 3 |", "0 1 -2 3 |", "0 01 2 3 |", "|", "0 1 2 3", "0 1 2 3 |x"]
    assert codec.decode(good + bad).valid.tolist() == [True] * 2 + [False] * len(bad)
    assert torch.isnan(codec.decode(bad).actions).all()
    assert codec.is_valid_prefix("0 1 25") and not codec.is_valid_prefix("0 1 256")
    assert not codec.is_valid_prefix("0 1 |") and codec.is_valid_prefix("0 1 2 3 ")
    assert not codec.is_valid_prefix("0 1 2 3 4") and codec.is_complete("0 1 2 3 |")


def test_the_codec_refuses_a_runaway_chunk():
    """A grammar-valid text with a 19-digit coefficient decoded to actions of ~1e17, marked valid, which AR
    decoding would have executed. The TextualFastCodec's grammar now stops at the coefficients a chunk within
    `max_action` can produce, and its decode marks a chunk outside +-max_action invalid (NaN), coefficients in
    range or not; the module functions stay unbounded."""
    codec = TextualFastCodec(10, 4, 10.0)
    bound = codec.max_abs
    assert bound == tf.max_coefficient(10, 10.0, tf.MAX_ACTION) == math.ceil(10.0 * math.sqrt(10) * tf.MAX_ACTION)
    runaway = "6255555555555555555 |"
    assert tf.decode([runaway], 10, 4, 10.0).valid.all()  # the unbounded module functions still accept it
    # each coefficient in range, the chunk not: 32 coefficients at +-bound/2 sum to |a| ~ 50 (the golden ar case)
    wide = " ".join(str(bound // 2 * (-1) ** (k // 4)) for k in range(32)) + " |"
    assert tf.decode([wide], 10, 4, 10.0).actions.abs().max() > 2 * tf.MAX_ACTION
    out = codec.decode([runaway, f"{bound // 2} -{bound // 2} |", f"{bound + 1} |", wide])
    assert out.valid.tolist() == [False, True, False, False] and out.actions[[0, 2, 3]].isnan().all()
    assert out.actions[1].abs().max() <= tf.MAX_ACTION
    assert not codec.is_valid_prefix(str(bound + 1)) and codec.is_valid_prefix(str(bound))
    assert not codec.is_complete(f"-{bound + 1} |") and codec.is_complete(f"-{bound} |")
    # the coefficient bound is tight and holds: a constant chunk at +-max_action reaches it, random ones stay inside
    edge = torch.full((1, 10, 4), tf.MAX_ACTION)
    edge[..., 1] *= -1
    assert tf.quantize(edge, 10.0).abs().max() == round(10.0 * math.sqrt(10) * tf.MAX_ACTION) <= bound
    assert codec.decode(codec.encode(edge)).valid.all()
    x = (torch.rand(256, 10, 4, generator=torch.Generator().manual_seed(3)) * 2 - 1) * tf.MAX_ACTION
    assert int(tf.quantize(x, 10.0).abs().max()) <= bound
    assert codec.decode(codec.encode(0.95 * x)).valid.all()  # inside the range (rounding margin): valid
    assert not codec.decode(codec.encode(1.5 * x)).valid.any()  # each draws some |a| > max_action


# ----------------------------------------------------------------------------------------- interface and errors


def test_make_codec_and_frozen_settings():
    fast = make_codec("textual_fast", 10, 7, scale=5.0)
    assert fast == TextualFastCodec(10, 7, 5.0)
    assert make_codec("bins", 10, 7, num_bins=64) == BinTextCodec(10, 7, 64)
    with pytest.raises(dataclasses.FrozenInstanceError):
        fast.scale = 1.0
    x = _uniform(3, 10, 7, seed=11)
    assert fast.encode(x) == tf.encode(x, 5.0)
    assert torch.equal(fast.decode(fast.encode(x)).actions, tf.decode(tf.encode(x, 5.0), 10, 7, 5.0).actions)
    assert fast.is_valid_prefix("3 -") and not fast.is_complete("3 -") and fast.is_complete("3 |")


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: tf.encode(torch.zeros(10, 7), 10.0), r"\(B, H, A\).*\(10, 7\).*actions\[None\]"),
        (lambda: tf.encode(torch.zeros(1, 10, 7, dtype=torch.int64), 10.0), "float tensor"),
        (lambda: tf.encode(torch.full((1, 2, 2), float("nan")), 10.0), "NaN or inf"),
        (lambda: tf.encode(torch.zeros(1, 0, 2), 10.0), "H >= 1"),
        (lambda: tf.encode(torch.full((1, 2, 2), 1e300, dtype=torch.float64), 10.0), "normalized"),
        (lambda: tf.encode(torch.zeros(1, 2, 2), 0.0), "`scale`.*> 0. Got 0.0"),
        (lambda: tf.decode(["|"], 0, 7, 10.0), "`horizon`.*Got 0"),
        (lambda: tf.dequantize(torch.zeros(1, 5, dtype=torch.int64), 2, 2, 10.0), r"H\*A=4.*\(1, 5\)"),
        (lambda: tf.dequantize(torch.zeros(1, 4), 2, 2, 10.0), "integer tensor"),
        (lambda: tf.render(torch.zeros(1, 4)), "integer tensor"),
        (lambda: tf.bins_encode(torch.zeros(1, 2, 2), 1), "`num_bins`.*Got 1"),
        (lambda: make_codec("fast", 2, 2), r"\['textual_fast', 'bins'\]. Got 'fast'"),
        (lambda: TextualFastCodec(2, 2).encode(torch.zeros(1, 3, 2)), r"\(B, 2, 2\).*\(1, 3, 2\)"),
    ],
)
def test_bad_arguments_raise_value_error(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_texts_must_be_a_list_of_str():
    with pytest.raises(TypeError, match=r"\[text\]"):
        tf.decode("1 2 |", 2, 2, 10.0)
    with pytest.raises(TypeError, match="token ids"):
        tf.parse([[1, 2]], 2, 2)
