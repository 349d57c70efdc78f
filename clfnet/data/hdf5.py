"""HDF5 export and import of a dataset (``clfnet export-hdf5``, ``clfnet import-hdf5``): the same
arrays, dtypes and values in one file, the zarr attributes kept as JSON, so a store round-trips."""

from __future__ import annotations

import json
import os
from pathlib import Path

from clfnet.data import store as store_mod


def export_hdf5(path: str | os.PathLike, out: str | os.PathLike, chunk: int = 1024) -> None:
    """Write the dataset to one HDF5 file: same array names, dtypes and values; attributes as JSON."""
    import h5py

    group = store_mod.open_store(path)
    out = Path(out)
    if out.exists():
        raise ValueError(f"{out} exists; clfnet export-hdf5 never overwrites a file")
    tmp = out.with_name(f".{out.name}.partial")
    with h5py.File(tmp, "w") as h5:
        h5.attrs["zarr_attrs"] = json.dumps(group.attrs.asdict(), sort_keys=True)
        for name in store_mod.SCHEMA:
            arr = group[name]
            dset = h5.create_dataset(
                name,
                shape=arr.shape,
                dtype=arr.dtype,
                chunks=(1, *arr.shape[1:]) if arr.ndim > 2 else None,
                compression="gzip",
                compression_opts=4,
            )
            dset.attrs["zarr_attrs"] = json.dumps(arr.attrs.asdict(), sort_keys=True)
            for s in range(0, arr.shape[0], chunk):
                dset[s : s + chunk] = arr[s : s + chunk]
    os.replace(tmp, out)


def import_hdf5(source: str | os.PathLike, path: str | os.PathLike, chunk: int = 1024) -> None:
    """Rebuild a zarr dataset from an HDF5 export (the inverse of :func:`export_hdf5`)."""
    import h5py

    from clfnet.data.config import DatasetConfig

    source, path = Path(source), Path(path)
    if not source.exists():
        raise ValueError(f"no HDF5 file at {source}")
    if path.exists():
        raise ValueError(f"{path} exists; clfnet import-hdf5 never overwrites a dataset")
    with h5py.File(source, "r") as h5:
        if "zarr_attrs" not in h5.attrs:
            raise ValueError(f"{source} is not a clfnet HDF5 export (no zarr_attrs attribute)")
        attrs = json.loads(h5.attrs["zarr_attrs"])
        if attrs.get("schema_version") != store_mod.SCHEMA_VERSION:
            raise ValueError(
                f"{source} has schema version {attrs.get('schema_version')}, not {store_mod.SCHEMA_VERSION}"
            )
        config = DatasetConfig.from_dict(attrs["config"])
        group = store_mod.create(path, config)
        group.attrs.update(attrs)  # keep the original creation time and versions
        with store_mod.writing():
            for name in store_mod.SCHEMA:
                dset = h5[name]
                for s in range(0, dset.shape[0], chunk):
                    group[name][s : s + chunk] = dset[s : s + chunk]
