"""Cubes off the table's plane (issue 36): on blocks of drawn heights and stacked, in the dataset
and the closed loop; plain configs unchanged; the covered cube no target; bad ranges refused."""

import dataclasses
import json

import numpy as np
import pytest
import torch
import zarr
from helpers import (
    DATASET,
    assert_same_store,
    evaluate,
    generate_command,
    one_error_line,
    oracle,
    random_cubes,
    store_arrays,
)

from clfnet.control.episode import EpisodeConfig
from clfnet.control.perturb import Perturbation
from clfnet.control.scenes import draw_scenario
from clfnet.data import store as store_mod
from clfnet.data.config import DatasetConfig
from clfnet.data.generate import generate
from clfnet.data.offplane import OffPlaneConfig
from clfnet.data.sampling import check_reachable, draw_sample
from clfnet.kinematics import UR5_HOME
from clfnet.lyapunov import cube_clf, uncovered
from clfnet.sim.scene import Scene

OFF = OffPlaneConfig(p_block=0.7, block_mm=(10.0, 60.0), p_stack=0.6, stacked=2)


def test_a_plain_config_is_what_it_was_before_off_plane_scenes():
    plain = DatasetConfig(samples=100)
    assert "off_plane" not in plain.to_dict() and "blocks" not in store_mod.fields_of(plain)
    on = dataclasses.replace(plain, off_plane=OFF)
    assert on.to_dict()["off_plane"]["p_stack"] == 0.6 and on.fingerprint() != plain.fingerprint()
    assert DatasetConfig.from_dict(on.to_dict()) == on and "blocks" in store_mod.fields_of(on)


@pytest.fixture(scope="module")
def off_store(tiny_config, tmp_path_factory):
    config = dataclasses.replace(tiny_config, off_plane=OFF)
    path = tmp_path_factory.mktemp("offplane") / "o.zarr"
    generate(path, config, workers=2, show_progress=False)
    return config, path


def test_an_off_plane_store_puts_each_cube_on_its_block_or_its_stack(off_store, tmp_path):
    config, path = off_store
    again = tmp_path / "again.zarr"
    generate(again, config, workers=1, show_progress=False)
    assert_same_store(again, path)
    a, s = store_arrays(path), config.sim.scene
    plane = s.table_top_z + s.cube_size / 2
    on_blocks = stacked = 0
    for cubes, present, blocks in zip(
        a["cubes"], a["present"], zarr.open_group(path)["blocks"][:], strict=True
    ):
        for k in np.flatnonzero(present):
            rise = cubes[k, 2] - plane
            if blocks[k, 0] > 0:  # on a block: exactly its height up, the block turned with the cube
                on_blocks += 1
                assert 0.010 <= blocks[k, 0] <= 0.060 and rise == pytest.approx(blocks[k, 0], abs=1e-12)
            elif rise > 1e-9:  # on another cube: straight above it, one cube higher
                stacked += 1
                below = [
                    j
                    for j in np.flatnonzero(present)
                    if j != k and abs(cubes[j, 2] + s.cube_size - cubes[k, 2]) < 1e-9
                ]
                assert below and np.allclose(cubes[below[0], :2], cubes[k, :2])
    assert on_blocks >= 3 and stacked >= 2  # both kinds drawn in 12 samples
    # the labels are the cLf of the true poses; a covered cube is no target
    cubes, present = torch.from_numpy(a["cubes"]), torch.from_numpy(a["present"])
    r = cube_clf(torch.from_numpy(a["joints"]), cubes, present)
    np.testing.assert_array_equal(r.V.numpy(), a["clf"])
    targets = uncovered(cubes, present).numpy()
    assert targets[np.arange(len(targets)), a["target"]].all()
    covered = ~targets & a["present"]
    assert covered.any() and np.isinf(a["clf_per_target"][covered]).all()


