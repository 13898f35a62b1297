"""Tokenizers: Kosmos-2 parity with HF (XLM-R + Kosmos2Processor tokens), the word tokenizer, prompts."""

import json
import random
import shutil

import numpy as np
import pytest

from falcon_jax.models.vlm.config import Kosmos2Config
from falcon_jax.models.vlm.tokenizer import (
    FALCON_PROMPT_PREFIX,
    Kosmos2Tokenizer,
    WordTokenizer,
    falcon_prompt,
    kosmos2_added_tokens,
    tokenize_instructions,
    tokenizer_from_dict,
)

WORDS = (
    "pick up the red blue green yellow block cube plate drawer open close top middle bottom push slide "
    "left right move near coke can put spoon towel carrot eggplant basket sink stack lift rotate turn on "
    "off light switch button lever gripper robot arm table place it into onto from behind front of a an "
    "image grasp release handle door knob pink purple orange bowl cup mug fork knife"
).split()
INSTRUCTIONS = [
    "pick up the red block",
    "Put the spoon on the towel.",
    "open the top drawer",
    "close the middle drawer",
    "move the coke can near the orange",
    "stack the green cube on the yellow cube",
    "turn on the light",
]


def _sentences(rng: random.Random, n: int) -> list:
    out = []
    for i in range(n):
        s = " ".join(rng.choice(WORDS) for _ in range(rng.randint(3, 12)))
        if i % 5 == 0:
            s = s.capitalize() + "."
        if i % 7 == 0:
            s += f", then {rng.choice(WORDS)} {rng.randint(0, 99)}!"
        out.append(s)
    return out


@pytest.fixture(scope="module")
def sp_model(tmp_path_factory):
    """A small unigram sentencepiece model trained here (XLM-R layout: unk 0, <s> 1, </s> 2)."""
    import sentencepiece as spm

    d = tmp_path_factory.mktemp("sp")
    (d / "corpus.txt").write_text("\n".join(_sentences(random.Random(0), 400)))
    spm.SentencePieceTrainer.train(
        input=str(d / "corpus.txt"),
        model_prefix=str(d / "sp"),
        vocab_size=150,
        model_type="unigram",
        character_coverage=1.0,
        minloglevel=2,
    )
    return d / "sp.model"


@pytest.fixture(scope="module")
def hf_tokenizer(sp_model, tmp_path_factory):
    """HF's XLMRobertaTokenizer from the same file, with the tokens Kosmos2Processor adds."""
    import transformers

    d = tmp_path_factory.mktemp("hf_tok")
    shutil.copy(sp_model, d / "sentencepiece.bpe.model")
    tok = transformers.XLMRobertaTokenizer.from_pretrained(str(d))
    image_processor = transformers.CLIPImageProcessor()
    return transformers.Kosmos2Processor(image_processor, tok).tokenizer


def _parity_strings() -> list:
    rng = random.Random(1)
    tags = list(kosmos2_added_tokens(1024)[:11]) + [
        "<patch_index_0000>",
        "<patch_index_0044>",
        "<patch_index_1023>",
    ]
    fixed = [
        falcon_prompt("pick up the red block"),
        "<grounding> An image of a robot open the drawer",
        "<grounding>An image of<phrase> a snowman</phrase><object><patch_index_0044><patch_index_0863></object>",
        "hello  world",
        "  leading and trailing  ",
        "tab\tnew\nline",
        "Pick up<grounding> x",
        "a<grounding>b",
        "<s>inside</s>",
        "<mask> <pad><unk>",
        "unknown zzqx chars ÉÀ ﬁ 日本",
        "``quotes''",
        "x</delimiter_of_multi_objects/>y",
        "<grounding><grounding>",
        "<groundin",
        "numbers 123 4.5 -7",
        "Punctuation!? yes; no: (maybe)",
    ]
    generated = []
    for _ in range(250):
        parts = []
        for _ in range(rng.randint(1, 8)):
            r = rng.random()
            if r < 0.15:
                parts.append(rng.choice(tags))
            elif r < 0.2:
                parts.append(rng.choice(["!", ",", ".", "?", "'", "-", "zz", "Q", "é"]))
            else:
                w = rng.choice(WORDS)
                parts.append(w.upper() if rng.random() < 0.1 else w)
        generated.append("".join(p + rng.choice([" ", "", "  ", " ", " \t"]) for p in parts))
    return fixed + [g for g in generated if g.strip()]


def test_kosmos2_tokenizer_matches_hf(sp_model, hf_tokenizer):
    ours = Kosmos2Tokenizer.from_file(sp_model)
    assert ours.vocab_size == len(hf_tokenizer)
    for tok in (
        "<grounding>",
        "<image>",
        "</image>",
        "</doc>",
        "<patch_index_0000>",
        "<patch_index_1023>",
        "<mask>",
        "<pad>",
        "<s>",
        "</s>",
        "<unk>",
    ):
        assert ours.token_to_id(tok) == hf_tokenizer.convert_tokens_to_ids(tok), tok
    strings = _parity_strings()
    assert len(strings) > 200
    mismatches = [
        (s, hf_tokenizer(s).input_ids, ours.encode(s))
        for s in strings
        if hf_tokenizer(s).input_ids != ours.encode(s)
    ]
    assert not mismatches, mismatches[:3]
    # Batches: HF right-padding with the same pad id.
    texts = strings[:6]
    ids, mask = ours.batch(texts, max_length=64)
    ref = hf_tokenizer(texts, padding="max_length", max_length=64)
    np.testing.assert_array_equal(ids, np.asarray(ref["input_ids"]))
    np.testing.assert_array_equal(mask, np.asarray(ref["attention_mask"]).astype(bool))
    assert ids.dtype == np.int32 and mask.dtype == bool


