"""Every format shim in one place: what clfnet's own earlier versions wrote, upgraded to what it
writes now. Each migration is named, and dated by the format it reads; every loader goes
through these (checkpoints: :func:`clfnet.lit.checkpoints.load_module`, hence the controllers,
``viewbins`` and ``compare``; episode logs: ``clfnet.control.outputs``; run names:
``TrainConfig.fingerprint``). Nothing here imports the rest of clfnet: it works on plain data.

A new key, a renamed weight or a changed meaning gets its entry here, with the value that every
file written before it means, and a test in ``tests/test_migrations.py``.
"""

from __future__ import annotations

import copy

# --- checkpoints: the ClfLitModule's hyperparameters -------------------------------------------
#: Hyperparameters a checkpoint may lack, with what every checkpoint written before them was
#: trained with (not today's default): (key, value, the format that lacks it).
CHECKPOINT_KEYS_ADDED = (
    ("plateau_monitor", "val/loss", "before 2026-12-13 (6e665b6)"),
    ("channels_last", True, "before 2026-12-13 (6e665b6)"),
    ("image_size", 224, "before 2026-12-13 (a78c0a4): the thesis's input"),
    ("dataset", None, "before 2026-12-13 (a78c0a4): the default scene"),
    ("head", "thesis", "before the grasp head, 2026-12-14 (dc07d96)"),
    ("pool", "avg", "before the pooling option, 2026-12-14 (dc07d96)"),
    ("perception", "images", "before the true-state ablation, 2026-12-14 (dc07d96)"),
    ("pose_weight", 1.0, "before 2026-12-14 (dc07d96)"),
    ("trunk_size", None, "before 2026-12-14 (8540792)"),
    ("yaw_clf_gradient", False, "before 2026-12-14 (d488490)"),
    ("refine", False, "before refined keypoints, 2026-12-16 (60815bb)"),
    ("tool_keypoint", False, "before the tool keypoint, 2026-12-17"),
    ("seen_cameras", False, "before seen-camera targets, 2026-12-22"),
    ("tool_jitter", 1.5, "before the tool glimpse's own jitter, 2026-12-22"),
    ("schedule", "plateau", "before the cosine schedule, 2026-12-23"),
    ("glimpse_grid", 1, "before the glimpse grid, 2026-12-24"),
    ("glimpse_pixels", 24, "before the glimpse's own size, 2026-12-24"),
)
#: Hyperparameters checkpoints stored that the module no longer takes: (key, why).
CHECKPOINT_KEYS_REMOVED = (
    ("top_k", "the per-sample tables moved to a callback (2026-12-17); it is run.top_k"),
)
#: State-dict prefixes renamed: checkpoints from before the pooling option (2026-12-14, dc07d96)
#: kept the backbone and its norm on the model itself.
STATE_DICT_RENAMED = {
    "model.backbone.": "model.encoder.backbone.",
    "model.feature_norm.": "model.encoder.feature_norm.",
}


def isotropic_dataset(dataset: dict | None) -> dict | None:
    """A dataset config from before the approach axis's own scale (schema 1, before 2026-12-13,
    0a71943): its labels are the isotropic cLf, so ``approach_scale`` is its ``position_scale``."""
    if dataset and "approach_scale" not in dataset:
        return {**dataset, "approach_scale": dataset["position_scale"]}
    return dataset


def checkpoint_hparams(hparams: dict) -> dict:
    """A checkpoint's stored hyperparameters as today's ``ClfLitModule`` takes them."""
    out = {key: value for key, value, _ in CHECKPOINT_KEYS_ADDED}
    out.update(hparams)
    for key, _ in CHECKPOINT_KEYS_REMOVED:
        out.pop(key, None)
    out["dataset"] = isotropic_dataset(out["dataset"])
    return out


def state_dict(state: dict) -> dict:
    """A checkpoint's weights under today's names."""
    out = {}
    for key, value in state.items():
        old = next((o for o in STATE_DICT_RENAMED if key.startswith(o)), None)
        out[STATE_DICT_RENAMED[old] + key[len(old) :] if old else key] = value
    return out


