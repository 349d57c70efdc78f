"""A full disk (issue 12, item 11), on a real small tmpfs: generation and evaluation end with one
line, keep what they finished, and resume to the result of a run that had room."""

import json
import shutil
import subprocess

import pytest
from cli import clfnet
from helpers import assert_same_store, generate_command, one_error_line

from clfnet.data import store as store_mod

pytestmark = pytest.mark.slow


@pytest.fixture
def small_disk(tmp_path, request):
    """A tmpfs of ``request.param`` (mounting one needs root, as on this project's machines)."""
    mount = tmp_path / "disk"
    mount.mkdir()
    options = f"size={request.param}"
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(mount)], capture_output=True)
    if proc.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {proc.stderr.decode().strip()}")
    yield mount
    subprocess.run(["umount", "-l", str(mount)], check=True)


@pytest.mark.parametrize("small_disk", ["600k"], indirect=True)
def test_generation_on_a_full_disk_keeps_its_blocks_and_resumes(small_disk, tiny_config, tmp_path):
    config = tmp_path / "dataset.yaml"
    config.write_text("block_size: 4\n")
    cmd = generate_command(small_disk / "data.zarr", tiny_config, "--config", str(config), "--workers", "2")
    cmd[cmd.index("--samples") + 1] = "64"  # about 1.2 MB: twice the disk
    full = clfnet(*cmd[3:])  # forked (tests/cli.py)
    line = one_error_line(full, "generate")
    assert "No space left on device" in line and "rerun the same command" in line
    group = store_mod.open_store(small_disk / "data.zarr", check_chunks=False)
    done = group["done"][:]
    assert 0 < done.sum() < 64 and not store_mod.verify(group, small_disk / "data.zarr", full=True)
    # More room (the store moved to a bigger disk): the rerun finishes it, as one uninterrupted run.
    moved = tmp_path / "data.zarr"
    shutil.copytree(small_disk / "data.zarr", moved)
    cmd[cmd.index("--out") + 1] = str(moved)
    assert clfnet(*cmd[3:]).returncode == 0
    reference = tmp_path / "reference.zarr"
    cmd[cmd.index("--out") + 1] = str(reference)
    assert clfnet(*cmd[3:]).returncode == 0
    assert_same_store(moved, reference)


@pytest.mark.parametrize("small_disk", ["8k"], indirect=True)  # room for about 4 of the 12 episodes
def test_an_evaluation_on_a_full_disk_keeps_its_episodes_and_resumes(small_disk, tmp_path):
    args = "evaluate --controller oracle --episodes 12 --record 0 --no-mlflow --quiet --set time_limit=1.0"

    def evaluate(out):  # forked (tests/cli.py)
        return clfnet(*args.split(), "--out", out, timeout=600)

    assert "No space left on device" in one_error_line(evaluate(small_disk), "evaluate")
    (log,) = small_disk.glob("*/episodes.jsonl")
    kept = log.read_text().splitlines()
    assert 2 <= len(kept) < 13  # the header and the episodes that fitted (the last may be cut)
    shutil.copytree(small_disk, tmp_path / "more-room")  # the same folder on a disk with room
    assert evaluate(tmp_path / "more-room").returncode == 0
    assert evaluate(tmp_path / "reference").returncode == 0

    def rows(out):
        (log,) = out.glob("*/episodes.jsonl")
        return [
            {k: v for k, v in json.loads(x).items() if k != "timing"} for x in log.read_text().splitlines()
        ]

    assert rows(tmp_path / "more-room") == rows(tmp_path / "reference")
