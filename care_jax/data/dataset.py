"""On-disk dataset format: compressed npz shards of ModelInputs samples plus a manifest.

Layout of a dataset directory:

    manifest.json               format, source, resolved config, counts, shards, scenario splits
    jobs/job-000012.json        one record per finished build job (its shards and checksums)
    train/job-000012.npz        shards; val/..., test/... likewise

A shard holds N samples: every ModelInputs field stacked to [N, ...] under its field name, plus
`scenario` [N] (index into the shard's scenario list, stored as `scenario_names`) and `t` [N]
(the world time index of the frame). Every file is written atomically (tmp file + os.replace),
so an interrupted build leaves only whole files; shards are verified by sha256.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from care_jax import datatypes

FORMAT = "care_jax.dataset/v1"
SPLITS = ("train", "val", "test")
FIELDS = tuple(f.name for f in dataclasses.fields(datatypes.ModelInputs))
MANIFEST = "manifest.json"


class DatasetError(ValueError):
    """A dataset directory or shard is missing, incomplete or corrupted."""


def sha256_file(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def atomic_write_bytes(path, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_json(path, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=1, sort_keys=True) + "\n").encode())


def write_shard(path, samples: dict[str, np.ndarray], scenario_names: list[str]) -> str:
    """Write one shard atomically; returns its sha256."""
    missing = set(FIELDS) - set(samples)
    if missing:
        raise ValueError(f"shard {path}: missing fields {sorted(missing)}")
    arrays = {k: np.asarray(v) for k, v in samples.items()}
    arrays["scenario_names"] = np.asarray(scenario_names, dtype=np.str_)
    data = npz_bytes(arrays)
    atomic_write_bytes(path, data)
    return hashlib.sha256(data).hexdigest()


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """A compressed .npz (readable by np.load) with fixed zip timestamps, so that equal arrays
    give byte-identical files and checksums (np.savez_compressed stamps the current time)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as z:
        for name in sorted(arrays):
            info = zipfile.ZipInfo(name + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            with z.open(info, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.ascontiguousarray(arrays[name]), allow_pickle=False)
    return buf.getvalue()


def read_shard(path, sha256: str | None = None, fields=FIELDS) -> dict[str, np.ndarray]:
    """Read a shard (verifying its checksum when given); raises DatasetError naming the shard."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise DatasetError(f"shard {path}: cannot read ({e})") from e
    if sha256 is not None and hashlib.sha256(data).hexdigest() != sha256:
        raise DatasetError(f"shard {path}: checksum mismatch (corrupted or modified file)")
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            out = {k: z[k] for k in fields}
            for k in ("scenario", "t"):
                if k in z:
                    out[k] = z[k]
    except Exception as e:  # zip / zlib / missing-key errors
        raise DatasetError(f"shard {path}: unreadable ({type(e).__name__}: {e})") from e
    return out


def load_manifest(path) -> dict:
    path = Path(path)
    mf = path / MANIFEST if path.is_dir() else path
    if not mf.exists():
        raise DatasetError(f"dataset {path}: no {MANIFEST} (not a dataset, or its build did not finish)")
    try:
        m = json.loads(mf.read_text())
    except json.JSONDecodeError as e:
        raise DatasetError(f"dataset {path}: {MANIFEST} is not valid JSON ({e})") from e
    if m.get("format") != FORMAT:
        raise DatasetError(f"dataset {path}: format {m.get('format')!r}, expected {FORMAT!r}")
    return m


def shards(path, split: str) -> list[dict]:
    """Shard records {file (absolute), split, num_samples, sha256} of one split."""
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; expected one of {SPLITS}")
    root = Path(path)
    m = load_manifest(root)
    return [dict(s, file=str(root / s["file"])) for s in m["shards"] if s["split"] == split]


def to_inputs(batch: dict[str, np.ndarray]) -> datatypes.ModelInputs:
    return datatypes.ModelInputs(**{k: batch[k] for k in FIELDS})