def test_kosmos2_tokenizer_layout_and_description(sp_model):
    ours = Kosmos2Tokenizer.from_file(sp_model)
    (bos, pad, eos, unk) = (ours.bos_id, ours.pad_id, ours.eos_id, ours.unk_id)
    assert (bos, pad, eos, unk) == (0, 1, 2, 3)
    pieces = ours.vocab_size - 2 - 1035
    assert (
        ours.token_to_id("</doc>") == pieces + 2 and ours.token_to_id("<grounding>") == pieces + 12
    )
    text = falcon_prompt("Put the spoon on the towel.")
    assert ours.decode(ours.encode(text)) == text
    # The description is JSON and self-contained (the model bytes travel with it).
    restored = tokenizer_from_dict(json.loads(json.dumps(ours.to_dict())))
    assert isinstance(restored, Kosmos2Tokenizer) and restored.encode(text) == ours.encode(text)
    bad = dict(ours.to_dict(), sha256="0" * 64)
    with pytest.raises(ValueError, match="sha256"):
        tokenizer_from_dict(bad)
    with pytest.raises(FileNotFoundError, match="no_such.model"):
        Kosmos2Tokenizer.from_file(sp_model.parent / "no_such.model")


def test_kosmos2_tokenizer_full_size_vocabulary(sp_model):
    """A 64000-piece model (the Kosmos-2 size) gives 65037 ids and HF's published special ids."""
    from sentencepiece import sentencepiece_model_pb2

    proto = sentencepiece_model_pb2.ModelProto()
    proto.ParseFromString(sp_model.read_bytes())
    for i in range(64000 - len(proto.pieces)):
        piece = proto.pieces.add()
        piece.piece, piece.score = f"\u2581filler{i}", -100.0 - i * 1e-3
    tok = Kosmos2Tokenizer(proto.SerializeToString())
    assert tok.vocab_size == Kosmos2Config.full().text.vocab_size == 65037
    # Kosmos-2 processor outputs start <s> <image>=64003 ... </image>=64004 <grounding>=64012.
    assert [tok.token_to_id(t) for t in ("<image>", "</image>", "<grounding>")] == [
        64003,
        64004,
        64012,
    ]
    assert tok.token_to_id("<patch_index_1023>") == 65036 and tok.mask_id == 64001


def test_word_tokenizer_roundtrip_and_determinism():
    corpus = INSTRUCTIONS * 2
    tok = WordTokenizer.from_instructions(corpus)
    shuffled = list(corpus)
    random.Random(3).shuffle(shuffled)
    assert WordTokenizer.from_instructions(shuffled).to_dict() == tok.to_dict()
    assert tok.words == sorted(tok.words)
    for instruction in INSTRUCTIONS:
        prompt = falcon_prompt(instruction)
        ids = tok.encode(prompt)
        assert ids[0] == tok.bos_id and ids[-1] == tok.eos_id and ids[1] == tok.grounding_id
        assert tok.unk_id not in ids
        assert tok.decode(ids) == "<grounding>" + prompt[len("<grounding>") :].lower()
    assert tok.encode("pick up the flamingo") == [0] + [
        tok.encode(w)[1] for w in ("pick", "up", "the")
    ] + [3, 2]
    assert tok.encode("<grounding>pick") == tok.encode("<grounding> pick")
    restored = tokenizer_from_dict(json.loads(json.dumps(tok.to_dict())))
    assert restored.encode(falcon_prompt(INSTRUCTIONS[1])) == tok.encode(
        falcon_prompt(INSTRUCTIONS[1])
    )
    assert tok.vocab_size <= Kosmos2Config.tiny().text.vocab_size


def test_tokenizers_reject_empty_and_overlong_inputs(sp_model):
    word = WordTokenizer.from_instructions(INSTRUCTIONS)
    for tok in (word, Kosmos2Tokenizer.from_file(sp_model)):
        with pytest.raises(ValueError, match=r"text: is empty"):
            tok.encode("   ")
        with pytest.raises(
            ValueError,
            match=r"texts\[1\] 'pick up the red block and the blue block' has \d+ tokens",
        ):
            tok.batch(["pick", "pick up the red block and the blue block"], max_length=6)
        ids, mask = tok.batch(["pick up", "open the top drawer"], max_length=8)
        assert ids.shape == (2, 8) and mask.sum(axis=1).tolist() == [
            len(tok.encode("pick up")),
            len(tok.encode("open the top drawer")),
        ]
        assert np.all(ids[~mask] == tok.pad_id)
    with pytest.raises(ValueError, match=r"instructions\[1\]: is empty"):
        tokenize_instructions(word, ["open the drawer", " \n "], max_length=16)
    with pytest.raises(ValueError, match="single string"):
        tokenize_instructions(word, "open the drawer", max_length=16)


def test_tokenize_instructions_applies_the_falcon_prompt():
    assert falcon_prompt("  open the drawer \n") == "<grounding>An image of a robot open the drawer"
    assert FALCON_PROMPT_PREFIX == "<grounding>An image of a robot "
    tok = WordTokenizer.from_instructions(INSTRUCTIONS)
    ids, mask = tokenize_instructions(tok, INSTRUCTIONS[:3], max_length=20)
    expected, _ = tok.batch([falcon_prompt(i) for i in INSTRUCTIONS[:3]], 20)
    np.testing.assert_array_equal(ids, expected)
    assert mask[:, 0].all() and (ids[:, 1] == tok.grounding_id).all()
