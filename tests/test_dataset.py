import dataclasses
import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
import zarr
from cli import clfnet as run_cli  # forked from preloaded modules (tests/cli.py)
from helpers import assert_same_store, generate_command, one_error_line, store_arrays

from clfnet.data import store as store_mod
from clfnet.data.generate import generate
from clfnet.data.hdf5 import export_hdf5, import_hdf5
from clfnet.data.sampling import draw_sample
from clfnet.data.summary import show, summary
from clfnet.kinematics import siamese_descriptors
from clfnet.lyapunov import cube_clf
from clfnet.sim.scene import Scene


def test_store_follows_the_schema(tiny_store, tiny_config):
    group = zarr.open_group(tiny_store, mode="r")
    assert group.attrs["schema_version"] == store_mod.SCHEMA_VERSION
    assert group.attrs["config_hash"] == tiny_config.fingerprint()
    assert store_mod.config_of(group) == tiny_config
    for name, field in store_mod.SCHEMA.items():
        arr = group[name]
        assert arr.dtype == np.dtype(field.dtype), name
        assert arr.shape == (12, *field.per_sample(tiny_config)), name
    data = store_arrays(tiny_store)
    assert data["done"].all()
    for name, values in data.items():
        if values.dtype.kind == "f":
            assert not np.isnan(values).any(), name
    # Infinity only where documented: V_j of absent cubes and the margin with a single cube.
    assert np.isinf(data["clf_per_target"]).sum() == (~data["present"]).sum()
    assert np.isinf(data["clf_per_target"][data["present"]]).sum() == 0
    assert (np.isinf(data["margin"]) == (data["present"].sum(1) == 1)).all()
    for name in ("clf", "clf_grad", "visibility", "joints", "descriptors"):
        assert np.isfinite(data[name]).all(), name
    # Flat chunk keys, one file per block per array (not one folder per sample).
    assert len(os.listdir(tiny_store / "joints")) == 1 + tiny_config.blocks
    assert len(os.listdir(tiny_store / "left")) == 1 + tiny_config.blocks


def test_labels_recomputed_from_joints_and_cubes_match(tiny_store, tiny_config):
    data = store_arrays(tiny_store)
    res = cube_clf(
        torch.from_numpy(data["joints"]),
        torch.from_numpy(data["cubes"]),
        torch.from_numpy(data["present"]),
        **tiny_config.clf_scales,
    )
    np.testing.assert_allclose(data["clf"], res.V.numpy(), rtol=1e-12)
    np.testing.assert_allclose(data["clf_grad"], res.dV.numpy(), rtol=1e-10, atol=1e-12)
    np.testing.assert_array_equal(data["clf_per_target"], res.V_j.numpy())
    np.testing.assert_array_equal(data["target"], res.target.numpy())
    desc = siamese_descriptors(torch.from_numpy(data["joints"]), tiny_config.dtheta).float().numpy()
    np.testing.assert_array_equal(data["descriptors"], desc)
    assert data["present"][np.arange(12), data["target"]].all()  # the target is always a present cube
    assert data["present"][np.arange(12), data["anchor"]].all()
    assert (data["attempts"] == 1 + data["rejected_ik"] + data["rejected_collision"]).all()


def test_images_differ_and_show_cubes_where_visibility_says(tiny_store, tiny_config):
    data = store_arrays(tiny_store)
    assert not np.array_equal(data["left"], data["right"])
    with Scene(tiny_config.sim) as scene:
        for i in range(12):
            # Re-drawing a sample gives the stored state; its segmentation says where each cube is.
            draw = draw_sample(tiny_config.seed, i, scene, tiny_config.sampling)
            np.testing.assert_array_equal(draw.joints, data["joints"][i])
            for m, camera in enumerate(("left", "right")):
                rgb, seg = scene.render(camera)
                np.testing.assert_array_equal(rgb, data[camera][i])
                for k, body in enumerate(scene.cubes):
                    seen = np.count_nonzero(seg == body)
                    assert (seen > 0) == (data["visibility"][i, k, m] > 0)
                    if seen:  # the pixels there carry the cube's colour
                        channel = data[camera][i][seg == body].astype(int)
                        assert (channel.argmax(1) == k).mean() > 0.8


