"""The loader on a damaged dataset names the shard, also when the shard is read by a worker
process, and for truncated, missing and emptied shards and a broken manifest (the inline
bit-flip case is tests/test_dataset.py::test_corrupted_shard_is_named)."""

import shutil

import pytest

from care_jax.data import dataset as dataset_lib
from care_jax.data import loader as loader_lib
from test_dataset import _build


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    return _build(tmp_path_factory.mktemp("ds"), num=10)


def _copy(built, tmp_path):
    out = tmp_path / "ds"
    shutil.copytree(built, out)
    return out


def _loader(out, workers):
    return loader_lib.Loader(out, "train", batch_size=2, seed=0, workers=workers, shards_per_group=1, process_index=0,
                     process_count=1, num_epochs=1)


@pytest.mark.parametrize("damage,workers", [("truncate", 0), ("missing", 0), ("empty", 0), ("truncate", 1)])
def test_damaged_shard_is_named(built, tmp_path, damage, workers):
    out = _copy(built, tmp_path)
    shard = dataset_lib.shards(out, "train")[-1]["file"]  # the last one: earlier batches are fine
    if damage == "truncate":
        data = open(shard, "rb").read()
        open(shard, "wb").write(data[: len(data) // 3])
    elif damage == "missing":
        import os

        os.unlink(shard)
    else:
        open(shard, "wb").close()
    with _loader(out, workers) as ld, pytest.raises(dataset_lib.DatasetError, match=rf"shard {shard}"):
        for _ in ld:
            pass


@pytest.mark.parametrize("text,match", [("{broken", "not valid JSON"), ('{"format": "other/v9"}', "format")])
def test_broken_manifest_is_named(built, tmp_path, text, match):
    out = _copy(built, tmp_path)
    (out / dataset_lib.MANIFEST).write_text(text)
    with pytest.raises(dataset_lib.DatasetError, match=rf"dataset {out}.*{match}"):
        _loader(out, 0)
