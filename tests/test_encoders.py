"""Every registered encoder builds and encodes; weights load back through the user's path."""

import pytest
import torch

import encoders
from encoders.clip import build_clip

SENTENCES = ["go to the red ball", "pick up the blue key then open the yellow door", "stop"]


def frames(n=3, size=40, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (n, size, size, 3), generator=g, dtype=torch.uint8)


def encode(enc):
    return enc.encode(SENTENCES if enc.modality == "text" else frames())


@pytest.mark.parametrize("name", encoders.list_encoders())
def test_every_encoder_builds_encodes_and_is_deterministic(name):
    enc = encoders.create_encoder(name)
    assert enc.modality in encoders.MODALITIES
    assert not any(p.requires_grad for p in enc.parameters())  # frozen by default
    torch.nn.Sequential(enc).train()
    assert not enc.training  # and stays in eval mode inside a training parent
    out = encode(enc)
    n = len(SENTENCES) if enc.modality == "text" else 3
    assert out.pooled.shape == (n, enc.embed_dim)
    assert torch.isfinite(out.pooled).all()
    if enc.modality == "text":
        assert out.tokens.shape[:2] == out.mask.shape and out.tokens.shape[-1] == enc.embed_dim
        assert out.mask[:, 0].all() and not out.mask[2].all()  # "stop" is shorter than the rest
        assert out.mask.sum(1)[2] < out.mask.sum(1)[1]
    elif out.tokens is not None:
        assert out.tokens.shape[0] == n and out.tokens.shape[-1] == enc.grid_dim
    again = encoders.create_encoder(name)
    assert again.fingerprint == enc.fingerprint
    torch.testing.assert_close(encode(again).pooled, out.pooled, rtol=0, atol=0)


def test_the_fingerprint_follows_the_weights():
    a, b = (encoders.create_encoder("tiny-resnet", seed=s) for s in (0, 1))
    assert a.fingerprint != b.fingerprint
    c = encoders.create_encoder("tiny-resnet", image_size=32)  # preprocessing counts too
    assert c.fingerprint != a.fingerprint


@pytest.mark.parametrize("name", ["tiny-clip-text", "tiny-clip-image"])
def test_clip_weights_load_from_a_checkpoint_file(name, tmp_path):
    model, _, _ = build_clip("tiny", False, seed=7)
    path = tmp_path / "clip.pt"
    torch.save(model.state_dict(), path)
    loaded = encoders.create_encoder(name, pretrained=str(path))
    same = encoders.create_encoder(name, seed=7)
    other = encoders.create_encoder(name, seed=0)
    assert loaded.weights == str(path)
    torch.testing.assert_close(encode(loaded).pooled, encode(same).pooled, rtol=0, atol=0)
    assert not torch.allclose(encode(loaded).pooled, encode(other).pooled)


def test_resnet_weights_load_from_a_file(tmp_path):
    source = encoders.create_encoder("tiny-resnet", seed=5)
    path = tmp_path / "resnet.pt"
    torch.save(source.model.state_dict(), path)
    loaded = encoders.create_encoder("tiny-resnet", pretrained=str(path))
    torch.testing.assert_close(encode(loaded).pooled, encode(source).pooled, rtol=0, atol=0)
    assert loaded.fingerprint == source.fingerprint  # identical weights and preprocessing


def test_deberta_loads_from_a_saved_folder(tmp_path):
    source = encoders.create_encoder("tiny-deberta", seed=3)
    source.model.save_pretrained(tmp_path)
    source.tokenizer.save_pretrained(tmp_path)
    loaded = encoders.create_encoder("deberta", pretrained=str(tmp_path))
    a, b = encode(loaded), encode(source)
    assert torch.equal(a.mask, b.mask)
    torch.testing.assert_close(a.tokens, b.tokens, rtol=0, atol=0)


def test_missing_weights_say_what_was_looked_for():
    with pytest.raises(encoders.WeightsNotFoundError, match="'/nowhere/w.pt' does not exist"):
        encoders.create_encoder("tiny-resnet", pretrained="/nowhere/w.pt")
    with pytest.raises(
        encoders.WeightsNotFoundError, match="open_clip_model.safetensors.*Hugging Face cache"
    ):
        encoders.create_encoder("clip-image", pretrained="openai")
    with pytest.raises(
        encoders.WeightsNotFoundError, match="neither a checkpoint path nor an open_clip tag"
    ):
        encoders.create_encoder("clip-text", pretrained="no-such-tag")
    with pytest.raises(
        encoders.WeightsNotFoundError, match="resnet18.*model.safetensors.*huggingface-cli download"
    ):
        encoders.create_encoder("resnet", pretrained=True)
    with pytest.raises(
        encoders.WeightsNotFoundError,
        match="DeBERTa 'microsoft/deberta-v3-base' is not on this machine",
    ):
        encoders.create_encoder("deberta", pretrained=True)


def test_an_unknown_option_names_the_encoder_and_its_options():
    with pytest.raises(
        TypeError,
        match="'tiny-resnet' has no option 'colour'; its options: image_size, output_stride, seed",
    ):
        encoders.create_encoder("tiny-resnet", colour="red")


def test_image_encoders_reject_frames_of_the_wrong_kind():
    enc = encoders.create_encoder("tiny-resnet")
    with pytest.raises(
        ValueError, match=r"uint8 RGB frames of shape \(N, H, W, 3\), got torch.float32"
    ):
        enc.encode(torch.zeros(2, 8, 8, 3))