def test_same_result_for_any_worker_count_and_shard_split(tiny_store, tiny_config, tmp_path):
    one = tmp_path / "one.zarr"
    generate(one, tiny_config, workers=1, show_progress=False)
    assert_same_store(one, tiny_store)
    split = tmp_path / "split.zarr"
    generate(split, tiny_config, workers=1, shard=(1, 2), show_progress=False)
    group = zarr.open_group(split, mode="r")
    done = group["done"][:]
    assert done[4:8].all() and not done[:4].any() and not done[8:].any()  # block 1 only
    generate(split, tiny_config, workers=2, shard=(0, 2), show_progress=False)
    assert_same_store(split, tiny_store)


def test_different_seed_gives_different_data(tiny_store, tiny_config, tmp_path):
    other = dataclasses.replace(tiny_config, seed=6, samples=4)
    path = tmp_path / "other.zarr"
    generate(path, other, show_progress=False)
    assert not np.array_equal(store_arrays(path)["joints"], store_arrays(tiny_store)["joints"][:4])


@pytest.mark.slow
@pytest.mark.parametrize(
    "how, group",
    [(signal.SIGINT, True), (signal.SIGKILL, True), (signal.SIGTERM, False)],
    ids=["interrupt", "kill", "terminate-the-parent-alone"],
)
def test_resume_after_a_stopped_run_gives_the_identical_store(how, group, tiny_store, tiny_config, tmp_path):
    config_file = tmp_path / "config.yaml"
    config_file.write_text("block_size: 4\n")
    path = tmp_path / "resumed.zarr"
    cmd = generate_command(path, tiny_config, "--config", str(config_file))
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    deadline = time.time() + 120
    while time.time() < deadline:  # wait for the first block to land, then stop it mid-way
        if (path / "done").exists() and zarr.open_group(path, mode="r")["done"][:].any():
            break
        time.sleep(0.05)
    if group:  # Ctrl-C in a terminal signals every process of the command
        os.killpg(proc.pid, how)
    else:  # `kill PID` of the command: its workers must stop too, not run on as orphans
        os.kill(proc.pid, how)
    proc.wait(timeout=60)
    partial = zarr.open_group(path, mode="r")["done"][:]
    assert partial.any() and not partial.all(), "the run should have stopped part-way"
    if how != signal.SIGKILL:
        assert proc.returncode == 130
        # no worker outlives the command (a few seconds for them to write their part and exit)
        for _ in range(100):
            left = subprocess.run(
                ["ps", "-o", "pid=,args=", "-s", str(proc.pid)], capture_output=True, text=True
            )
            if not left.stdout.strip():
                break
            time.sleep(0.1)
        assert not left.stdout.strip(), f"processes of the stopped command still run: {left.stdout}"
    result = run_cli(*cmd[3:], timeout=300)  # the resume: forked (tests/cli.py)
    assert result.returncode == 0, result.stderr
    assert_same_store(path, tiny_store)


def test_hdf5_round_trip_is_lossless(tiny_store, tmp_path):
    h5 = tmp_path / "tiny.h5"
    export_hdf5(tiny_store, h5)
    back = tmp_path / "back.zarr"
    import_hdf5(h5, back)
    assert_same_store(back, tiny_store)
    a, b = zarr.open_group(tiny_store, mode="r"), zarr.open_group(back, mode="r")
    assert a.attrs.asdict() == b.attrs.asdict()
    with pytest.raises(ValueError, match="never overwrites"):
        export_hdf5(tiny_store, h5)


def test_info_and_show(tiny_store, tmp_path):
    text = summary(tiny_store)
    assert "12 of 12 done" in text and "rejection" in text and "margin" in text and "visibility" in text
    out = tmp_path / "sample.png"
    show(tiny_store, 3, out)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="out of range"):
        show(tiny_store, 12, out)


def snapshot(path):
    return {p: p.stat().st_mtime_ns for p in path.rglob("*")}


