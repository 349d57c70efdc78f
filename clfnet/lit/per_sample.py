"""Per-sample validation tables, a Lightning callback: every validation epoch's table of every
validation sample, its loss percentiles, and the indices of its worst samples.

The module's ``validation_step`` returns each batch's rows (``ClfLitModule``); this callback
collects them, gathers them from every rank under DDP (de-duplicated by sample index: the
distributed sampler repeats samples to even out the ranks), logs ``val/loss_p50``, ``_p95`` and
``_max``, and writes ``per_sample/epoch_NNN.parquet`` (with MLflow's table format beside it, which
the UI sorts and filters, ``per_sample/epoch_NNN.json``) and ``per_sample/worst_epoch_NNN.json``
into the MLflow run, or into ``<run folder>/per_sample/`` where the fit has no MLflow logger.
The run's tag ``worst_val_samples`` lists the worst indices.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import lightning.pytorch as pl
import numpy as np
import torch

from clfnet.sim.scene import CAMERAS, CUBE_NAMES
from clfnet.tracking import log_table


class PerSampleTables(pl.Callback):
    """``top_k``: how many of the worst samples each epoch's ``worst_epoch_NNN.json`` names."""

    def __init__(self, top_k: int):
        self.top_k = top_k
        self.rows: list[dict] = []

    def on_validation_epoch_start(self, trainer, module):
        self.rows.clear()

    def on_validation_batch_end(self, trainer, module, outputs, batch, batch_idx, dataloader_idx=0):
        self.rows.append(outputs)

    def on_validation_epoch_end(self, trainer, module):
        if not self.rows:
            return
        rows = gather_rows(module, self.rows)
        self.rows.clear()
        if trainer.sanity_checking:
            return
        loss = rows["loss"]
        percentiles = {
            "val/loss_p50": float(np.percentile(loss, 50)),
            "val/loss_p95": float(np.percentile(loss, 95)),
            "val/loss_max": float(loss.max()),
        }
        module.log_dict(percentiles, rank_zero_only=True)
        if trainer.is_global_zero:
            table = per_sample_table(rows, trainer.current_epoch)
            self._write(trainer, table)

    def _write(self, trainer, table) -> None:
        from lightning.pytorch.loggers import MLFlowLogger

        epoch = int(table["epoch"].iloc[0])
        worst = table.nlargest(self.top_k, "loss")[["index", "loss", "margin", "target_visibility"]]
        worst_json = {"epoch": epoch, "worst": worst.to_dict(orient="records")}
        logger = trainer.logger
        with tempfile.TemporaryDirectory() as tmp:
            paths = (Path(tmp) / f"epoch_{epoch:03d}.parquet", Path(tmp) / f"worst_epoch_{epoch:03d}.json")
            table.to_parquet(paths[0], index=False)
            paths[1].write_text(json.dumps(worst_json, indent=1))
            if isinstance(logger, MLFlowLogger):
                client, run_id = logger.experiment, logger.run_id
                for path in paths:
                    client.log_artifact(run_id, str(path), artifact_path="per_sample")
                log_table(client, run_id, table, f"per_sample/epoch_{epoch:03d}.json")
                client.set_tag(run_id, "worst_val_samples", ",".join(str(int(i)) for i in worst["index"]))
            else:
                out = Path(trainer.default_root_dir) / "per_sample"
                out.mkdir(parents=True, exist_ok=True)
                for path in paths:
                    (out / path.name).write_bytes(path.read_bytes())


def gather_rows(module: pl.LightningModule, batches: list[dict]) -> dict[str, np.ndarray]:
    """The epoch's rows of every rank as numpy arrays, each sample index once."""
    rows = {k: torch.cat([r[k] for r in batches]) for k in batches[0]}
    if module.trainer.world_size > 1:
        n = torch.tensor([len(rows["index"])], device=module.device)
        sizes = module.all_gather(n).flatten().tolist()
        top = max(sizes)
        gathered = {}
        for k, v in rows.items():
            pad = torch.zeros((top - len(v), *v.shape[1:]), dtype=v.dtype, device=v.device)
            full = module.all_gather(torch.cat([v, pad]))  # (world, top, ...)
            gathered[k] = torch.cat([full[r, : sizes[r]] for r in range(len(sizes))])
        rows = gathered
    rows = {k: v.float().cpu().numpy() if v.is_floating_point() else v.cpu().numpy() for k, v in rows.items()}
    _, first = np.unique(rows["index"], return_index=True)
    return {k: v[first] for k, v in rows.items()}


def per_sample_table(rows: dict[str, np.ndarray], epoch: int):
    """The epoch's table: a row per sample, its visibility spread over ``vis_<cube>_<camera>``
    columns and the target's worst view (``target_visibility``)."""
    import pandas as pd

    rows = dict(rows)
    vis = rows.pop("visibility")
    table = pd.DataFrame(rows)
    for j, cube in enumerate(CUBE_NAMES):
        for m, cam in enumerate(CAMERAS):
            table[f"vis_{cube}_{cam}"] = vis[:, 2 * j + m]
    table["target_visibility"] = vis.reshape(-1, 3, 2)[np.arange(len(table)), table["target"]].min(1)
    table.insert(0, "epoch", epoch)
    return table
