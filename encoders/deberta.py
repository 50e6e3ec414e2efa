"""Built-in plugin: DeBERTa token features through transformers.

Offline, a DeBERTa-v3 sentencepiece file is usually not at hand; with `pretrained=False` the
tokenizer is then built from a given corpus (WordPiece, with the `tokenizers` library, in
milliseconds) and its vocabulary is part of the fingerprint.
"""

from __future__ import annotations

import hashlib
from typing import TYPE_CHECKING, Any

import torch

from encoders.base import Encoder, Features
from encoders.hookspecs import hookimpl
from encoders.weights import WeightsNotFoundError, hub_cache_dir, wants_weights
from mat.shared.registry import Register

if TYPE_CHECKING:  # transformers is imported where a tokenizer is built, not at import
    from transformers import PreTrainedTokenizerBase

# Sizes of the released checkpoints (their config.json), so a random model has the right shape.
ARCHS: dict[str, dict[str, Any]] = {
    "deberta-v3-base": {
        "hidden_size": 768,
        "num_hidden_layers": 12,
        "num_attention_heads": 12,
        "intermediate_size": 3072,
        "vocab_size": 128100,
    },
    "mdeberta-v3-base": {
        "hidden_size": 768,
        "num_hidden_layers": 12,
        "num_attention_heads": 12,
        "intermediate_size": 3072,
        "vocab_size": 251000,
    },
    "tiny": {
        "hidden_size": 32,
        "num_hidden_layers": 2,
        "num_attention_heads": 2,
        "intermediate_size": 64,
        "max_position_embeddings": 128,
    },
}
V3_COMMON: dict[str, Any] = {
    "relative_attention": True,
    "position_buckets": 256,
    "norm_rel_ebd": "layer_norm",
    "share_att_key": True,
    "pos_att_type": ["p2c", "c2p"],
    "max_relative_positions": -1,
    "position_biased_input": False,
}
# The default corpus for a trained tokenizer: instruction-like English, as in the built-in task.
DEFAULT_CORPUS = (
    "go to the red ball then pick up the blue key and open the yellow door",
    "put the green box next to the purple ball after you go to the grey key",
    "turn left turn right move forward you should go straight ahead turn around",
    "the ball is to your front left 3 steps away the door is in the room behind you",
    "where is the object what colour is it which direction should i go",
)


def train_tokenizer(corpus: tuple[str, ...] | list[str]) -> PreTrainedTokenizerBase:
    """A WordPiece tokenizer whose vocabulary is built from `corpus`, as a fast tokenizer.

    The vocabulary is the corpus's words plus its single characters (as word starts and as
    "##" continuations, so unseen words split into characters instead of [UNK]), sorted: the
    same corpus always gives the same ids. (The `tokenizers` trainers order ties differently
    from run to run, which would change the features of identical weights.)
    """
    from tokenizers import Tokenizer, models, normalizers, pre_tokenizers, processors
    from transformers import PreTrainedTokenizerFast

    specials = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]"]
    normalizer = normalizers.Sequence([normalizers.NFKC(), normalizers.Lowercase()])
    pre = pre_tokenizers.Whitespace()
    words: set[str] = set()
    for line in corpus:
        words.update(w for w, _ in pre.pre_tokenize_str(normalizer.normalize_str(line)))
    chars = {c for w in words for c in w}
    pieces = sorted(words | chars) + sorted(f"##{c}" for c in chars)
    vocab = {tok: i for i, tok in enumerate(specials + pieces)}
    tok = Tokenizer(models.WordPiece(vocab=vocab, unk_token="[UNK]"))
    tok.normalizer = normalizer
    tok.pre_tokenizer = pre
    tok.post_processor = processors.TemplateProcessing(
        single="[CLS] $A [SEP]", special_tokens=[("[CLS]", 2), ("[SEP]", 3)]
    )
    return PreTrainedTokenizerFast(
        tokenizer_object=tok,
        pad_token="[PAD]",
        unk_token="[UNK]",
        cls_token="[CLS]",
        sep_token="[SEP]",
        mask_token="[MASK]",
    )


