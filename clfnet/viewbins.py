"""Where a second camera should help (``clfnet compare``): errors and outcomes binned by view.

A second view adds most where one view sees little of the cube: a cube the arm hides in one
camera, a cube seen partly, a far cube (fewer pixels, a flatter ray). So the target cube's
position error on validation, and the closed loop's outcomes, are binned three ways:

- ``seen``: the fraction of the cube's silhouette the worse view sees (the store's
  ``visibility``, from the segmentation masks): under 50%, 50-90%, 90% or more;
- ``views``: both views see 90% or more; one view sees 90% or more and the other under 50%
  ("left occluded", "right occluded": by the arm or the frame's edge; a mono model has the
  left view alone); the rest;
- ``distance``: the cube's distance from the middle of the rig, in thirds of what was seen.

On validation every present cube of every validation sample is one observation (the grasp head
places all three); in the loop every held-out scene is one, described by its start: the cube
the true cLf is smallest for, as the cameras see it before the arm moves.
"""

from __future__ import annotations

import numpy as np
import torch

CLEAR, HIDDEN = 0.9, 0.5  # seen fractions: whole enough, mostly hidden
SEEN_BINS = ("seen < 50%", "seen 50-90%", "seen >= 90%")
VIEW_BINS = ("both views clear", "left occluded", "right occluded", "partly hidden")
DISTANCE_BINS = ("near third", "middle third", "far third")
BINS = {"seen": SEEN_BINS, "views": VIEW_BINS, "distance": DISTANCE_BINS}


def rig_centre(dataset) -> np.ndarray:
    """The middle of the stereo rig (world, m) of a ``DatasetConfig``."""
    from clfnet.sim.scene import camera_poses

    poses = camera_poses(dataset.sim.scene, dataset.sim.camera)
    return np.mean([T[:3, 3] for T in poses.values()], axis=0)


def label_bins(left, right, distance, edges=None) -> dict[str, np.ndarray]:
    """The three bin labels of each observation (seen fractions per view, distance in m).
    ``edges``: the distance thirds' two cuts (default: those of ``distance`` itself)."""
    left, right, distance = (np.asarray(x, dtype=float) for x in (left, right, distance))
    worse, better = np.minimum(left, right), np.maximum(left, right)
    seen = np.where(worse < HIDDEN, 0, np.where(worse < CLEAR, 1, 2))
    one = (better >= CLEAR) & (worse < HIDDEN)  # whole in one view, mostly hidden in the other
    views = np.where(worse >= CLEAR, 0, np.where(one & (left < right), 1, np.where(one, 2, 3)))
    if edges is None:
        edges = np.quantile(distance, [1 / 3, 2 / 3])
    far = np.searchsorted(edges, distance, side="right")
    return {
        "seen": np.array(SEEN_BINS)[seen],
        "views": np.array(VIEW_BINS)[views],
        "distance": np.array(DISTANCE_BINS)[far],
    }


@torch.no_grad()
def validation_tables(config, checkpoint: str, batches: int | None = None) -> dict:
    """One pass of the grasp head at ``checkpoint`` over the validation split of ``config`` (a
    ``TrainConfig``), as ``pandas.DataFrame`` s; ``batches`` limits the batches read:

    - ``"cubes"``: every present cube as one row: its sample, cube, position error (m), true yaw
      and yaw error (deg, modulo 90), seen fraction per view, distance from the rig, and the error
      split along and across the line of sight per geometry;
    - ``"tool"``, for a head with ``model.tool_keypoint``: every view whose camera sees the tool
      inside the image as one row: the raw and refined tool points' pixel error, and the rotation
      vector (deg, world) that the loop's correction takes from it
      (``GraspRegressor.tool_rotations``; at the config's calibration the right one is zero)."""
    import pandas as pd

    from clfnet.data.datamodule import ClfDataModule
    from clfnet.lit.checkpoints import load_module

    module = load_module(checkpoint).eval()
    if module.hparams.head != "grasp":
        raise ValueError(f"{checkpoint}: the {module.hparams.head} head places no cubes to bin")
    tool = bool(module.hparams.get("tool_keypoint"))
    datamodule = ClfDataModule(config.data)
    datamodule.setup()
    centre = torch.as_tensor(rig_centre(datamodule.dataset_config), dtype=torch.float64)
    rows: dict[str, list] = {"cubes": [], "tool": []}
    for k, batch in enumerate(datamodule.val_dataloader()):
        if batches is not None and k >= batches:
            break
        batch = datamodule.on_after_batch_transfer(batch, 0)
        _, pred = module(
            batch["images"], batch["joints"], batch["cubes"], batch["present"], mask=batch["present"]
        )
        rows["cubes"] += _cube_rows(module, batch, pred, centre)
        if tool:
            rows["tool"] += _tool_rows(module, batch, pred)
    return {name: pd.DataFrame(r) for name, r in rows.items() if name == "cubes" or tool}


