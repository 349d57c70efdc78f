"""The zarr v3 dataset store: a versioned schema, created atomically, opened with checks.

Layout: one zarr group; one array per field of :data:`SCHEMA`, all indexed by sample along
axis 0. The samples are cut into *blocks* (``attrs['block_size']`` samples): a block is the
unit of work of the generator and one file per array (images: one shard per block with one
inner chunk per image, so a random read decodes a single image). Chunk keys are flat
(``0.0.0.0``), not nested folders.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zarr
from zarr.codecs import ZstdCodec

import clfnet
from clfnet import migrations
from clfnet.config import differences, flatten, relative_to_cwd
from clfnet.data.config import DatasetConfig
from clfnet.data.randomize import COLUMNS
from clfnet.sim.scene import camera_poses

SCHEMA_VERSION = 2  # 2: labels with the approach-axis scale (config.approach_scale)
FORMAT_NAME = "clfnet-stereo-clf"


class StoreError(ValueError):
    """A dataset path that cannot be used as asked (missing, another schema or config)."""


@dataclass(frozen=True)
class Field:
    dtype: str
    shape: str  # per-sample shape, symbolic: H, W from the camera config
    meaning: str
    units: str
    frame: str = ""

    def per_sample(self, config: DatasetConfig) -> tuple[int, ...]:
        cam = config.sim.camera
        dims = {"H": cam.height, "W": cam.width}
        return tuple(dims[d] if d in dims else int(d) for d in self.shape.split()) if self.shape else ()


#: The dataset schema (version 2). Infinity appears only where stated; NaN never.
SCHEMA: dict[str, Field] = {
    "left": Field("uint8", "H W 3", "left camera image, RGB", "", "left camera"),
    "right": Field("uint8", "H W 3", "right camera image, RGB, same instant", "", "right camera"),
    "joints": Field("float64", "6", "UR5 joint angles theta_1..theta_6", "rad"),
    "cubes": Field(
        "float64",
        "3 7",
        "cube poses (red, green, blue): x, y, z, qx, qy, qz, qw; absent cubes parked at z = -10",
        "m",
        "world",
    ),
    "present": Field("bool", "3", "cube is on the table (a target)", ""),
    "clf": Field("float64", "", "compound cLf V = min_j V_j", "1"),
    "clf_grad": Field("float64", "6", "exact dV/dtheta of the minimising cube", "1/rad"),
    "clf_per_target": Field("float64", "3", "V_j per cube (best of its 4 grasp frames); +inf if absent", "1"),
    "target": Field("int8", "", "index of the minimising cube", ""),
    "margin": Field("float64", "", "second smallest V_j minus V; +inf with one present cube", "1"),
    "visibility": Field("float32", "3 2", "fraction of each cube's silhouette seen in (left, right)", "1"),
    "descriptors": Field(
        "float32", "7 72", "Siamese joint descriptors at the dataset's dtheta", "m, 1", "world"
    ),
    "anchor": Field("int8", "", "cube the tool pose was sampled around", ""),
    "attempts": Field("int32", "", "tool poses drawn for this sample, the accepted one included", ""),
    "rejected_ik": Field("int32", "", "of those, rejected as out of reach", ""),
    "rejected_collision": Field("int32", "", "of those, rejected for a collision", ""),
    "done": Field("bool", "", "sample written and complete", ""),
}
IMAGE_FIELDS = ("left", "right")
#: Arrays only some stores have: ``randomization`` where ``config.randomize`` is on, ``blocks``
#: where ``config.off_plane`` is.
OPTIONAL: dict[str, Field] = {
    "randomization": Field(
        "float64",
        str(len(COLUMNS)),
        "the sample's domain-randomisation draws, columns in attrs['columns'] (clfnet.data.randomize)",
        "deg, mm, 1",
        "world",
    ),
    "blocks": Field(
        "float64",
        "3 2",
        "per cube, the block it stands on: height (0: none) and yaw (clfnet.data.offplane)",
        "m, rad",
        "world",
    ),
}


def fields_of(config: DatasetConfig) -> dict[str, Field]:
    """The arrays a store of ``config`` has: the schema's, and the optional ones it uses."""
    used = {"randomization": config.randomize.on, "blocks": config.off_plane.on}
    return {**SCHEMA, **{name: f for name, f in OPTIONAL.items() if used[name]}}


def arrays_in(group: zarr.Group) -> list[str]:
    """The names of the arrays this store has (the schema's, then its optional ones)."""
    return [*SCHEMA, *(name for name in OPTIONAL if name in group)]


