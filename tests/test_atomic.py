"""What this project writes is whole or absent, and has the mode the user's umask asks for."""

import os
import stat

import pytest

from benchmarks.tasks.dialgrid.config import DialGridConfig, SplitSpec
from benchmarks.tasks.dialgrid.generate import generate
from encoders import create_encoder
from encoders.cache import FeatureCache
from mat.shared.atomic import atomic_dir, atomic_write_json, atomic_write_text, temp_dir


@pytest.fixture
def umask_027():
    old = os.umask(0o027)  # group may read, others nothing: unlike tempfile's 0600 / 0700
    yield
    os.umask(old)


def modes(root):
    """path relative to root -> its permission bits, for every file and folder under root."""
    return {
        str(p.relative_to(root)): stat.S_IMODE(p.stat().st_mode)
        for p in sorted(root.rglob("*"))
        if not p.name.startswith(".")  # the temporary files a failed write would leave
    }


def test_atomic_writes_follow_the_umask(tmp_path, umask_027):
    assert stat.S_IMODE(atomic_write_text(tmp_path / "a.txt", "x").stat().st_mode) == 0o640
    assert stat.S_IMODE(atomic_write_json(tmp_path / "b.json", {}).stat().st_mode) == 0o640
    assert stat.S_IMODE(temp_dir(tmp_path, ".t-").stat().st_mode) == 0o750
    os.umask(0o002)  # read per call: a umask changed later is honoured
    assert stat.S_IMODE(atomic_write_text(tmp_path / "c.txt", "x").stat().st_mode) == 0o664


def test_a_dataset_and_the_feature_cache_are_readable_by_the_group(tmp_path, umask_027):
    cfg = DialGridConfig(splits=(SplitSpec("train", ("GoToLocal",), 1, 0),))
    generate(cfg, tmp_path / "data", jobs=1, progress=False)
    FeatureCache(tmp_path / "cache").features(
        create_encoder("tiny-clip-text"), ["go to the ball"], progress=False
    )
    found = modes(tmp_path)
    assert {m for p, m in found.items() if (tmp_path / p).is_dir()} == {0o750}
    assert {m for p, m in found.items() if (tmp_path / p).is_file()} == {0o640}
    # what was checked: the trajectory's folder and files, the manifest, the cache's entry
    assert any(p.endswith("frames.npz") for p in found) and "data/dataset.json" in found
    assert any(p.endswith("meta.json") for p in found)


def test_atomic_write_leaves_the_old_file_on_failure(tmp_path):
    path = atomic_write_text(tmp_path / "a.txt", "old")
    with pytest.raises(TypeError):
        atomic_write_text(path, 123)  # fails while writing
    assert path.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["a.txt"]  # no temporary file left behind


def test_an_atomic_folder_appears_whole_or_not_at_all(tmp_path):
    with pytest.raises(RuntimeError), atomic_dir(tmp_path / "entry") as tmp:
        (tmp / "a.npy").write_bytes(b"half")
        raise RuntimeError("killed midway")
    assert list(tmp_path.iterdir()) == []  # neither the folder nor its temporary one
    with atomic_dir(tmp_path / "entry") as tmp:
        (tmp / "a.npy").write_bytes(b"whole")
    assert [p.name for p in tmp_path.iterdir()] == ["entry"]
    assert (tmp_path / "entry" / "a.npy").read_bytes() == b"whole"


def test_an_atomic_folder_another_writer_finished_first_is_kept_only_when_asked(tmp_path):
    (tmp_path / "entry").mkdir()
    (tmp_path / "entry" / "theirs").write_text("first")
    with atomic_dir(tmp_path / "entry", keep_existing=True) as tmp:
        (tmp / "ours").write_text("second")
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["entry", "theirs"]
    with pytest.raises(OSError), atomic_dir(tmp_path / "entry") as tmp:
        (tmp / "ours").write_text("second")  # a folder with files is not replaced
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["entry", "theirs"]
