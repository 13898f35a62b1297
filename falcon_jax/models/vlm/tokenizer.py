"""Tokenizers for the Kosmos-2 text decoder and the FALCON prompt.

One small interface (:class:`Tokenizer`): ``vocab_size``, ``bos_id``, ``eos_id``, ``pad_id``,
``unk_id``, ``encode(text)`` (BOS/EOS included), ``decode(ids)``, ``batch(texts, max_length)``
(right-padded numpy ``(ids int32, mask bool)``; raises instead of truncating) and a
JSON-serialisable ``to_dict()`` / :func:`tokenizer_from_dict` so checkpoints carry the tokenizer.

- :class:`Kosmos2Tokenizer` reproduces the Kosmos-2 processor's tokenizer (HF ``XLMRobertaTokenizer``
  plus the 1035 tokens ``Kosmos2Processor`` adds) from a local sentencepiece model; nothing is
  downloaded.
- :class:`WordTokenizer` is a word-level tokenizer the project builds itself from a corpus of
  instructions, for tiny configs and the simulated demo.

Both use the Kosmos-2 / fairseq special ids ``<s>`` = 0, ``<pad>`` = 1, ``</s>`` = 2, ``<unk>`` = 3,
so the text config's pad / bos / eos ids hold for either.
"""

from __future__ import annotations

import abc
import base64
import collections
import hashlib
import os
import re
from collections.abc import Iterable, Mapping, Sequence

import numpy as np

BOS, PAD, EOS, UNK = "<s>", "<pad>", "</s>", "<unk>"
GROUNDING = "<grounding>"
FALCON_PROMPT_PREFIX = GROUNDING + "An image of a robot "
# The official Kosmos prompt (§1.3). ``config.data.prompt_template`` defaults to it; the template a
# model was trained with is stored in its checkpoint's ``inputs`` asset and served from there.
FALCON_PROMPT = FALCON_PROMPT_PREFIX + "{instruction}"

# Kosmos2Processor's added tokens, in the order (hence with the ids) HF assigns them.
KOSMOS2_TAG_TOKENS = (
    "</doc>",
    "<image>",
    "</image>",
    "</chunk>",
    "</line>",
    "<phrase>",
    "</phrase>",
    "<object>",
    "</object>",
    "</delimiter_of_multi_objects/>",
    GROUNDING,
)


def kosmos2_added_tokens(num_patch_index_tokens: int = 1024) -> tuple:
    """The tag tokens followed by ``<patch_index_0000>`` .. ``<patch_index_{n-1}>``."""
    return KOSMOS2_TAG_TOKENS + tuple(
        f"<patch_index_{i:04d}>" for i in range(num_patch_index_tokens)
    )


def _check_text(text: str, what: str = "text") -> None:
    if not isinstance(text, str):
        raise ValueError(f"{what}: expected a string, got {type(text).__name__}")
    if not text.strip():
        raise ValueError(f"{what}: is empty (after stripping whitespace): {text!r}")


class Tokenizer(abc.ABC):
    """The interface the data pipeline, the policy and the checkpoints rely on."""

    bos_id: int = 0
    pad_id: int = 1
    eos_id: int = 2
    unk_id: int = 3

    @property
    @abc.abstractmethod
    def vocab_size(self) -> int:
        """Number of ids (the text config's ``vocab_size`` must be at least this)."""

    @abc.abstractmethod
    def encode(self, text: str) -> list:
        """``[BOS] + ids(text) + [EOS]``; raises ValueError on empty text."""

    @abc.abstractmethod
    def decode(self, ids: Iterable[int]) -> str:
        """Text of ``ids`` (BOS / EOS / PAD dropped)."""

    @abc.abstractmethod
    def to_dict(self) -> dict:
        """A JSON-serialisable description; :func:`tokenizer_from_dict` rebuilds the tokenizer."""

    def batch(self, texts: Sequence[str], max_length: int) -> tuple:
        """Right-padded ids of several texts.

        Args:
          texts: N strings.
          max_length: the fixed length L.

        Returns:
          ``(ids, mask)``: (N, L) int32 padded with ``pad_id``, (N, L) bool.

        Raises:
          ValueError: a text is empty or needs more than ``max_length`` tokens (never truncated).
        """
        if isinstance(texts, str):
            raise ValueError("texts: expected a sequence of strings, got a single string")
        if max_length < 2:
            raise ValueError(f"max_length must be >= 2 (BOS and EOS), got {max_length}")
        ids = np.full((len(texts), max_length), self.pad_id, np.int32)
        mask = np.zeros((len(texts), max_length), bool)
        for i, text in enumerate(texts):
            _check_text(text, f"texts[{i}]")
            row = self.encode(text)
            if len(row) > max_length:
                raise ValueError(
                    f"texts[{i}] {text!r} has {len(row)} tokens (BOS/EOS included), more than "
                    f"max_length={max_length}; raise max_length (text is never truncated)"
                )
            ids[i, : len(row)] = row
            mask[i, : len(row)] = True
        return ids, mask


