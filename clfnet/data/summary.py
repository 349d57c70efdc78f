"""A dataset for people to read: its summary statistics (``clfnet info``) and a picture of one sample
(``clfnet show``)."""

from __future__ import annotations

import os

import numpy as np

from clfnet.data import store as store_mod
from clfnet.sim.scene import CUBE_NAMES


def _quantiles(x: np.ndarray, qs=(0, 5, 50, 95, 100)) -> str:
    if x.size == 0:
        return "n/a"
    return " ".join(f"p{q}={v:.3g}" for q, v in zip(qs, np.percentile(x, qs), strict=True))


def exact_siamese_term(joints, cubes, present, dtheta: float, **clf_scales) -> np.ndarray:
    """Per sample, the Siamese loss term l_c that the exact labels themselves would pay:
    ``mean_i (dV_i - (V(theta + dtheta e_i) - V(theta)) / dtheta)^2`` (SPEC §7 with V-hat = V).

    Non-zero from the curvature of V, and large where a perturbation crosses the min's ridge.
    ``clf_scales``: the dataset's :attr:`DatasetConfig.clf_scales`.
    """
    import torch

    from clfnet.lyapunov import cube_clf

    theta, cubes, present = (torch.from_numpy(np.asarray(a)) for a in (joints, cubes, present))
    base = cube_clf(theta, cubes, present, **clf_scales)
    steps = torch.eye(6, dtype=theta.dtype) * dtheta
    fd = torch.stack(
        [(cube_clf(theta + steps[i], cubes, present, **clf_scales).V - base.V) / dtheta for i in range(6)],
        -1,
    )
    return ((base.dV - fd) ** 2).mean(-1).numpy()


def summary(path: str | os.PathLike) -> str:
    """The text of ``clfnet info``: counts, completion, labels, rejection, visibility, margins."""
    group = store_mod.open_store(path)
    attrs = group.attrs.asdict()
    config = store_mod.config_of(group)
    done = group["done"][:]
    n, k = done.size, int(done.sum())
    cam = config.sim.camera
    lines = [
        f"dataset       {path}",
        f"schema        {attrs['format']} v{attrs['schema_version']}, config {attrs['config_hash'][:12]}, "
        f"clfnet {attrs['clfnet_version']}, created {attrs['created']}",
        f"samples       {k} of {n} done ({100 * k / n:.1f}%), {config.blocks} blocks of {config.block}",
        f"images        {cam.width}x{cam.height} stereo, baseline {cam.baseline} m, seed {config.seed}",
    ]
    if k == 0:
        return "\n".join(lines)
    idx = np.flatnonzero(done)

    def read(name):
        return store_mod.read(group[name], slice(None), path)[idx]

    V, grad, margin, target = read("clf"), read("clf_grad"), read("margin"), read("target")
    present, vis = read("present"), read("visibility")
    attempts, rik, rcol = read("attempts"), read("rejected_ik"), read("rejected_collision")
    total = attempts.sum()
    lines += [
        f"cubes present {' '.join(f'{c}={p:.2f}' for c, p in zip(CUBE_NAMES, present.mean(0), strict=True))}; "
        f"per sample {' '.join(f'{j}:{np.mean(present.sum(1) == j):.2f}' for j in (1, 2, 3))}",
        f"clf V         {_quantiles(V)}",
        f"|dV/dtheta|   {_quantiles(np.linalg.norm(grad, axis=1))}",
        f"target        {' '.join(f'{c}={np.mean(target == i):.2f}' for i, c in enumerate(CUBE_NAMES))}",
        f"margin        {_quantiles(margin[np.isfinite(margin)])}; single cube (inf) {np.mean(~np.isfinite(margin)):.2f}"
        f"; < 0.1: {np.mean(margin < 0.1):.3f}",
        f"rejection     {1 - k / total:.3f} of {total} tool poses drawn (IK {rik.sum() / total:.3f}, "
        f"collision {rcol.sum() / total:.3f})",
    ]
    seen = vis[present[:, :, None].repeat(2, axis=2)]
    lines.append(f"visibility    present cubes: {_quantiles(seen)}; fully hidden {np.mean(seen == 0):.3f}")
    target_vis = vis[np.arange(len(idx)), target].min(1)
    lines.append(f"target seen   min over cameras: {_quantiles(target_vis)}")
    l_c = exact_siamese_term(read("joints"), read("cubes"), present, config.dtheta, **config.clf_scales)
    lines.append(
        f"exact l_c     Siamese term of the exact labels at dtheta {config.dtheta}: mean {l_c.mean():.3g}, "
        f"{_quantiles(l_c, (50, 95, 100))}"
    )
    return "\n".join(lines)


def show(path: str | os.PathLike, index: int, out: str | os.PathLike) -> None:
    """Save the stereo pair of sample ``index`` side by side with its labels written on it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    group = store_mod.open_store(path)
    n = group["done"].shape[0]
    if not 0 <= index < n:
        raise ValueError(f"--index {index} is out of range: the dataset has samples 0..{n - 1}")
    if not group["done"][index]:
        raise ValueError(f"sample {index} has not been generated yet (run clfnet generate to finish)")
    left, right = group["left"][index], group["right"][index]
    V, grad, target, margin = (group[k][index] for k in ("clf", "clf_grad", "target", "margin"))
    vis, present, joints = group["visibility"][index], group["present"][index], group["joints"][index]
    # A fixed width, whatever the resolution: every label stays readable and inside the figure.
    width = 9.0
    fig, axes = plt.subplots(
        1, 2, figsize=(width, width / 2 * left.shape[0] / left.shape[1] + 1.3), layout="constrained"
    )
    for ax, img, name, m in ((axes[0], left, "left", 0), (axes[1], right, "right", 1)):
        ax.imshow(img)
        ax.set_axis_off()
        seen = ", ".join(f"{c} {vis[j, m]:.2f}" for j, c in enumerate(CUBE_NAMES) if present[j])
        ax.set_title(f"{name} camera\nvisible fraction: {seen}", fontsize=9)
    fig.suptitle(
        f"sample {index}: V = {V:.3f}, target {CUBE_NAMES[target]}, margin {margin:.3g}", fontsize=10
    )

    def numbers(x):
        return np.array2string(x, precision=2, separator=", ", floatmode="fixed")

    fig.supxlabel(
        f"theta (rad) = {numbers(joints)}\ndV/dtheta   = {numbers(grad)}", fontsize=9, family="monospace"
    )
    fig.savefig(out, dpi=100)
    plt.close(fig)
