"""Domain randomisation (issue 35): off by default and fingerprint-neutral, deterministic per
(seed, index), each factor changing what it says, its draws recorded, bad ranges refused."""

import dataclasses

import numpy as np
import pytest
import zarr
from helpers import assert_same_store, store_arrays

from clfnet.data import store as store_mod
from clfnet.data.config import DatasetConfig
from clfnet.data.generate import generate
from clfnet.data.randomize import COLUMNS, RandomizeConfig
from clfnet.sim.scene import CameraConfig, SimConfig


def test_a_plain_dataset_is_what_it_was_before_randomisation():
    """No factor on: no ``randomize`` in the config's dict, the fingerprint of before (pinned: the
    learn-cpu store's of db5cdb7), and no ``randomization`` array."""
    plain = DatasetConfig(samples=10000, seed=0, sim=SimConfig(camera=CameraConfig(width=256, height=192)))
    assert "randomize" not in plain.to_dict()
    assert plain.fingerprint() == "ddcbdacced07be3e44852e6ede9b3ac0ade3a2d5c0e5292f73ead912c5d4410f"
    assert "randomization" not in store_mod.fields_of(plain)
    on = dataclasses.replace(plain, randomize=RandomizeConfig(noise=(0.0, 2.0)))
    assert on.to_dict()["randomize"]["noise"] == (0.0, 2.0) and on.fingerprint() != plain.fingerprint()
    assert DatasetConfig.from_dict(on.to_dict()) == on


@pytest.fixture(scope="module")
def randomized(tiny_config, tmp_path_factory):
    """The tiny store's config, every factor on; generated with two processes."""
    config = dataclasses.replace(
        tiny_config,
        randomize=RandomizeConfig(
            camera_deg=(0.5, 1.0),
            camera_mm=(0.0, 10.0),
            table_mm=(-20.0, 20.0),
            light_deg=(10.0, 30.0),
            light_intensity=(-20.0, 20.0),
            light_colour=(-10.0, 10.0),
            cube_shade=(-20.0, 20.0),
            distractors=(1, 3),
            noise=(2.0, 5.0),
        ),
    )
    path = tmp_path_factory.mktemp("randomized") / "r.zarr"
    generate(path, config, workers=2, show_progress=False)
    return config, path


def test_a_randomised_store_is_deterministic_and_records_its_draws(randomized, tmp_path):
    config, path = randomized
    again = tmp_path / "again.zarr"
    generate(again, config, workers=1, show_progress=False)
    assert_same_store(again, path)  # any worker count, the same arrays
    group = zarr.open_group(path, mode="r")
    draws = group["randomization"][:]
    assert group["randomization"].attrs["columns"] == list(COLUMNS)
    column = {name: draws[:, k] for k, name in enumerate(COLUMNS)}
    r = config.randomize
    for name, (low, high) in (
        ("camera_deg", r.camera_deg),
        ("table_mm", r.table_mm),
        ("noise_left", r.noise),
    ):
        assert (low <= column[name]).all() and (column[name] <= high).all()
        assert len(set(column[name].round(9))) == len(draws)  # a draw per sample
    assert set(column["distractors"]) <= {1, 2, 3}
    # the table's draw is where the cubes rest
    arrays = store_arrays(path)
    for i in range(len(draws)):
        z = arrays["cubes"][i][arrays["present"][i], 2]
        want = config.sim.scene.table_top_z + column["table_mm"][i] / 1000 + config.sim.scene.cube_size / 2
        np.testing.assert_allclose(z, want, atol=1e-12)


def test_a_batch_carries_the_rig_draws_and_they_give_the_cameras_the_images_were_rendered_with(
    randomized, tiny_store
):
    """``model.seen_cameras``'s cameras: a randomised store's items carry ``rig`` (its draws'
    camera columns), a plain store's do not, and ``GraspRegressor.seen_cameras`` of the draws is
    where :mod:`clfnet.sim.lab` put the rendered cameras."""
    import torch
    from helpers import grasp_regressor

    from clfnet.data.datamodule import ClfDataset
    from clfnet.sim import lab
    from clfnet.sim.scene import CAMERAS, Scene

    config, path = randomized
    draws = zarr.open_group(path, mode="r")["randomization"][:]
    n = len(draws)
    items = ClfDataset(path, np.arange(n), CAMERAS)
    rig = torch.stack([items[i]["rig"] for i in range(n)])
    np.testing.assert_array_equal(rig.numpy(), draws[:, :7])
    assert rig.dtype == torch.float64 and "rig" not in ClfDataset(tiny_store, np.arange(2), CAMERAS)[0]
    cameras = grasp_regressor(sim=config.sim).seen_cameras(rig)
    with Scene(config.sim) as scene:
        for i in range(n):
            lab.restore(scene)
            lab.turn_rig(scene, draws[i, :3], draws[i, 3])
            lab.shift_rig(scene, draws[i, 4:7] / 1000)
            for v, name in enumerate(CAMERAS):
                T = scene.camera_pose(name)
                np.testing.assert_allclose(cameras.rotations[i, v].numpy(), T[:3, :3], atol=1e-9)
                np.testing.assert_allclose(cameras.centres[i, v].numpy(), T[:3, 3], atol=1e-9)


def test_randomising_only_the_cameras_changes_the_images_and_nothing_else(tiny_config, tiny_store, tmp_path):
    """The rig turned 1 degree: the samples' layouts, tool poses and labels are the plain store's
    (the draws have their own stream); the images are not."""
    config = dataclasses.replace(tiny_config, randomize=RandomizeConfig(camera_deg=(1.0, 1.0)))
    path = tmp_path / "cameras.zarr"
    generate(path, config, workers=1, show_progress=False)
    plain, turned = store_arrays(tiny_store), store_arrays(path)
    for name in ("joints", "cubes", "present", "clf", "clf_grad", "target"):
        np.testing.assert_array_equal(turned[name], plain[name])
    assert all((turned["left"][i] != plain["left"][i]).any() for i in range(len(plain["left"])))


@pytest.mark.parametrize(
    "ranges, message",
    [
        ({"camera_deg": (1.0, 0.5)}, "randomize.camera_deg range 1..0.5 is empty"),
        ({"table_mm": (-80.0, 0.0)}, "outside -50..50"),
        ({"noise": (0.0,)}, "must be a range"),
    ],
)
def test_a_bad_range_is_refused(ranges, message):
    with pytest.raises(ValueError, match=message):
        DatasetConfig(samples=4, randomize=RandomizeConfig(**ranges)).check()


def test_the_shipped_randomised_lab_is_a_valid_config():
    from pathlib import Path

    from clfnet.config import load_yaml

    data = load_yaml(Path(__file__).parent.parent / "configs/data/randomized.yaml")
    config = DatasetConfig.from_dict({"samples": 1, **data})
    config.check()
    assert config.randomize.on and config.randomize.camera_deg == (0.0, 1.0)
