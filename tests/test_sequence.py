"""FALCON sequence builder: layouts of both placements, masks, and padding invariance of before_eos."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from falcon_jax.models.vlm.config import Kosmos2Config
from falcon_jax.models.vlm.kosmos2 import Kosmos2, init_kosmos2_params
from falcon_jax.models.vlm.sequence import build_falcon_sequence, gather_positions

TOKEN, WRIST, STATIC, ACT = 0, 1, 2, 9


def _marked_inputs(lengths, max_len, m_wrist=3, m_static=2, num_action=1):
    """Embeddings whose 3 features say (kind, row, index), so the layout can be read back."""
    n = len(lengths)
    mask = np.arange(max_len)[None, :] < np.asarray(lengths)[:, None]

    def block(kind, count):
        rows, idx = np.meshgrid(np.arange(n), np.arange(count), indexing="ij")
        return np.stack([np.full_like(rows, kind), rows, idx], axis=-1).astype(np.float32)

    return (
        block(TOKEN, max_len),
        mask,
        [block(WRIST, m_wrist), block(STATIC, m_static)],
        block(ACT, num_action),
    )


def _expected_row(row, n_valid, max_len, m_wrist, m_static, num_action, act_before):
    """(kind, index, mask) per position: [BOS][wrist][static][text 1..act_before-1][ACT][rest]."""
    out = [(TOKEN, 0, True)]
    out += [(WRIST, k, True) for k in range(m_wrist)] + [(STATIC, k, True) for k in range(m_static)]
    out += [(TOKEN, j, j < n_valid) for j in range(1, act_before)]
    out += [(ACT, a, True) for a in range(num_action)]
    out += [(TOKEN, j, j < n_valid) for j in range(act_before, max_len)]
    return out


@pytest.mark.parametrize("placement", ["before_eos", "official"])
@pytest.mark.parametrize("num_action", [1, 2])
@pytest.mark.parametrize("max_len", [7, 10])  # padded to the longest prompt, or beyond it
def test_layout_of_a_padded_batch(placement, num_action, max_len):
    lengths, mw, ms = [7, 4, 2], 3, 2
    tokens, mask, images, actions = _marked_inputs(lengths, max_len, mw, ms, num_action)
    build = jax.jit(functools.partial(build_falcon_sequence, placement=placement))
    embeds, attn, positions = build(tokens, mask, images, actions)
    total = max_len + mw + ms + num_action
    assert embeds.shape == (3, total, 3) and attn.shape == (3, total) and attn.dtype == jnp.bool_
    assert positions.shape == (3, num_action) and positions.dtype == jnp.int32
    for row, n_valid in enumerate(lengths):
        act_before = n_valid - 1 if placement == "before_eos" else max(lengths) - 1
        expected = _expected_row(row, n_valid, max_len, mw, ms, num_action, act_before)
        got = np.asarray(embeds[row])
        assert [(int(k), int(i)) for k, _, i in got] == [(k, i) for k, i, _ in expected]
        assert (got[:, 1] == row).all()
        assert np.asarray(attn[row]).tolist() == [m for _, _, m in expected]
        assert np.asarray(positions[row]).tolist() == [
            1 + mw + ms + act_before - 1 + a for a in range(num_action)
        ]
        assert (got[np.asarray(positions[row]), 0] == ACT).all()


def test_official_act_index_and_position_id_follow_the_batch_longest_prompt():
    # Prompts of 6, 4 and 2 tokens (BOS … EOS) padded to L = 10; wrist 3 + static 2 image tokens.
    # Official (padding="longest"): merged sequence [BOS][5 images][text 1..5] of length 11, ACT
    # inserted at 11 - 1 = 10 in every row; position ids count every slot from padding_idx + 1 = 2,
    # so ACT's is 12. before_eos: right before each row's own EOS, 5 + 6 - 1, 5 + 4 - 1, 5 + 2 - 1.
    tokens, mask, images, actions = _marked_inputs([6, 4, 2], 10)
    _, attn, official = build_falcon_sequence(tokens, mask, images, actions, "official")
    assert np.asarray(official)[:, 0].tolist() == [10, 10, 10]
    pad_token_id = Kosmos2Config.tiny().text.pad_token_id
    assert pad_token_id == 1  # Kosmos-2's padding_idx
    assert (np.asarray(official)[:, 0] + pad_token_id + 1).tolist() == [12, 12, 12]
    # Row 1 (4 tokens): BOS, 5 images, text 1..3 valid (3 = EOS), text 4 a masked pad, ACT, then
    # text 5 (the slot of the longest row's EOS) and the pads 6..9, all masked.
    assert np.asarray(attn[1]).tolist() == [True] * 9 + [False] + [True] + [False] * 5
    _, _, before = build_falcon_sequence(tokens, mask, images, actions, "before_eos")
    assert np.asarray(before)[:, 0].tolist() == [10, 8, 6]


def test_unpadded_rows_agree_between_placements():
    tokens, mask, images, actions = _marked_inputs([5, 5], 5)
    build = jax.jit(build_falcon_sequence, static_argnums=4)
    a = build(tokens, mask, images, actions, "before_eos")
    b = build(tokens, mask, images, actions, "official")
    for x, y in zip(a, b):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_without_images_and_errors():
    tokens, mask, _, actions = _marked_inputs([3, 2], 3)
    embeds, attn, pos = build_falcon_sequence(tokens, mask, [], actions)
    assert np.asarray(embeds[:, :, 0]).tolist() == [
        [TOKEN, TOKEN, ACT, TOKEN],
        [TOKEN, ACT, TOKEN, TOKEN],
    ]
    assert np.asarray(pos).ravel().tolist() == [2, 1]
    left_padded = mask[:, ::-1]
    with pytest.raises(
        ValueError, match=r"text_mask: every row must be right-padded .* rows \[1\]"
    ):
        build_falcon_sequence(tokens, left_padded, [], actions)
    with pytest.raises(ValueError, match="placement must be one of"):
        build_falcon_sequence(tokens, mask, [], actions, "after_eos")
    with pytest.raises(ValueError, match=r"image_embeds\[0\]: expected \(2, M, 3\)"):
        build_falcon_sequence(tokens, mask, [np.zeros((2, 4, 5), np.float32)], actions)
    with pytest.raises(ValueError, match=r"action_embeds: expected \(2, A >= 1, 3\)"):
        build_falcon_sequence(tokens, mask, [], np.zeros((2, 0, 3), np.float32))


@pytest.fixture(scope="module")
def tiny_vlm():
    config = Kosmos2Config.tiny()
    params = init_kosmos2_params(config, jax.random.key(0))
    model = Kosmos2(config)
    encode_images = jax.jit(
        lambda pixels: model.apply(params, pixels, method=Kosmos2.encode_images)
    )

    @functools.partial(jax.jit, static_argnames="placement")
    def action_feature(ids, mask, images, action, placement):
        tokens = model.apply(params, ids, method=Kosmos2.embed_tokens)
        acts = jnp.broadcast_to(action, (ids.shape[0], 1, action.shape[-1]))
        seq, attn, pos = build_falcon_sequence(tokens, mask, images, acts, placement)
        return gather_positions(model.apply(params, seq, attn, method=Kosmos2.decode), pos)[:, 0]

    return config, encode_images, action_feature


def test_before_eos_padded_batch_equals_unpadded_samples(tiny_vlm, highest_precision):
    config, encode_images, action_feature = tiny_vlm
    rng = np.random.default_rng(0)
    lengths, max_len = [9, 4], 9
    ids = np.full((2, max_len), config.text.pad_token_id, np.int32)
    for row, n in enumerate(lengths):
        ids[row, :n] = rng.integers(5, config.text.vocab_size, n)
        ids[row, 0], ids[row, n - 1] = config.text.bos_token_id, config.text.eos_token_id
    mask = np.arange(max_len)[None] < np.asarray(lengths)[:, None]
    size = config.image_size
    pixels = rng.standard_normal((4, size, size, 3)).astype(np.float32)
    tokens = np.asarray(encode_images(pixels))
    images = [tokens[:2], tokens[2:]]  # [wrist, static]
    action = rng.standard_normal((config.embed_dim,)).astype(np.float32)

    batched = np.asarray(action_feature(ids, mask, images, action, "before_eos"))
    official = np.asarray(action_feature(ids, mask, images, action, "official"))
    for row, n in enumerate(lengths):
        single = np.asarray(
            action_feature(
                ids[row : row + 1, :n],
                mask[row : row + 1, :n],
                [b[row : row + 1] for b in images],
                action,
                "before_eos",
            )
        )[0]
        np.testing.assert_allclose(batched[row], single, rtol=1e-5, atol=1e-5)
        if n < max_len:
            # B9: the official placement of a padded row differs from what inference sees.
            assert np.abs(official[row] - single).max() > 1e-3
        else:
            np.testing.assert_allclose(official[row], single, rtol=1e-5, atol=1e-5)


def test_official_placement_matches_the_official_construction_beyond_the_longest_prompt(
    highest_precision,
):
    """Text padded to a fixed L longer than the batch's longest prompt (as the data pipeline does)
    gives the action feature of the official code, whose tokenizer pads to the longest prompt."""
    from test_kosmos2 import official_falcon_forward, random_hf_model, relative_error

    from falcon_jax.convert.kosmos2 import load_kosmos2

    config = Kosmos2Config.tiny()
    hf = random_hf_model(config, 3)
    ours = load_kosmos2(dict(hf.state_dict()), hf.config.to_dict())
    model, params = Kosmos2(config), {"params": ours.params}
    rng = np.random.default_rng(7)
    lengths, longest, fixed = [6, 4, 2], 6, 11
    ids = np.full((3, fixed), config.text.pad_token_id, np.int64)
    for row, n in enumerate(lengths):
        ids[row, :n] = rng.integers(5, config.text.vocab_size, n)
        ids[row, 0], ids[row, n - 1] = config.text.bos_token_id, config.text.eos_token_id
    mask = np.arange(fixed)[None] < np.asarray(lengths)[:, None]
    shape = (3, 3, config.image_size, config.image_size)
    static, wrist = (rng.standard_normal(shape).astype(np.float32) for _ in range(2))
    action_token = rng.standard_normal((config.embed_dim,)).astype(np.float32)
    *_, ref_action, _ = official_falcon_forward(
        hf, ids[:, :longest], mask[:, :longest], static, wrist, action_token, 1
    )

    @jax.jit
    def action_feature(ids, mask, static, wrist):
        encode = lambda px: model.apply(  # noqa: E731
            params, px.transpose(0, 2, 3, 1), method=Kosmos2.encode_images
        )
        tokens = model.apply(params, ids, method=Kosmos2.embed_tokens)
        acts = jnp.broadcast_to(action_token, (ids.shape[0], 1, config.embed_dim))
        seq, attn, pos = build_falcon_sequence(
            tokens, mask, [encode(wrist), encode(static)], acts, "official"
        )
        return gather_positions(model.apply(params, seq, attn, method=Kosmos2.decode), pos), pos

    got, pos = action_feature(ids.astype(np.int32), mask, static, wrist)
    m = 2 * config.latent_query_num
    assert np.asarray(pos)[:, 0].tolist() == [m + longest - 1] * 3
    assert relative_error(got, ref_action) <= 1e-5