# ----------------------------------------------------------------------------- Kosmos-2


class Kosmos2Tokenizer(Tokenizer):
    """Kosmos-2's XLM-R sentencepiece tokenizer with the processor's added tokens.

    Id layout (fairseq / HF ``XLMRobertaTokenizer``): ``<s>`` 0, ``<pad>`` 1, ``</s>`` 2, ``<unk>``
    3; sentencepiece piece k >= 3 -> k + 1; ``<mask>`` = pieces + 1; then the added tokens of
    :func:`kosmos2_added_tokens` (``</doc>`` = pieces + 2, ..., ``<grounding>`` = pieces + 12,
    patch indices after). At full size: 64000 pieces -> 65037 ids.

    Like HF, added and special tokens are matched in the raw text first; whitespace around them is
    dropped and every text chunk between them is encoded by sentencepiece with its own dummy
    prefix (so ``"<grounding>An"`` and ``"<grounding> An"`` give the same ids).

    Args:
      model_proto: the serialised sentencepiece model (``.model`` file bytes).
      num_patch_index_tokens: patch-index tokens Kosmos2Processor adds (1024).
      source: where the model came from (error messages only).
    """

    def __init__(
        self,
        model_proto: bytes,
        num_patch_index_tokens: int = 1024,
        source: str = "sentencepiece model",
    ):
        import sentencepiece as spm

        self._proto = bytes(model_proto)
        self.source = source
        self.num_patch_index_tokens = int(num_patch_index_tokens)
        try:
            self._sp = spm.SentencePieceProcessor(model_proto=self._proto)
        except Exception as e:  # sentencepiece raises RuntimeError / OSError on bad protos
            raise ValueError(f"{source}: not a sentencepiece model ({e})") from e
        sp = self._sp
        if not (sp.is_unknown(0) and sp.is_control(1) and sp.is_control(2)):
            raise ValueError(
                f"{source}: expected an XLM-R style model (piece 0 <unk>, 1 <s>, 2 </s>), got "
                f"{[sp.id_to_piece(i) for i in range(min(3, sp.get_piece_size()))]}"
            )
        self._num_pieces = sp.get_piece_size()
        self.mask_id = self._num_pieces + 1
        specials = {
            BOS: self.bos_id,
            PAD: self.pad_id,
            EOS: self.eos_id,
            UNK: self.unk_id,
            "<mask>": self.mask_id,
        }
        added = kosmos2_added_tokens(self.num_patch_index_tokens)
        self._added = dict(specials)
        for i, tok in enumerate(added):
            self._added[tok] = self._num_pieces + 2 + i
        self._added_by_id = {i: t for t, i in self._added.items()}
        # Longest first, so a token is never cut by a shorter one that is its prefix.
        self._split_re = re.compile(
            "|".join(re.escape(t) for t in sorted(self._added, key=len, reverse=True))
        )

    @classmethod
    def from_file(cls, path: str, num_patch_index_tokens: int = 1024) -> Kosmos2Tokenizer:
        """From a local ``sentencepiece.bpe.model`` (e.g. of ``microsoft/kosmos-2-patch14-224``)."""
        path = os.fspath(path)
        if not os.path.isfile(path):
            raise FileNotFoundError(f"sentencepiece model not found: {path}")
        with open(path, "rb") as f:
            return cls(f.read(), num_patch_index_tokens, source=path)

    @property
    def vocab_size(self) -> int:
        return self._num_pieces + 2 + len(KOSMOS2_TAG_TOKENS) + self.num_patch_index_tokens

    def token_to_id(self, token: str) -> int:
        """Id of an added / special token or a sentencepiece piece (``<unk>`` if unknown)."""
        if token in self._added:
            return self._added[token]
        return self._piece_id(self._sp.piece_to_id(token))

    def _piece_id(self, sp_id: int) -> int:
        return self.unk_id if sp_id == 0 else sp_id + 1

    def _encode_chunk(self, chunk: str) -> list:
        return [self._piece_id(i) for i in self._sp.encode(chunk)]

    def encode(self, text: str) -> list:
        _check_text(text)
        ids = [self.bos_id]
        start = 0
        for match in self._split_re.finditer(text):
            ids += self._encode_chunk(text[start : match.start()])
            ids.append(self._added[match.group(0)])
            start = match.end()
        ids += self._encode_chunk(text[start:])
        return ids + [self.eos_id]

    def decode(self, ids: Iterable[int]) -> str:
        out, run = [], []

        def flush():
            if run:
                out.append(self._sp.decode([i - 1 for i in run]))
                run.clear()

        for i in (int(x) for x in ids):
            if i in (self.bos_id, self.eos_id, self.pad_id):
                continue
            if i in self._added_by_id:
                flush()
                out.append(self._added_by_id[i])
            elif 4 <= i <= self._num_pieces:
                run.append(i)
            else:
                raise ValueError(f"ids: {i} is outside the vocabulary [0, {self.vocab_size})")
        flush()
        return "".join(out)

    def to_dict(self) -> dict:
        return {
            "type": "kosmos2_sentencepiece",
            "num_patch_index_tokens": self.num_patch_index_tokens,
            "sha256": hashlib.sha256(self._proto).hexdigest(),
            "model_proto": base64.b64encode(self._proto).decode("ascii"),
        }

    @classmethod
    def from_dict(cls, d: Mapping) -> Kosmos2Tokenizer:
        proto = base64.b64decode(d["model_proto"])
        digest = hashlib.sha256(proto).hexdigest()
        if d.get("sha256", digest) != digest:
            raise ValueError(
                f"tokenizer description: sentencepiece model sha256 {digest} != recorded {d['sha256']}"
            )
        return cls(proto, d.get("num_patch_index_tokens", 1024), source="tokenizer description")