@pytest.mark.parametrize(
    "args,message",
    [
        (["info", "/nonexistent/data.zarr"], "does not exist"),
        (["generate", "--out", "{tmp}/x.zarr", "--samples", "0"], "samples must be a positive integer"),
        (["generate", "--out", "{tmp}/x.zarr", "--samples", "-3"], "samples must be a positive integer"),
        (["generate", "--out", "{tmp}/x.zarr", "--samples", "4", "--shard", "2/2"], "need 0 <= K < M"),
        (["generate", "--out", "{tmp}/x.zarr", "--samples", "4", "--shard", "one"], "must look like K/M"),
        (
            ["generate", "--out", "{tmp}/x.zarr", "--samples", "4", "--config", "{tmp}/camera.yaml"],
            "inside the table",
        ),
        (
            ["generate", "--out", "{tmp}/x.zarr", "--samples", "4", "--config", "{tmp}/reach.yaml"],
            "out of reach",
        ),
        (
            ["generate", "--out", "{tmp}/x.zarr", "--samples", "4", "--config", "{tmp}/typo.yaml"],
            "unknown key",
        ),
        (
            ["generate", "--out", "{tmp}/x.zarr", "--samples", "4", "--config", "{tmp}/empty.yaml"],
            "randomize.table_mm range 10..-10 is empty",
        ),
        (["generate", "--out", "/nonexistent/x.zarr", "--samples", "4"], "does not exist"),
        (["show", "{tmp}/plain", "--index", "0", "--out", "{tmp}/a.png"], "not a zarr v3 dataset"),
    ],
)
def test_bad_input_fails_with_one_clear_message(args, message, tmp_path):
    (tmp_path / "camera.yaml").write_text("sim: {camera: {height_above_floor: 0.7, distance: 0.6}}\n")
    (tmp_path / "reach.yaml").write_text("sim: {scene: {workspace_x: [-1.0, -0.9]}}\n")
    (tmp_path / "typo.yaml").write_text("sampling: {sigmaa: 0.1}\n")
    (tmp_path / "empty.yaml").write_text("randomize: {table_mm: [10, -10]}\n")
    (tmp_path / "plain").mkdir()
    args = [a.replace("{tmp}", str(tmp_path)) for a in args]
    result = run_cli(*args, timeout=60)
    assert result.returncode == 2
    assert message in result.stderr
    assert "Traceback" not in result.stderr
    assert not (tmp_path / "x.zarr").exists()


def test_existing_store_is_never_overwritten_or_changed(tiny_store, tiny_config, tmp_path):
    import shutil

    copy = tmp_path / "copy.zarr"
    shutil.copytree(tiny_store, copy)
    before = snapshot(copy)
    cmd = generate_command(copy, tiny_config)[3:]  # another config: automatic block size
    result = run_cli(*cmd, timeout=60)
    assert result.returncode == 2 and "another config" in result.stderr and "block_size" in result.stderr
    assert snapshot(copy) == before
    group = zarr.open_group(copy, mode="r+")
    group.attrs["schema_version"] = 99
    before = snapshot(copy)
    result = run_cli("info", str(copy), timeout=60)
    assert result.returncode == 2 and "schema version 99" in result.stderr
    result = run_cli(*generate_command(copy, tiny_config)[3:], timeout=60)
    assert result.returncode == 2 and "schema version 99" in result.stderr
    assert snapshot(copy) == before


def test_stop_mid_block_keeps_the_finished_samples_and_resume_completes(
    tiny_store, tiny_config, tmp_path, monkeypatch
):
    from clfnet.data import generate as gen

    path = tmp_path / "mid.zarr"
    gen.prepare(path, tiny_config)
    real, calls = gen.draw_sample, []

    def stop_after_six(*args):
        calls.append(args[1])
        if len(calls) == 6:  # the stop arrives while sample 5 (block 1, second sample) is drawn
            gen._Stop.requested = True
        return real(*args)

    monkeypatch.setattr(gen, "draw_sample", stop_after_six)
    monkeypatch.setattr(gen._Stop, "requested", False)
    gen.generate_blocks(str(path), [0, 1, 2], tiny_config)
    done = zarr.open_group(path, mode="r")["done"][:]
    np.testing.assert_array_equal(done, [True] * 6 + [False] * 6)  # block 1 half written
    monkeypatch.setattr(gen._Stop, "requested", False)
    calls.clear()
    gen.generate_blocks(str(path), [0, 1, 2], tiny_config)
    assert calls == list(range(6, 12))  # only the missing samples are drawn again
    assert_same_store(path, tiny_store)