class DebertaEncoder(Encoder):
    """Token features (B, L, H) with the attention mask, and their masked mean as `pooled`."""

    modality = "text"

    def __init__(
        self,
        name: str,
        arch: str,
        pretrained: bool | str = False,
        corpus: tuple[str, ...] | list[str] = DEFAULT_CORPUS,
        seed: int = 0,
    ):
        from transformers import AutoModel, AutoTokenizer, DebertaV2Config, DebertaV2Model

        if not wants_weights(pretrained):
            tokenizer = train_tokenizer(corpus)
            if arch not in ARCHS:
                raise KeyError(
                    f"Unknown DeBERTa architecture {arch!r}; built in: {', '.join(ARCHS)} "
                    f"(or pass pretrained=<local folder>)"
                )
            sizes: dict[str, Any] = {
                **ARCHS[arch],
                "vocab_size": len(tokenizer),
                "pad_token_id": tokenizer.pad_token_id,
            }
            config = DebertaV2Config(**V3_COMMON, **sizes)
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(seed)
                model = DebertaV2Model(config)
            weights = "random"
            arch_cfg = {"arch": arch, **config.to_diff_dict()}
        else:
            source = str(pretrained if pretrained is not True else _HUB_NAMES.get(arch, arch))
            try:
                tokenizer = AutoTokenizer.from_pretrained(source, local_files_only=True)
                model = AutoModel.from_pretrained(source, local_files_only=True)
            except OSError as exc:
                raise WeightsNotFoundError(
                    f"DeBERTa {source!r} is not on this machine: looked for a local folder with "
                    f"config.json, weights and a tokenizer, and for {source!r} in the Hugging Face "
                    f"cache ({hub_cache_dir()}). Download it where you have a network "
                    f"(huggingface-cli download {_HUB_NAMES.get(arch, source)}) or pass "
                    f"pretrained='/path/to/folder' ({type(exc).__name__}: {exc})"
                ) from exc
            weights = source
            arch_cfg = {"arch": arch, **model.config.to_diff_dict()}
        arch_cfg.pop("transformers_version", None)
        super().__init__(name, {"family": "transformers", **arch_cfg}, weights)
        self.model = model
        self.tokenizer = tokenizer
        self.embed_dim = model.config.hidden_size
        self.freeze()

    def preprocessing(self) -> dict[str, Any]:
        return {"tokenizer": type(self.tokenizer).__name__, "vocab_sha256": vocab_digest(self)}

    @torch.no_grad()
    def encode(self, batch: list[str]) -> Features:
        tokens, mask, mean = encode_tokens(self, batch)
        return Features(pooled=mean, tokens=tokens, mask=mask)


def vocab_digest(encoder: Encoder) -> str:
    """sha256 of a text encoder's whole vocabulary (token -> id), for its fingerprint."""
    # Any: a plain attribute, which nn.Module's __getattr__ stub types as Tensor | Module
    tokenizer: Any = encoder.tokenizer
    vocab = sorted(tokenizer.get_vocab().items())
    return hashlib.sha256(repr(vocab).encode()).hexdigest()


def encode_tokens(
    encoder: Encoder, batch: list[str], max_length: int | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(tokens (B, L, H), mask (B, L), masked mean (B, H)) of a transformers text encoder's
    `model` and `tokenizer` on `batch`, cut at `max_length` tokens (None: the tokenizer's)."""
    # Any: the subclass's attributes, which nn.Module's __getattr__ stub types as Tensor | Module
    tokenizer: Any = encoder.tokenizer
    model: Any = encoder.model
    device = next(encoder.parameters()).device
    enc = tokenizer(
        list(batch), padding=True, truncation=True, max_length=max_length, return_tensors="pt"
    )
    enc = {k: v.to(device) for k, v in enc.items() if k in ("input_ids", "attention_mask")}
    tokens = model(**enc).last_hidden_state
    mask = enc["attention_mask"].bool()
    weights = mask.unsqueeze(-1).to(tokens.dtype)
    mean = (tokens * weights).sum(dim=1) / weights.sum(dim=1).clamp_min(1)
    return tokens, mask, mean


_HUB_NAMES = {
    "deberta-v3-base": "microsoft/deberta-v3-base",
    "mdeberta-v3-base": "microsoft/mdeberta-v3-base",
}


@hookimpl
def register_encoders(register: Register) -> None:
    register(
        "deberta",
        lambda pretrained=False, arch="deberta-v3-base", corpus=DEFAULT_CORPUS, seed=0: (
            DebertaEncoder("deberta", arch, pretrained, corpus, seed)
        ),
        modality="text",
        description="DeBERTa-v3 (arch=deberta-v3-base, mdeberta-v3-base; pretrained=<folder>)",
    )
    register(
        "tiny-deberta",
        lambda pretrained=False, corpus=DEFAULT_CORPUS, seed=0: DebertaEncoder(
            "tiny-deberta", "tiny", pretrained, corpus, seed
        ),
        modality="text",
        description="a 2-layer, 32-wide DeBERTa-v3 with a tokenizer trained on the task's words",
    )