def validation_errors(config, checkpoint: str, batches: int | None = None):
    """:func:`validation_tables`' present cubes alone."""
    return validation_tables(config, checkpoint, batches)["cubes"]


def _cube_rows(module, batch, pred, centre) -> list[dict]:
    from clfnet.models.grasp_loss import cube_position_errors
    from clfnet.models.yaw import yaw_code, yaw_error_deg, yaw_from_code, yaw_of

    error = cube_position_errors(pred, batch["cubes"], module.geometry).numpy()  # (B, 3)
    yaw = yaw_from_code(yaw_code(yaw_of(batch["cubes"][..., 3:].double())))  # the true, in (-45, 45]
    yaw_error = yaw_error_deg(yaw_from_code(pred.yaw_code.double()), yaw).numpy()
    yaw = torch.rad2deg(yaw).numpy()
    vis = batch["visibility"].reshape(-1, 3, 2).numpy()
    true = batch["cubes"][..., :3].double()
    distance = (true - centre).norm(dim=-1).numpy()
    split = {"plane": along_and_across(module.model.cube_poses(pred)[..., :3] - true, true - centre)}
    height = None
    if pred.keypoints is not None and pred.keypoints.shape[1] == 2:  # stereo keypoints: triangulate them
        placed = pred.refined if pred.refined is not None else pred.keypoints
        triangulated = module.model.triangulate(placed)
        split["triangulated"] = along_and_across(triangulated - true, true - centre)
        height = (triangulated[..., 2] - true[..., 2]).numpy()
    rows = []
    for b, c in zip(*np.nonzero(batch["present"].numpy()), strict=True):
        row = {
            "sample": int(batch["index"][b]),
            "cube": int(c),
            "error_m": float(error[b, c]),
            "yaw_deg": float(yaw[b, c]),
            "yaw_error_deg": float(yaw_error[b, c]),
            "seen_left": float(vis[b, c, 0]),
            "seen_right": float(vis[b, c, 1]),
            "distance_m": float(distance[b, c]),
        }
        for name, (along, across) in split.items():
            row[f"{name}_along_m"], row[f"{name}_across_m"] = float(along[b, c]), float(across[b, c])
        if height is not None:
            row["triangulated_height_m"] = float(height[b, c])
        rows.append(row)
    return rows


def _tool_rows(module, batch, pred) -> list[dict]:
    """Against the cameras the sample was rendered with where the store has rig draws and the
    head ``seen_cameras``."""
    from clfnet.kinematics import tcp_pose
    from clfnet.models.grasp import TOOL_INSIDE

    model = module.model
    tcp = tcp_pose(batch["joints"].double())[:, :3, 3]
    seen = "rig" in batch and module.hparams.seen_cameras
    true = model.image_points(tcp[:, None], model.seen_cameras(batch["rig"]) if seen else None)[:, :, 0]
    pixels = batch["images"].shape[-1] / 2
    raw = ((pred.tool_keypoints.double() - true) * pixels).norm(dim=-1)
    refined = ((pred.tool.double() - true) * pixels).norm(dim=-1)
    omega = torch.rad2deg(model.tool_rotations(pred.tool, tcp)[0])
    rows = []
    for b, v in zip(*np.nonzero((true.abs() < TOOL_INSIDE).all(-1).numpy()), strict=True):
        x, y, z = omega[b, v].tolist()
        rows.append(
            {
                "sample": int(batch["index"][b]),
                "view": int(v),
                "raw_px": float(raw[b, v]),
                "refined_px": float(refined[b, v]),
                "rotation_x_deg": x,
                "rotation_y_deg": y,
                "rotation_z_deg": z,
            }
        )
    return rows


