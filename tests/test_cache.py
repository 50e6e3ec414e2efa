"""The feature cache: a hit runs nothing, a changed fingerprint rebuilds, damage is detected."""

import numpy as np
import pytest
import torch

import encoders
from encoders.cache import FeatureCache

SENTENCES = [f"go to the {c} ball then open the door" for c in ("red", "green", "blue")] + ["stop"]


def counting(enc, monkeypatch):
    calls = []
    original = enc.encode

    def encode(batch):
        calls.append(len(batch))
        return original(batch)

    monkeypatch.setattr(enc, "encode", encode)
    return calls


def test_a_hit_does_not_run_the_encoder_again(tmp_path, monkeypatch):
    enc = encoders.create_encoder("tiny-clip-text")
    calls = counting(enc, monkeypatch)
    cache = FeatureCache(tmp_path)
    first = cache.features(enc, SENTENCES, batch_size=3, progress=False)
    assert calls == [3, 1] and not first.hit
    second = cache.features(enc, SENTENCES, batch_size=3, progress=False)
    assert calls == [3, 1] and second.hit
    assert isinstance(second.tokens, np.memmap)
    # The stored features are the encoder's, padded across batches with the mask saying so.
    direct = enc.encode(SENTENCES)
    np.testing.assert_allclose(second.pooled, direct.pooled.numpy(), rtol=1e-6, atol=1e-6)
    length = direct.tokens.shape[1]
    np.testing.assert_array_equal(second.mask[:, :length], direct.mask.numpy())
    assert not second.mask[:, length:].any()


def test_a_changed_fingerprint_rebuilds(tmp_path):
    cache = FeatureCache(tmp_path)
    a = cache.features(
        encoders.create_encoder("tiny-resnet"),
        torch.zeros(2, 8, 8, 3, dtype=torch.uint8),
        progress=False,
    )
    b = cache.features(
        encoders.create_encoder("tiny-resnet", seed=1),
        torch.zeros(2, 8, 8, 3, dtype=torch.uint8),
        progress=False,
    )
    assert not b.hit and a.path != b.path
    c = cache.features(
        encoders.create_encoder("tiny-resnet"),
        torch.ones(2, 8, 8, 3, dtype=torch.uint8),
        progress=False,
    )
    assert not c.hit and c.path != a.path  # other data


@pytest.mark.parametrize("damage", ["corrupt", "truncate", "meta"])
def test_a_damaged_entry_is_rebuilt_with_a_warning(tmp_path, damage):
    enc = encoders.create_encoder("tiny-deberta")
    cache = FeatureCache(tmp_path)
    good = np.array(cache.features(enc, SENTENCES, progress=False).pooled)
    entry = cache.entry(enc, encoders.cache.data_fingerprint(SENTENCES))
    target = entry / "pooled.npy"
    raw = bytearray(target.read_bytes())
    if damage == "corrupt":
        raw[-5] ^= 0xFF
        target.write_bytes(bytes(raw))
    elif damage == "truncate":
        target.write_bytes(bytes(raw[:-12]))
    else:
        (entry / "meta.json").write_text("{not json")
    with pytest.warns(UserWarning, match="unusable"):
        again = cache.features(enc, SENTENCES, progress=False)
    assert not again.hit
    np.testing.assert_array_equal(again.pooled, good)


def test_a_leftover_temporary_folder_is_never_read(tmp_path):
    enc = encoders.create_encoder("tiny-resnet")
    cache = FeatureCache(tmp_path)
    data = torch.zeros(2, 8, 8, 3, dtype=torch.uint8)
    entry = cache.entry(enc, encoders.cache.data_fingerprint(data))
    (entry.parent / ".tmp-killed").mkdir(parents=True)  # what a killed writer leaves
    (entry.parent / ".tmp-killed" / "pooled.npy").write_bytes(b"half")
    out = cache.features(enc, data, progress=False)
    assert not out.hit and out.pooled.shape == (2, enc.embed_dim)


WRITE_UNDER_A_LIMIT = """
import errno, resource, sys
import encoders
from encoders.cache import FeatureCache
resource.setrlimit(resource.RLIMIT_FSIZE, (4096, 4096))  # each .npy larger: the kernel refuses
cache = FeatureCache(sys.argv[1])
try:
    cache.features(encoders.create_encoder("tiny-clip-text"), ["go to the ball"] * 64,
                   progress=False)
except OSError as exc:
    print(errno.errorcode.get(exc.errno), exc.filename)
"""


def test_a_refused_write_raises_the_oserror_that_names_its_cause_and_file(tmp_path):
    """A cache file the disk refuses (here the file-size limit, for real, in a child: the
    kernel answers EFBIG as a full disk answers ENOSPC): the OSError has its errno and file,
    which the CLI turns into one line, not numpy's errno-less "N requested and M written";
    nothing is left behind."""
    import signal
    import subprocess
    import sys

    proc = subprocess.run(
        [sys.executable, "-c", WRITE_UNDER_A_LIMIT, str(tmp_path)],
        capture_output=True, text=True, timeout=600,
        preexec_fn=lambda: signal.signal(signal.SIGXFSZ, signal.SIG_IGN),  # an error, not a kill
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    code, filename = proc.stdout.split()
    assert code == "EFBIG" and filename.endswith(".npy"), proc.stdout
    assert not [p for p in tmp_path.rglob("*") if p.is_file()]  # no entry, no temporary folder