def test_the_docs_document_every_schema_field():
    from pathlib import Path

    readme = (Path(__file__).parent.parent / "docs/dataset.md").read_text()
    section = readme[readme.index(f"### Dataset schema (version {store_mod.SCHEMA_VERSION})") :]
    table = section[section.index("| array |") :].split("\n\n")[0].splitlines()[2:]
    documented = {}
    for row in table:  # | `left`, `right` | uint8 | N x H x W x 3 | ... |
        names, dtype = [cell.strip() for cell in row.strip("|").split("|")][:2]
        for name in re.findall(r"`(\w+)`", names):
            documented[name] = dtype
    assert documented == {name: field.dtype for name, field in store_mod.SCHEMA.items()}


@pytest.mark.slow
def test_full_thesis_resolution_works(tmp_path):
    from clfnet.data.config import DatasetConfig, SimConfig
    from clfnet.data.generate import generate_blocks, prepare
    from clfnet.sim.scene import CameraConfig

    config = DatasetConfig(samples=2, seed=1, sim=SimConfig(camera=CameraConfig(width=1024, height=768)))
    assert config.block == 16  # about 128 MB of images per block
    path = tmp_path / "big.zarr"
    prepare(path, config)
    generate_blocks(str(path), [0], config)
    data = store_arrays(path)
    assert data["left"].shape == (2, 768, 1024, 3) and data["done"].all()
    assert (data["visibility"][data["present"]] > 0).any()


def test_a_lost_chunk_is_found_named_and_regenerated(tiny_store, tiny_config, tmp_path):
    import shutil

    from clfnet.data.datamodule import ClfDataModule, DataConfig

    path = tmp_path / "lost.zarr"
    shutil.copytree(tiny_store, path)
    (path / "clf" / "1").unlink()  # block 1 of the labels and of the left images
    (path / "left" / "1.0.0.0").unlink()
    assert "block 1: clf/1 missing" in one_error_line(run_cli("info", str(path)))  # not V = 0
    with pytest.raises(store_mod.StoreError, match="lost 2 chunk file"):
        ClfDataModule(DataConfig(path=str(path))).setup()
    proc = run_cli("verify", str(path))
    assert proc.returncode == 1
    assert proc.stdout.splitlines() == ["block 1: clf/1 missing", "block 1: left/1.0.0.0 missing"]
    timing = generate(path, tiny_config, show_progress=False)  # only block 1 is made again
    assert timing.samples == tiny_config.block and len(timing.lost) == 2
    assert_same_store(path, tiny_store)
    assert run_cli("verify", str(path), "--full").returncode == 0


def test_an_undecodable_chunk_is_one_line_and_repaired(tiny_store, tiny_config, tmp_path):
    import shutil

    path = tmp_path / "bad.zarr"
    shutil.copytree(tiny_store, path)
    chunk = path / "clf" / "2"
    chunk.write_bytes(chunk.read_bytes()[:5])  # cut short, as by a full disk
    # A real process: at its exit asyncio would report zarr's aborted reads, after the one line.
    cold = subprocess.run([sys.executable, "-m", "clfnet", "info", str(path)], capture_output=True, text=True)
    assert "clf does not decode" in one_error_line(cold)
    assert run_cli("verify", str(path)).returncode == 0  # present: only --full decodes
    proc = run_cli("verify", str(path), "--full", "--repair")
    assert proc.returncode == 1 and proc.stdout.startswith("block 2: clf/2 undecodable")
    assert generate(path, tiny_config, show_progress=False).samples == tiny_config.block
    assert_same_store(path, tiny_store)