def test_the_cubes_are_rendered_where_their_labels_say_and_stay_there():
    """At 320x240: each cube's seen silhouette centres on its label's projection (within 2 px), not
    on the projection of where the plane prior puts it (3+ px away for a cube raised 25+ mm); and
    under gravity, on blocks and stacked, nothing moves."""
    config = DatasetConfig(samples=1, off_plane=OFF)
    s = config.sim.scene
    checked = 0
    with Scene(config.sim) as scene:
        for index in range(6):
            d = draw_sample(0, index, scene, config.sampling, None, config.off_plane)
            _, seg = scene.render("left")
            seen = scene.visibility({"left": seg}, d.cubes, d.present)[:, 0]
            for k in np.flatnonzero(d.present & (seen > 0.95)):
                ys, xs = np.nonzero(seg == scene.cubes[k])
                centroid = np.array([xs.mean(), ys.mean()]) + 0.5
                label = scene.project("left", d.cubes[k : k + 1, :3])[0]
                assert np.linalg.norm(centroid - label) < 2.0
                prior = d.cubes[k, :3].copy()
                prior[2] = s.table_top_z + s.cube_size / 2
                if d.cubes[k, 2] - prior[2] > 0.025:
                    checked += 1
                    assert np.linalg.norm(centroid - scene.project("left", prior[None])[0]) > 3.0
            for _ in range(120):
                scene.step()
            moved = np.abs(scene.cube_poses()[d.present, :3] - d.cubes[d.present, :3]).max()
            assert moved < 1e-3
    assert checked >= 2


def test_only_a_cube_with_another_on_top_is_covered():
    gen = torch.Generator().manual_seed(0)
    cubes = random_cubes(gen, 64)  # every layout on one plane: nothing covered
    present = torch.rand(64, 3, generator=gen) < 0.7
    assert torch.equal(uncovered(cubes, present), present)
    tower = torch.tensor(
        [[-0.4, 0.1, -0.075, 0, 0, 0, 1], [-0.4, 0.1, -0.025, 0, 0, 0, 1], [-0.6, -0.2, 0.05, 0, 0, 0, 1]],
        dtype=torch.float64,
    )
    assert uncovered(tower).tolist() == [False, True, True]  # a cube 12 cm up but 22 cm off covers none
    assert uncovered(tower, torch.tensor([True, False, True])).tolist() == [True, False, True]
    r = cube_clf(torch.tensor(UR5_HOME, dtype=torch.float64), tower)
    assert torch.isinf(r.V_j[0]) and int(r.target) != 0


def test_the_loop_draws_its_scenes_off_the_plane_and_the_oracle_grasps_a_stacked_cube(tmp_path):
    """The robustness suite's ``blocks`` and ``stack`` draw each scene off the plane (every cube on
    a block, or a tower); the exact servo targets the tower's top, reaches it and lifts it off."""
    plane = DATASET.sim.scene.table_top_z + DATASET.sim.scene.cube_size / 2
    stack = Perturbation("stack", 2)
    with Scene(DATASET.sim) as scene:
        raised = draw_scenario(
            0,
            0,
            "heldout",
            scene,
            DATASET,
            EpisodeConfig(),
            Perturbation("blocks", 40).off_plane(DATASET.off_plane),
        )
        assert all(0 < z - plane <= 0.04 for z in raised.cubes[raised.present, 2]) and scene.blocks
        towers = [
            draw_scenario(
                0, i, "heldout", scene, DATASET, EpisodeConfig(), stack.off_plane(DATASET.off_plane)
            )
            for i in range(3)
        ]
    out = tmp_path / "ev"
    evaluate(oracle(), DATASET, episodes=3, out_dir=out, perturbation=stack, workers=1)
    rows = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()[1:]]
    assert any(t.present.sum() >= 2 for t in towers)
    for tower, row in zip(towers, rows, strict=True):
        top = int(np.argmax(np.where(tower.present, tower.cubes[:, 2], -np.inf)))
        assert row["smallest_V_cube"] == top and row["reached_cube"] == top and row["grasped"]


@pytest.mark.parametrize(
    "settings, message",
    [
        ({"p_block": 1.0, "block_mm": (-10.0, 20.0)}, "puts a cube below the table"),
        ({"p_block": 1.0, "block_mm": (0.0, 150.0)}, "above 100 mm"),
        ({"p_block": 1.0}, "give the blocks a height"),
        ({"p_stack": 1.5}, "must be a probability"),
        ({"p_stack": 1.0, "stacked": 3}, "must be 1 or 2"),
    ],
)
def test_a_bad_off_plane_range_is_refused(settings, message):
    with pytest.raises(ValueError, match=message):
        DatasetConfig(samples=4, off_plane=OffPlaneConfig(**settings)).check()


