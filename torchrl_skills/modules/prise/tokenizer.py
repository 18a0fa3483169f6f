"""PRISE stage II: byte-pair encoding of action-code sequences (:class:`CodeTokenizer`) and stage III's labels."""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Iterable, Sequence

import torch

from torchrl_skills import keys
from torchrl_skills.modules.prise.keys import PRISE_CODE
from torchrl_skills.modules.prise.model import PriseModel

_CHAR0 = 0x4E00  # code c <-> chr(_CHAR0 + c): CJK ideographs, never whitespace or punctuation


def _require_tokenizers():
    try:
        import tokenizers  # noqa: F401
    except ImportError as err:  # pragma: no cover - depends on the install
        raise ImportError("PRISE's BPE needs Hugging Face tokenizers: pip install tokenizers") from err
    return tokenizers


class CodeTokenizer:
    """Byte-pair encoding of action-code sequences with Hugging Face ``tokenizers`` (PRISE stage II).

    Code c is the character ``chr(0x4E00 + c)``; each demo is one word. Every single code is in the vocabulary
    (the trainer's initial alphabet), so any code sequence encodes, and ``decode(encode(codes)) == codes``.

    Args:
        tokenizer (tokenizers.Tokenizer): a trained BPE tokenizer over these characters.
        num_codes (int): C.

    Examples:
        >>> tok = CodeTokenizer.train([[0, 1, 2, 0, 1, 2, 0, 1], [2, 0, 1, 2]], num_codes=3, vocab_size=6, min_frequency=2)
        >>> ids = tok.encode([0, 1, 2, 0, 1])
        >>> tok.decode(ids), 3 < tok.vocab_size <= 6  # the 3 codes + merges of pairs seen >= 2 times
        ([0, 1, 2, 0, 1], True)
        >>> codes, lengths = tok.token_table()
        >>> codes.shape[0] == tok.vocab_size, codes.dtype
        (True, torch.int64)
    """

    def __init__(self, tokenizer, num_codes: int) -> None:
        self.tokenizer = tokenizer
        self.num_codes = int(num_codes)
        vocab = tokenizer.get_vocab()
        missing = [c for c in range(self.num_codes) if chr(_CHAR0 + c) not in vocab]
        if missing:
            raise ValueError(f"CodeTokenizer: codes {missing} are not in the vocabulary; is num_codes={num_codes} right?")
        for tok in vocab:
            bad = [ch for ch in tok if not 0 <= ord(ch) - _CHAR0 < self.num_codes]
            if bad:
                raise ValueError(f"CodeTokenizer: token {tok!r} is not made of the {num_codes} code characters")

    @staticmethod
    def to_text(codes: Iterable[int]) -> str:
        """The characters of a code sequence."""
        return "".join(chr(_CHAR0 + int(c)) for c in codes)

    @staticmethod
    def from_text(text: str) -> list[int]:
        """The codes of a string of code characters."""
        return [ord(ch) - _CHAR0 for ch in text]

    @classmethod
    def train(cls, sequences: Sequence[Sequence[int]], *, num_codes: int, vocab_size: int = 200, min_frequency: int = 5,
              max_token_length: int = 20) -> "CodeTokenizer":
        """Learns the BPE vocabulary of ``sequences`` (one list of codes per demo).

        Keyword Args:
            num_codes: C (every code joins the vocabulary, seen or not).
            vocab_size: the largest vocabulary, codes included (PRISE: 200); fewer when merges run out.
            min_frequency: a pair is merged only if it occurs at least this often (PRISE: 5).
            max_token_length: longest token, in codes (PRISE: 20).

        Raises:
            ValueError: ``vocab_size < num_codes``, a code out of range, or no sequence.
        """
        tk = _require_tokenizers()
        if vocab_size < num_codes:
            raise ValueError(f"CodeTokenizer.train: vocab_size={vocab_size} must be >= num_codes={num_codes}")
        if max_token_length < 1 or min_frequency < 0:
            raise ValueError(f"CodeTokenizer.train: max_token_length must be >= 1 and min_frequency >= 0, got "
                             f"{max_token_length}, {min_frequency}")
        sequences = [[int(c) for c in s] for s in sequences if len(s)]
        if not sequences:
            raise ValueError("CodeTokenizer.train: no code sequence to learn from")
        bad = sorted({c for s in sequences for c in s if not 0 <= c < num_codes})
        if bad:
            raise ValueError(f"CodeTokenizer.train: codes {bad[:8]} are outside [0, {num_codes})")
        tokenizer = tk.Tokenizer(tk.models.BPE())
        tokenizer.pre_tokenizer = tk.pre_tokenizers.WhitespaceSplit()
        trainer = tk.trainers.BpeTrainer(
            vocab_size=vocab_size, min_frequency=min_frequency, max_token_length=max_token_length, special_tokens=[],
            initial_alphabet=[chr(_CHAR0 + c) for c in range(num_codes)], limit_alphabet=num_codes, show_progress=False,
        )
        tokenizer.train_from_iterator([cls.to_text(s) for s in sequences], trainer=trainer)
        return cls(tokenizer, num_codes)

    @property
    def vocab_size(self) -> int:
        return int(self.tokenizer.get_vocab_size())

    def encode(self, codes: Sequence[int]) -> list[int]:
        """BPE token ids of a code sequence."""
        if not len(codes):
            return []
        return list(self.tokenizer.encode(self.to_text(codes)).ids)

    def decode(self, ids: Sequence[int]) -> list[int]:
        """The code sequence of token ids (exact inverse of :meth:`encode`)."""
        return [c for i in ids for c in self.from_text(self.tokenizer.id_to_token(int(i)))]

    def token_table(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(codes int64 [V, L], lengths int64 [V])``: the codes of token v in ``codes[v, :lengths[v]]``, -1 after."""
        toks = [self.tokenizer.id_to_token(v) for v in range(self.vocab_size)]
        L = max(len(t) for t in toks)
        codes = torch.full((len(toks), L), -1, dtype=torch.long)
        for v, t in enumerate(toks):
            codes[v, : len(t)] = torch.tensor(self.from_text(t))
        return codes, torch.tensor([len(t) for t in toks], dtype=torch.long)

    def first_tokens(self, codes: Sequence[int]) -> list[int]:
        """The reference code's labels: the first token of the BPE encoding of ``codes[t:]``, for every t."""
        if not len(codes):
            return []
        text = self.to_text(codes)
        return [e.ids[0] for e in self.tokenizer.encode_batch([text[t:] for t in range(len(text))])]

    def save(self, path: str | os.PathLike) -> Path:
        """Writes the tokenizer JSON (Hugging Face format) plus ``num_codes``; returns the path."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        payload = {"num_codes": self.num_codes, "tokenizer": json.loads(self.tokenizer.to_str())}
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(json.dumps(payload))
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> "CodeTokenizer":
        """Reads a tokenizer written by :meth:`save`.

        Raises:
            FileNotFoundError: no file at ``path`` (run pretrain-prise first).
        """
        tk = _require_tokenizers()
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no PRISE tokenizer at {path}; run `torchrl-skills pretrain-prise` first")
        payload = json.loads(path.read_text())
        if "num_codes" not in payload or "tokenizer" not in payload:
            raise ValueError(f"{path} is not a PRISE tokenizer file (keys: {sorted(payload)})")
        return cls(tk.Tokenizer.from_str(json.dumps(payload["tokenizer"])), payload["num_codes"])


def longest_prefix_tokens(codes: torch.Tensor, token_codes: torch.Tensor, token_lengths: torch.Tensor,
                          mask: torch.Tensor | None = None) -> torch.Tensor:
    """Stage III labels: at every step, the longest vocabulary token that is a prefix of the codes from t on.

    Args:
        codes (Tensor): int64 ``[B, T]`` code sequences.
        token_codes (Tensor): int64 ``[V, L]`` codes per token, padded with -1 (:meth:`CodeTokenizer.token_table`).
        token_lengths (Tensor): int64 ``[V]``.
        mask (Tensor, optional): bool ``[B, T]``, False on padding (a token never runs past the episode end).

    Returns:
        int64 ``[B, T]`` token ids (-1 on padded steps, or where no token matches).

    Examples:
        >>> table = torch.tensor([[0, -1], [1, -1], [0, 1]])
        >>> longest_prefix_tokens(torch.tensor([[0, 1, 1, 0]]), table, torch.tensor([1, 1, 2])).tolist()
        [[2, 1, 1, 0]]
    """
    B, T = codes.shape
    V, L = token_codes.shape
    valid = torch.ones(B, T, dtype=torch.bool, device=codes.device) if mask is None else mask.bool()
    seq = torch.where(valid, codes.long(), torch.full_like(codes.long(), -2))
    seq = torch.cat([seq, seq.new_full((B, L), -2)], 1)
    windows = seq.unfold(1, L, 1)[:, :T]  # [B, T, L]
    table = token_codes.to(codes.device)
    match = ((windows[:, :, None, :] == table) | (table < 0)).all(-1)  # [B, T, V]
    score = torch.where(match, token_lengths.to(codes.device), torch.full_like(token_lengths.to(codes.device), -1))
    best, label = score.max(-1)
    return torch.where(valid & (best > 0), label, torch.full_like(label, -1))


def demo_code_sequences(model: PriseModel, dataset, *, batch_size: int = 8, device=None) -> list[list[int]]:
    """Stage II input: the code sequence of every demo of a :class:`~torchrl_skills.data.DemoDataset`, in order.

    Runs :meth:`PriseModel.infer_codes` without gradient over whole episodes (``dataset.episode_loader``, no
    shuffling) and cuts each at its length.
    """
    device = device if device is not None else next(model.parameters()).device
    was_training = model.training
    model.eval()
    out: list[list[int]] = []
    with torch.no_grad():
        for batch in dataset.episode_loader(batch_size, shuffle=False):
            td = model.infer_codes(batch.to(device))
            codes = td.get(PRISE_CODE)
            mask = td.get(keys.MASK, None)
            lengths = mask.reshape(codes.shape).sum(-1).tolist() if mask is not None else [codes.shape[1]] * codes.shape[0]
            out += [codes[b, : int(n)].tolist() for b, n in enumerate(lengths)]
    model.train(was_training)
    return out