def _create_arrays(group: zarr.Group, config: DatasetConfig) -> None:
    n, block = config.samples, config.block
    flat_keys = {"name": "v2", "separator": "."}
    for name, f in fields_of(config).items():
        per = f.per_sample(config)
        attrs = {"meaning": f.meaning, "units": f.units, "frame": f.frame}
        if name == "randomization":
            attrs["columns"] = list(COLUMNS)
        if name in IMAGE_FIELDS:
            group.create_array(
                name,
                shape=(n, *per),
                dtype=f.dtype,
                chunks=(1, *per),
                shards=(block, *per),
                compressors=ZstdCodec(level=3),
                fill_value=0,
                chunk_key_encoding=flat_keys,
                attributes=attrs,
            )
        else:
            fill = False if f.dtype == "bool" else 0
            group.create_array(
                name,
                shape=(n, *per),
                dtype=f.dtype,
                chunks=(block, *per),
                compressors=ZstdCodec(level=3),
                fill_value=fill,
                chunk_key_encoding=flat_keys,
                attributes=attrs,
            )


def create(path: str | os.PathLike, config: DatasetConfig) -> zarr.Group:
    """Create an empty store for ``config`` at ``path`` (which must not exist).

    The group is built beside ``path`` and renamed into place, so a crash never leaves a
    half-made store, and two processes creating the same store (shards of one job on shared
    storage) cannot both win: the loser opens the winner's store and checks its config.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.creating-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    group = zarr.open_group(tmp, mode="w-", zarr_format=3)
    group.attrs.update(
        {
            "format": FORMAT_NAME,
            "schema_version": SCHEMA_VERSION,
            "config": config.to_dict(),
            "config_hash": config.fingerprint(),
            "block_size": config.block,
            "clfnet_version": clfnet.__version__,
            "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
            "camera": camera_attrs(config),
            "fields": {
                k: {"dtype": f.dtype, "shape": f.shape, "units": f.units}
                for k, f in fields_of(config).items()
            },
            "every_chunk_written": True,  # see writing(): a missing chunk file is a lost one
        }
    )
    _create_arrays(group, config)
    try:
        os.rename(tmp, path)
    except OSError:
        shutil.rmtree(tmp, ignore_errors=True)
        if not path.exists():
            raise
    return open_store(path, mode="r+", expect=config)


def camera_attrs(config: DatasetConfig) -> dict:
    poses = camera_poses(config.sim.scene, config.sim.camera)
    return {
        "intrinsics": config.sim.camera.intrinsics().tolist(),
        "world_from_left": poses["left"].tolist(),
        "world_from_right": poses["right"].tolist(),
        "convention": "camera x right, y down, z forward; pixel (0, 0) is the top-left corner",
    }


def open_store(
    path: str | os.PathLike,
    mode: str = "r",
    expect: DatasetConfig | None = None,
    check_chunks: bool | None = None,
) -> zarr.Group:
    """Open a dataset, checking that it is one and of this schema (and of ``expect``'s config).

    A reader (``mode="r"``, or ``check_chunks``) is also refused a store that has lost a chunk file
    of a finished block: zarr would read the fill value, zeros, in its place."""
    path = Path(path)
    if not path.exists():
        raise StoreError(f"no dataset at {relative_to_cwd(path)}: the path does not exist")
    try:
        group = zarr.open_group(path, mode=mode, zarr_format=3)
    except Exception as err:  # zarr raises several kinds for a folder that is not a group
        raise StoreError(f"{path} is not a zarr v3 dataset ({type(err).__name__}: {err})") from None
    attrs = group.attrs.asdict()
    if attrs.get("format") != FORMAT_NAME:
        raise StoreError(f"{path} is a zarr group but not a clfnet dataset (no format '{FORMAT_NAME}')")
    version = attrs.get("schema_version")
    if version != SCHEMA_VERSION:
        raise StoreError(
            f"{path} has schema version {version}; this clfnet reads version {SCHEMA_VERSION}. "
            "Regenerate it, or use the clfnet release that wrote it."
        )
    missing = [k for k in SCHEMA if k not in group]
    if missing:
        raise StoreError(f"{path} lacks the array(s) {', '.join(missing)} of schema {SCHEMA_VERSION}")
    if expect is not None and attrs.get("config_hash") != expect.fingerprint():
        stored = DatasetConfig.from_dict(attrs["config"]).to_dict()
        diff = _diff(stored, expect.to_dict())
        raise StoreError(
            f"{path} was made with another config ({diff}); resume with the same settings, or pick a new --out"
        )
    if check_chunks if check_chunks is not None else mode == "r":
        damage = verify(group, path)
        if damage:
            raise StoreError(
                f"{path} has lost {len(damage)} chunk file(s) of finished blocks (first: {damage[0]}); "
                f"`clfnet verify {path}` lists them, `clfnet generate` with the same settings regenerates them"
            )
    return group


def writing():
    """The context in which clfnet writes a store: every chunk is written, even one that holds only
    the fill value, so that a missing chunk file always means a lost one."""
    return zarr.config.set({"array.write_empty_chunks": True})


@dataclass(frozen=True)
class Damage:
    """A chunk file of a finished block that is missing or cannot be decoded."""

    block: int
    array: str
    file: Path
    problem: str  # "missing", or "undecodable (the decoder's message)"

    def __str__(self) -> str:
        return f"block {self.block}: {self.array}/{self.file.name} {self.problem}"


def verify(group: zarr.Group, path: str | os.PathLike, full: bool = False, blocks=None) -> list[Damage]:
    """The chunk files of finished blocks (those with a sample marked done) that are missing and,
    with ``full``, those that do not decode (every block is read: slow on a large store). A lost
    ``done`` chunk reads as "not done": that block is regenerated like an unfinished one. ``blocks``
    limits the check (a shard's)."""
    path = Path(path)
    size = int(group.attrs["block_size"])
    done = group["done"][:]
    finished = [
        b
        for b in (range(-(-len(done) // size)) if blocks is None else blocks)
        if done[b * size : (b + 1) * size].any()
    ]
    damage = []
    every = group.attrs.get("every_chunk_written", False)
    for name in arrays_in(group):
        if name in migrations.MAY_BE_FILL and not every:  # a store from before every chunk was written
            continue
        array = group[name]
        for b in finished:
            file = path / name / array.metadata.encode_chunk_key((b,) + (0,) * (array.ndim - 1))
            if not file.is_file():
                damage.append(Damage(b, name, file, "missing"))
            elif full:
                try:
                    array[b * size : (b + 1) * size]
                except Exception as err:  # zstd and zarr raise several kinds
                    damage.append(Damage(b, name, file, f"undecodable ({type(err).__name__}: {err})"))
    return sorted(damage, key=lambda d: (d.block, d.array))


def mark_unfinished(group: zarr.Group, blocks) -> None:
    """Mark every sample of ``blocks`` not done, so that ``clfnet generate`` makes them again
    (a sample is a pure function of the seed and its index: the same values come back)."""
    size = int(group.attrs["block_size"])
    with writing():
        for b in sorted(set(blocks)):
            group["done"][b * size : (b + 1) * size] = False


def read(array: zarr.Array, selection, path: str | os.PathLike = ""):
    """``array[selection]``; a chunk that does not decode is one StoreError naming the array."""
    try:
        return array[selection]
    except Exception as err:
        raise StoreError(
            f"{path or 'the dataset'}: {array.basename} does not decode ({type(err).__name__}: {err}); "
            f"`clfnet verify --full {path}` names the damaged blocks"
        ) from None


def config_of(group: zarr.Group) -> DatasetConfig:
    return DatasetConfig.from_dict(group.attrs["config"])


def fingerprint(group: zarr.Group) -> dict:
    """What identifies a dataset in a run record: schema, config hash, samples, completed samples."""
    return {
        "schema_version": group.attrs["schema_version"],
        "config_hash": group.attrs["config_hash"],
        "samples": int(group["done"].shape[0]),
        "done": int(np.count_nonzero(group["done"][:])),
    }


def digest(group: zarr.Group) -> str:
    """The store's version in 10 hex digits: a hash of its fingerprint and of which samples are
    done, so it changes whenever the data does (a resumed generation, a repaired block)."""
    done = np.packbits(group["done"][:].astype(bool)).tobytes()
    key = json.dumps(fingerprint(group), sort_keys=True).encode()
    return hashlib.sha256(key + done).hexdigest()[:10]


def _diff(stored: dict, asked: dict) -> str:
    """What differs between a stored config and the one asked for, key by key."""
    a, b = flatten(stored), flatten(asked)
    return "; ".join(f"{k}: stored {a.get(k)!r}, asked {b.get(k)!r}" for k in differences(stored, asked))
