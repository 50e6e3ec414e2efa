"""The MiniLM encoder: the user's loading path from a folder, the missing extra named, and the
real packaged weights behaving like the real model (paraphrases closer than unrelated pairs)."""

import importlib.util
import subprocess
import sys

import pytest
import torch
from clirun import HANG_S

import encoders
from encoders import minilm

HAS_EXTRA = importlib.util.find_spec(minilm.PACKAGE) is not None
SENTENCES = ["go to the red ball", "pick up the blue key", "walk towards the red ball"]


def test_a_saved_folder_loads_through_the_users_route(tmp_path):
    source = encoders.create_encoder("minilm", seed=3)  # random weights, the real shape
    source.model.save_pretrained(tmp_path)
    source.tokenizer.save_pretrained(tmp_path)
    loaded = encoders.create_encoder("minilm", pretrained=str(tmp_path))
    a, b = loaded.encode(SENTENCES), source.encode(SENTENCES)
    assert torch.equal(a.mask, b.mask) and a.tokens.shape[-1] == 384
    torch.testing.assert_close(a.tokens, b.tokens, rtol=0, atol=0)
    torch.testing.assert_close(a.pooled, b.pooled, rtol=0, atol=0)
    # the sentence vector is the L2-normalised mean over real tokens, computed by hand here
    mask = b.mask.unsqueeze(-1).float()
    mean = (b.tokens * mask).sum(1) / mask.sum(1)
    torch.testing.assert_close(b.pooled, mean / mean.norm(dim=-1, keepdim=True))
    other = encoders.create_encoder("minilm", seed=4)
    assert other.fingerprint != source.fingerprint  # the fingerprint follows the weights


def test_without_the_extra_pretrained_names_it(monkeypatch):
    monkeypatch.setattr(minilm, "PACKAGE", "no_such_minilm_package")
    with pytest.raises(encoders.WeightsNotFoundError, match=r"dialmat\[pretrained\]"):
        encoders.create_encoder("minilm", pretrained=True)
    assert encoders.create_encoder("minilm").weights == "random"  # random weights still build


@pytest.mark.skipif(not HAS_EXTRA, reason="the 'pretrained' extra is not installed")
def test_the_packaged_weights_load_whole_and_rank_paraphrases_first():
    from safetensors.torch import load_file

    enc = encoders.create_encoder("minilm", pretrained=True)
    saved = load_file(str(minilm.packaged_folder() / "model.safetensors"))
    model_keys = set(enc.model.state_dict())
    assert {k for k in saved if k != "embeddings.position_ids"} <= model_keys  # every key used
    for key in model_keys & set(saved):
        assert torch.equal(enc.model.state_dict()[key], saved[key]), key
    pairs = [  # (a, paraphrase of a, unrelated to a)
        ("A man is playing a guitar.", "Someone plays the guitar.", "The stock fell today."),
        ("Pick up the blue key.", "Grab the blue key.", "It will rain tomorrow in Paris."),
        ("Go to the red ball.", "Walk over to the red ball.", "My cat sleeps all afternoon."),
        ("Open the yellow door.", "Please open the door that is yellow.", "Bananas are cheap."),
    ]
    cos = []
    for a, close, far in pairs:
        v = enc.encode([a, close, far]).pooled
        cos.append((float(v[0] @ v[1]), float(v[0] @ v[2])))
    assert min(c for c, _ in cos) > max(f for _, f in cos) + 0.2, cos


@pytest.mark.skipif(not HAS_EXTRA, reason="the 'pretrained' extra is not installed")
def test_the_sentence_vectors_are_sentence_transformers_own():
    """Second route: sentence-transformers (which the extra brings) on the same folder, a long
    input included (both cut it at the model's 256 tokens)."""
    st = pytest.importorskip("sentence_transformers")
    reference = st.SentenceTransformer(str(minilm.packaged_folder()), device="cpu")
    texts = ["Go to the red ball.", "then pick up the blue key " * 60, "Open the door."]
    ours = encoders.create_encoder("minilm", pretrained=True).encode(texts).pooled
    torch.testing.assert_close(ours, torch.from_numpy(reference.encode(texts)), atol=1e-5, rtol=0)


def test_a_folder_that_is_not_whole_bert_is_refused(tmp_path):
    deberta = encoders.create_encoder("tiny-deberta")
    deberta.model.save_pretrained(tmp_path / "deberta")
    deberta.tokenizer.save_pretrained(tmp_path / "deberta")
    with pytest.raises(encoders.WeightsNotFoundError, match="'deberta-v2' model, not BERT"):
        encoders.create_encoder("minilm", pretrained=str(tmp_path / "deberta"))
    from safetensors.torch import load_file, save_file

    bert = encoders.create_encoder("minilm")
    folder = tmp_path / "bert"
    bert.model.save_pretrained(folder)
    bert.tokenizer.save_pretrained(folder)
    weights = load_file(str(folder / "model.safetensors"))
    del weights["encoder.layer.5.output.dense.weight"]  # one weight short: it would stay random
    save_file(weights, str(folder / "model.safetensors"))
    with pytest.raises(encoders.WeightsNotFoundError, match="encoder.layer.5.output.dense.weight"):
        encoders.create_encoder("minilm", pretrained=str(folder))


@pytest.mark.slow
def test_without_the_extra_installed(tmp_path):
    """In a fresh interpreter where the extra's package cannot be found (as if not installed):
    random minilm builds, the pretrained one and the quick-pretrained preset stop at once
    naming the extra, and perf times the random weights under their own name."""
    code = f"""
import sys
sys.modules[{minilm.PACKAGE!r}] = None  # importlib then finds no such package
import encoders
from benchmarks.kinds.embodied.preflight import check_encoders
from benchmarks.config import resolve
from benchmarks.perf import encoders as perf
assert encoders.create_encoder("minilm").weights == "random"
for attempt in (
    lambda: encoders.create_encoder("minilm", pretrained=True),
    lambda: check_encoders([resolve("quick-pretrained", "dialmat")]),
):
    try:
        attempt()
    except encoders.WeightsNotFoundError as exc:
        assert "dialmat[pretrained]" in str(exc), exc
    else:
        raise AssertionError("no error without the extra")
rows = perf.run(items=8, batch_size=8, repeats=1, progress=False)["rows"]
assert [r["encoder"] for r in rows if "minilm" in r["encoder"]] == ["minilm (random)"], rows
print("ok")
"""
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=HANG_S
    )
    assert proc.returncode == 0 and proc.stdout.strip().endswith("ok"), proc.stderr