# ----------------------------------------------------------------------------- word level


class WordTokenizer(Tokenizer):
    """A deterministic word-level tokenizer for tiny configs and the simulated demo.

    Text is split into ``<grounding>``, runs of word characters and single punctuation marks
    (lower-cased unless ``lowercase=False``); unknown words map to ``<unk>``. Ids: the four specials,
    ``<grounding>`` = 4, then the vocabulary words.

    Args:
      words: vocabulary words after the specials and ``<grounding>``, in id order.
      lowercase: fold case before lookup.
    """

    _PIECE_RE = re.compile(re.escape(GROUNDING) + r"|\w+|[^\w\s]")

    def __init__(self, words: Sequence[str], lowercase: bool = True):
        words = list(words)
        reserved = {BOS, PAD, EOS, UNK, GROUNDING}
        clash = sorted(reserved & set(words))
        if clash:
            raise ValueError(f"words: {clash} are reserved tokens")
        if len(set(words)) != len(words):
            dup = sorted(w for w, c in collections.Counter(words).items() if c > 1)
            raise ValueError(f"words: duplicates {dup[:10]}")
        self.lowercase = bool(lowercase)
        self._tokens = [BOS, PAD, EOS, UNK, GROUNDING] + words
        self._ids = {t: i for i, t in enumerate(self._tokens)}
        self.grounding_id = 4

    @classmethod
    def build(
        cls, corpus: Iterable[str], *, lowercase: bool = True, min_count: int = 1
    ) -> WordTokenizer:
        """Vocabulary = every piece of the corpus seen at least ``min_count`` times, sorted.

        Sorting (not first-seen order) makes the ids independent of the corpus order.
        """
        counts: collections.Counter = collections.Counter()
        for i, text in enumerate(corpus):
            _check_text(text, f"corpus[{i}]")
            counts.update(p for p in cls._pieces(text, lowercase) if p != GROUNDING)
        words = sorted(w for w, c in counts.items() if c >= min_count)
        return cls(words, lowercase)

    @classmethod
    def from_instructions(
        cls, instructions: Iterable[str], *, template: str = FALCON_PROMPT, **kwargs
    ) -> WordTokenizer:
        """Built from ``falcon_prompt(i, template)`` of every instruction (so the prompt's own
        words are in the vocabulary)."""
        return cls.build([falcon_prompt(i, template) for i in instructions], **kwargs)

    @classmethod
    def _pieces(cls, text: str, lowercase: bool) -> list:
        return [
            p if (p == GROUNDING or not lowercase) else p.lower()
            for p in cls._PIECE_RE.findall(text)
        ]

    @property
    def vocab_size(self) -> int:
        return len(self._tokens)

    @property
    def words(self) -> list:
        return self._tokens[5:]

    def encode(self, text: str) -> list:
        _check_text(text)
        body = [self._ids.get(p, self.unk_id) for p in self._pieces(text, self.lowercase)]
        return [self.bos_id] + body + [self.eos_id]

    def decode(self, ids: Iterable[int]) -> str:
        out = ""
        for i in (int(x) for x in ids):
            if not 0 <= i < len(self._tokens):
                raise ValueError(f"ids: {i} is outside the vocabulary [0, {len(self._tokens)})")
            if i in (self.bos_id, self.eos_id, self.pad_id):
                continue
            tok = self._tokens[i]
            glue = (
                (not out)
                or out.endswith(GROUNDING)
                or (len(tok) == 1 and not tok.isalnum() and tok != "_")
            )
            out += tok if glue else " " + tok
        return out

    def to_dict(self) -> dict:
        return {"type": "word", "lowercase": self.lowercase, "words": list(self.words)}

    @classmethod
    def from_dict(cls, d: Mapping) -> WordTokenizer:
        return cls(d["words"], d.get("lowercase", True))