def along_and_across(error: torch.Tensor, sight: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """3D position errors ``(..., 3)`` split along the line of sight ``sight`` (from the rig to
    the cube; the stereo pair's depth, signed, m) and across it (its norm, m)."""
    unit = sight / sight.norm(dim=-1, keepdim=True)
    along = (error * unit).sum(-1)
    across = (error - along[..., None] * unit).norm(dim=-1)
    return along.numpy(), across.numpy()


def depth_table(errors) -> list[dict]:
    """Per distance third of :func:`validation_errors`' cubes, per share of the cube the worse view
    sees (the pair's depth needs the cube in both), and for all of them: the mean absolute error
    along the line of sight and the mean error across it, in mm, of each geometry it holds."""
    bins = label_bins(errors.seen_left, errors.seen_right, errors.distance_m)
    geometries = [c.removesuffix("_along_m") for c in errors.columns if c.endswith("_along_m")]
    groups = [(label, bins["distance"] == label) for label in DISTANCE_BINS]
    groups += [(label, bins["seen"] == label) for label in SEEN_BINS]
    out = []
    for label, mask in (*groups, ("all", None)):
        part = errors if mask is None else errors[mask]
        row = {"bin": label, "cubes": len(part), "distance_m": (part.distance_m.min(), part.distance_m.max())}
        for g in geometries:
            row[f"{g}_along_mm"] = 1000 * float(part[f"{g}_along_m"].abs().mean())
            row[f"{g}_across_mm"] = 1000 * float(part[f"{g}_across_m"].mean())
        out.append(row)
    return out


def table_heights(errors) -> np.ndarray:
    """Per validation sample of :func:`validation_errors` (stereo), the table's height above the
    true one as one image measures it: the median of its cubes' triangulated heights (m), what
    ``--geometry fitted`` takes at each step (:class:`clfnet.control.table.TableFit`)."""
    return errors.groupby("sample").triangulated_height_m.median().to_numpy()


def scene_views(dataset, seed: int, scenes: str, episodes: int, episode_config):
    """The start of each of ``episodes`` closed-loop scenes (``clfnet.control.episode.draw_scenario``):
    the cube the true cLf is smallest for, its seen fraction in each view and its distance from the
    rig. A ``pandas.DataFrame`` indexed like the episodes."""
    import pandas as pd

    from clfnet.control.scenes import draw_scenario
    from clfnet.lyapunov import cube_clf
    from clfnet.sim.scene import Scene

    centre = rig_centre(dataset)
    rows = []
    with Scene(dataset.sim) as scene:
        for index in range(episodes):
            scenario = draw_scenario(seed, index, scenes, scene, dataset, episode_config)
            segmentation = {name: scene.render(name)[1] for name in ("left", "right")}
            seen = scene.visibility(segmentation, scenario.cubes, scenario.present)
            true = cube_clf(
                torch.as_tensor(scenario.start),
                torch.as_tensor(scenario.cubes),
                torch.as_tensor(scenario.present),
                **dataset.clf_scales,
            )
            target = int(true.target)
            rows.append(
                {
                    "index": index,
                    "target": target,
                    "seen_left": float(seen[target, 0]),
                    "seen_right": float(seen[target, 1]),
                    "distance_m": float(np.linalg.norm(scenario.cubes[target, :3] - centre)),
                }
            )
    return pd.DataFrame(rows).set_index("index")


__all__ = [
    "BINS",
    "along_and_across",
    "depth_table",
    "DISTANCE_BINS",
    "SEEN_BINS",
    "VIEW_BINS",
    "label_bins",
    "rig_centre",
    "scene_views",
    "table_heights",
    "validation_tables",
    "validation_errors",
]
