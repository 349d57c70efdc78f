"""Serving a zarr dataset to Lightning: a lazily opened Dataset and the DataModule around it.

The store is opened inside each DataLoader worker on first use (never shared across
processes). The small per-sample arrays (labels, joints, diagnostics) are read once into
memory per process; images are read per sample, one inner chunk each. Augmentation happens on
the training device, batched, in ``on_after_batch_transfer`` (see ``clfnet.data.augment``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import lightning.pytorch as pl
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from clfnet.data import store as store_mod
from clfnet.data.augment import AugmentConfig, prepare_images
from clfnet.data.randomize import COLUMNS
from clfnet.sim.scene import views_of

#: Arrays every batch carries, besides the images (name in the store -> key in the batch).
LABELS = {
    "joints": "joints",
    "clf": "V",
    "clf_grad": "dV",
    "target": "target",
    "margin": "margin",
    "visibility": "visibility",
    "present": "present",
    "cubes": "cubes",
}
#: The columns of a randomised store's ``randomization`` that a batch carries as ``rig (B, 7)``,
#: float64: how far the rendered cameras were from the calibrated ones (``model.seen_cameras``).
#: A store without the array gives batches without the key.
RIG = (
    *("camera_axis_x", "camera_axis_y", "camera_axis_z", "camera_deg"),
    *("camera_shift_x_mm", "camera_shift_y_mm", "camera_shift_z_mm"),
)


class ClfDataset(Dataset):
    """Samples ``indices`` of the store at ``path``; ``views`` is ("left", "right") or ("left",)."""

    def __init__(self, path: str | os.PathLike, indices: np.ndarray, views: tuple[str, ...], in_memory=False):
        self.path, self.indices, self.views = str(path), np.asarray(indices, dtype=np.int64), views
        self.in_memory = in_memory  # read every image once (small stores: overfit runs, tests)
        self._images = None
        self._labels = None
        self._pid = None

    def _open(self):
        if self._labels is None or self._pid != os.getpid():  # a fresh handle in every worker
            group = store_mod.open_store(self.path)
            self._labels = {
                key: store_mod.read(group[name], slice(None), self.path) for name, key in LABELS.items()
            }
            if "randomization" in group:
                draws = store_mod.read(group["randomization"], slice(None), self.path)
                self._labels["rig"] = draws[:, [COLUMNS.index(c) for c in RIG]].astype(np.float64)
            self._images = {
                v: store_mod.read(group[v], slice(None), self.path) if self.in_memory else group[v]
                for v in self.views
            }
            self._pid = os.getpid()
        return self._images

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> dict:
        images = self._open()
        index = int(self.indices[i])
        if self.views:
            # numpy arrays in memory, else the zarr arrays opened once per worker (decoded here)
            views = [
                images[v][index] if self.in_memory else store_mod.read(images[v], index, self.path)
                for v in self.views
            ]
            pixels = torch.from_numpy(np.stack(views))
        else:  # true-state perception: no image is read
            pixels = torch.zeros(0, dtype=torch.uint8)
        item = {"index": index, "images": pixels}
        for key, values in self._labels.items():
            item[key] = torch.as_tensor(np.asarray(values[index]))
        for key in ("V", "dV", "margin"):  # labels in float32; joints and cube poses stay float64 (exact FK)
            item[key] = item[key].float()
        return item


@dataclass
class DataConfig:
    path: str = "data/default.zarr"
    val_path: str | None = None  # a separate validation store; else the last val_fraction of `path`
    val_fraction: float = 1 / 15  # the thesis: 10,000 of 150,000
    limit_train: int | None = None  # use only the first N training samples (overfit runs)
    mode: str = "stereo"
    perception: str = "images"  # images | true_state (the cube poses instead; no image is read)
    batch_size: int = 64
    num_workers: int = 2
    augment: bool = True
    in_memory: bool = False  # load all images into memory once per worker (for small stores)
    augment_config: AugmentConfig = field(default_factory=AugmentConfig)


def split_indices(done: np.ndarray, val_fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """Train and validation indices by sample index: the last ``val_fraction`` are validation."""
    n = len(done)
    cut = n - int(round(n * val_fraction))
    indices = np.arange(n)
    return indices[:cut][done[:cut]], indices[cut:][done[cut:]]


class ClfDataModule(pl.LightningDataModule):
    """The config's values are checked when it is made; the stores are opened, checked and
    fingerprinted in :meth:`setup` (Lightning calls it; a fit calls it first, so that a bad store
    is refused before anything is written). ``validation=False``: a run without validation (the
    overfit check), whose validation split may be empty."""

    def __init__(self, config: DataConfig, validation: bool = True):
        super().__init__()
        if not 0 <= config.val_fraction < 1:
            raise ValueError(f"val_fraction must be in [0, 1), got {config.val_fraction}")
        self.config, self.validation = config, validation
        self.views = views_of(config.mode)
        if config.perception == "true_state":
            self.views = ()
        self.dataset_config = None  # set by setup

    def setup(self, stage: str | None = None) -> None:
        """Open and check the stores (once): their dataset config, fingerprint and digest, and the splits."""
        if self.dataset_config is not None:
            return
        config = self.config
        group = store_mod.open_store(config.path)  # checks schema now, in the main process
        self.fingerprint = store_mod.fingerprint(group)
        self.digest = store_mod.digest(group)  # the training store's version (its MLflow dataset digest)
        done = group["done"][:]
        if config.val_path is not None:
            val_group = store_mod.open_store(config.val_path)
            self.train_indices = np.flatnonzero(done)
            self.val_indices = np.flatnonzero(val_group["done"][:])
            self.val_fingerprint = store_mod.fingerprint(val_group)
        else:
            self.train_indices, self.val_indices = split_indices(done, config.val_fraction)
            self.val_fingerprint = self.fingerprint
        if config.limit_train is not None:
            self.train_indices = self.train_indices[: config.limit_train]
        if len(self.train_indices) == 0:
            raise ValueError(
                f"the training split of {config.path} is empty (done samples: {int(done.sum())})"
            )
        if self.validation and len(self.val_indices) == 0:
            raise ValueError("the validation split is empty: raise val_fraction or give val_path")
        self.dataset_config = store_mod.config_of(group)

    def train_dataloader(self):
        ds = ClfDataset(self.config.path, self.train_indices, self.views, self.config.in_memory)
        return self._loader(ds, shuffle=True)

    def val_dataloader(self):
        ds = ClfDataset(
            self.config.val_path or self.config.path, self.val_indices, self.views, self.config.in_memory
        )
        return self._loader(ds, shuffle=False)

    def _loader(self, ds, shuffle):
        workers = self.config.num_workers
        return DataLoader(
            ds,
            batch_size=self.config.batch_size,
            shuffle=shuffle,
            num_workers=workers,
            persistent_workers=workers > 0,
            pin_memory=torch.cuda.is_available(),
            drop_last=False,
        )

    def on_after_batch_transfer(self, batch, dataloader_idx):
        if not self.views:
            return batch
        train = self.trainer is not None and self.trainer.training and self.config.augment
        batch["images"] = prepare_images(batch["images"], self.config.augment_config, train=train)
        return batch