# ----------------------------------------------------------------------------- FALCON prompt


def falcon_prompt(instruction: str, template: str = FALCON_PROMPT) -> str:
    """``template`` with ``{instruction}`` replaced by the stripped instruction.

    The only prompt builder: the data pipeline (``config.data.prompt_template``), the word
    tokenizer's vocabulary and the policy (the checkpoint's ``inputs.prompt_template``) call it.
    The default is the official template (§1.3): ``"<grounding>An image of a robot " + text``.
    """
    if not isinstance(instruction, str):
        raise ValueError(f"instruction: expected a string, got {type(instruction).__name__}")
    if "{instruction}" not in template:
        raise ValueError(f"prompt template {template!r} lacks '{{instruction}}'")
    return template.format(instruction=instruction.strip())


def tokenize_instructions(
    tokenizer: Tokenizer,
    instructions: Sequence[str],
    max_length: int,
    template: str = FALCON_PROMPT,
) -> tuple:
    """``tokenizer.batch`` of the prompts -> ((N, L) int32 ids, (N, L) bool mask).

    Raises ValueError for a single string instead of a sequence and for an empty instruction."""
    if isinstance(instructions, str):
        raise ValueError("instructions: expected a sequence of strings, got a single string")
    prompts = []
    for i, instruction in enumerate(instructions):
        _check_text(instruction, f"instructions[{i}]")
        prompts.append(falcon_prompt(instruction, template))
    ids, mask = tokenizer.batch(prompts, max_length)
    return np.asarray(ids, np.int32), np.asarray(mask, bool)


_TYPES = {"kosmos2_sentencepiece": Kosmos2Tokenizer, "word": WordTokenizer}


def tokenizer_from_dict(d: Mapping) -> Tokenizer:
    """Rebuilds a tokenizer from its ``to_dict()`` description."""
    kind = d.get("type") if isinstance(d, Mapping) else None
    if kind not in _TYPES:
        raise ValueError(
            f"tokenizer description: unknown type {kind!r}; expected one of {sorted(_TYPES)}"
        )
    return _TYPES[kind].from_dict(d)