# --- run names ---------------------------------------------------------------------------------
#: (section, key, value) of the training-config keys added after run names were first hashed, with
#: the value every run had before (2026-12-16, 17133bf: model.refine): a config at that value hashes
#: as it did then, whatever the default is now, so that a run trained before is found again.
RUN_NAME_KEYS_ADDED = (
    ("model", "refine", False),
    ("model", "tool_keypoint", False),
    ("model", "seen_cameras", False),
    ("model", "tool_jitter", 1.5),
    ("optim", "schedule", "plateau"),
    ("model", "glimpse_grid", 1),
    ("model", "glimpse_pixels", 24),
    ("trainer", "ema_decay", None),
)


def run_name_dict(config: dict) -> dict:
    """A training config's dict as run names hash it (the added keys at their old value left out)."""
    out = {
        section: dict(values) if isinstance(values, dict) else values for section, values in config.items()
    }
    for section, key, value in RUN_NAME_KEYS_ADDED:
        if out[section][key] == value:
            del out[section][key]
    return out


# --- evaluation logs ---------------------------------------------------------------------------
#: Keys of an ``episodes.jsonl`` row added since the first logs (2026-12-14, dc07d96: the grasp
#: after a convergence or a time-out, and the shadow diagnostics), with what an older row means.
EPISODE_KEYS_ADDED = {
    "shadow_cosine": [],
    "shadow_descent": [],
    "shadow_target_error_m": [],
    "shadow_target_error_deg": [],
    "calibration_deg": [],
    "calibration_focal": [],
    "table_offset_m": None,
    "barrier_steps": 0,
    "settle": None,  # before the settle after a reach (2026-12-25): the fingers closed at the reach
    "settle_steps": 0,
    "close_offset_m": None,
}


def episode_row(row: dict, classify) -> dict:
    """An ``episodes.jsonl`` row as today's: one from before the grasp followed every stop
    (2026-12-14, dc07d96) attempted a grasp only where it reached; one from before the failure
    classes (2026-12-16, 03f98c4) gets its class from ``classify(row)``, which judges the row."""
    out = {**copy.deepcopy(EPISODE_KEYS_ADDED), "grasp_attempted": row["reached"], **row}
    if "failure" not in out:
        out["failure"] = classify(out)
    return out


def episodes_header(header: dict) -> dict:
    """An ``episodes.jsonl`` header from before the weights' hash (2026-12-14, 7d184de) lacks the
    key: right for a controller without weights (the oracle), so it reads as None. One from before
    ``EpisodeConfig.render_scale`` (2026-12-17) rendered the cameras' full resolution: 1; one from
    before the table's barrier (2026-12-24) had none: ``table_barrier`` 0 (its margin unused); one
    from before the settle (2026-12-25) closed the fingers at the reach: ``settle_time`` 0."""
    header = {"weights_sha256": None, **header}
    before = {"render_scale": 1, "table_barrier": 0.0, "table_margin": 0.005, "settle_time": 0.0}
    return {**header, "episode": {**before, **header["episode"]}}


# --- registered model versions -----------------------------------------------------------------
def checkpoint_source(tags: dict, source: str) -> str:
    """Where a registered version's checkpoint is in its run: a version registered before the pyfunc
    model (2026-12-17) has the checkpoint itself as its source and no ``clfnet.checkpoint_source`` tag."""
    return tags.get("clfnet.checkpoint_source", source)


# --- dataset stores ----------------------------------------------------------------------------
#: Arrays whose block can hold only the fill value (all zeros or False). Zarr does not write such a
#: chunk unless told to; clfnet has told it since 2026-12-14 (af4b907), so in a store made before,
#: their absence proves nothing, and ``verify`` skips them there.
MAY_BE_FILL = ("anchor", "target", "rejected_ik", "rejected_collision", "visibility")