def test_cubes_raised_out_of_reach_are_refused():
    s = DATASET.sim.scene
    check_reachable(s, DATASET.sampling, OFF.highest(s.cube_size))  # a tower on a 6 cm block: reachable
    with pytest.raises(ValueError, match="mm off the plane.*lower off_plane's cubes"):
        check_reachable(s, DATASET.sampling, 0.8)


def test_the_shipped_off_plane_config_is_valid():
    from pathlib import Path

    from clfnet.config import load_yaml

    data = load_yaml(Path(__file__).parent.parent / "configs/data/offplane.yaml")
    config = DatasetConfig.from_dict({"samples": 1, **data})
    config.check()
    assert config.off_plane.on and config.randomize.table_mm == (-30.0, 30.0)


def test_the_cli_refuses_a_block_below_the_table_in_one_line_writing_nothing(tiny_config, tmp_path):
    import subprocess

    bad = tmp_path / "bad.yaml"
    bad.write_text("off_plane:\n  p_block: 1\n  block_mm: [-10, 20]\n")
    out = tmp_path / "o.zarr"
    proc = subprocess.run(
        generate_command(out, tiny_config, "--config", str(bad)), capture_output=True, text=True
    )
    assert proc.returncode == 2 and "puts a cube below the table" in one_error_line(proc)
    assert not out.exists()


def test_training_on_an_off_plane_store_gives_each_cube_its_true_height(off_store):
    """The grasp head places x, y and yaw; in training its cLf takes the cubes' true heights, so a
    head that sees the true state pays nothing for raised and stacked cubes (a covered cube no
    target), where the resting plane's height would cost it the labels."""
    from helpers import tiny_module

    config, path = off_store
    a = store_arrays(path)
    batch = {k: torch.from_numpy(a[k]) for k in ("joints", "cubes", "present")}
    batch |= {"V": torch.from_numpy(a["clf"]), "dV": torch.from_numpy(a["clf_grad"]), "images": None}
    module = tiny_module(config, model={"pool": "avg", "refine": False}, data={"perception": "true_state"})
    terms = module._terms(batch)
    assert terms["mse_V"].max() < 1e-8 and terms["mse_dV"].max() < 1e-6
    rest = module.geometry.cube_z
    raised = ((batch["cubes"][..., 2] - rest).abs() > 0.005) & batch["present"]
    assert raised.any(-1).sum() >= 3  # the store has raised cubes to pay for
    on_plane, _ = module(None, batch["joints"], batch["cubes"], batch["present"], mask=batch["present"])
    wrong = (on_plane[:, 0, 0].float() - batch["V"]).abs()
    assert wrong[raised.any(-1)].max() > 0.05


def test_a_plain_store_trains_bit_for_bit_as_before_the_heights_were_taken(tiny_config, tiny_store):
    """On a store whose cubes all rest on the plane, the true heights and the ray targets are
    exactly what the grasp head trained on before off-plane scenes (the plane's height, each
    cube's own x, y in float32 as it was computed then): the first off-plane targets differed
    from them in the last bit only, and that alone sent a retrained recipe to other weights
    (9f367dea -> 17c54c40, docs/results.md)."""
    from helpers import tiny_module

    from clfnet.models.geometry import RAY_BOX
    from clfnet.models.grasp_loss import ray_targets

    a = store_arrays(tiny_store)
    batch = {k: torch.from_numpy(a[k]) for k in ("joints", "cubes", "present")}
    module = tiny_module(
        tiny_config, model={"pool": "avg", "refine": False}, data={"perception": "true_state"}
    )
    g, cubes = module.geometry, batch["cubes"]
    present = batch["present"]
    assert present.sum() > 10 and (cubes[..., 2][present] == g.cube_z).all()
    xy = torch.stack([(cubes[..., 0] - g.centre_x) / g.half_x, (cubes[..., 1] - g.centre_y) / g.half_y], -1)
    before = RAY_BOX * torch.tanh(xy[:, None].float() / RAY_BOX)
    for view in ray_targets(cubes, g, 2).unbind(1):  # absent cubes' targets weigh nothing
        assert torch.equal(view[present], before[:, 0][present])
    args = (None, batch["joints"], cubes, batch["present"])
    taken, _ = module(*args, mask=batch["present"], heights=cubes[..., 2])
    plane, _ = module(*args, mask=batch["present"])
    assert torch.equal(taken, plane)
