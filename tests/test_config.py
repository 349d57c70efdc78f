"""Configs: typed checks by dotted key, overrides, docs/training.md's reference, and every command's
bad-input path (one line on stderr, exit 2, no traceback)."""

import dataclasses
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from cli import clfnet
from helpers import one_error_line

from clfnet.config import ConfigError, build, parse_overrides
from clfnet.lit.config import TrainConfig, load_config
from clfnet.sweep import load_sweep

ROOT = Path(__file__).resolve().parents[1]


def test_values_are_checked_by_type_with_the_dotted_key():
    cases = [
        ({"trainer": {"max_epochs": "abc"}}, "trainer.max_epochs must be an integer, got 'abc'"),
        ({"trainer": {"progress_bar": 1}}, "trainer.progress_bar must be true or false"),
        ({"data": {"mode": 3}}, "data.mode must be a string"),
        ({"data": {"augment_config": {"scale": [1.0]}}}, "data.augment_config.scale must be a list of 2"),
        (
            {"data": {"augment_config": {"scale": [1.0, "x"]}}},
            "data.augment_config.scale[1] must be a number",
        ),
        ({"trainer": 3}, "trainer must be a mapping"),
        ({"loss": {"alpah": 1.0}}, "unknown key(s): loss.alpah"),
    ]
    for data, message in cases:
        with pytest.raises(ConfigError, match=re.escape(message)):
            build(TrainConfig, data)


def test_conversions_keep_what_the_value_means():
    config = build(
        TrainConfig,
        {
            "loss": {"alpha": 2},  # an int where a float is asked for
            "trainer": {"limit_train_batches": 5, "limit_val_batches": 0.25, "devices": "auto"},
            "model": {"trunk_size": None},
            "overfit": {"factor": 10},
            "data": {"augment_config": {"scale": [1, 1]}},
        },
    )
    assert config.loss.alpha == 2.0 and isinstance(config.loss.alpha, float)
    # Lightning reads an int as a number of batches and a float as a fraction: 5 must stay an int.
    assert config.trainer.limit_train_batches == 5 and isinstance(config.trainer.limit_train_batches, int)
    assert config.trainer.limit_val_batches == 0.25 and config.trainer.devices == "auto"
    assert config.overfit.factor == 10.0 and config.data.augment_config.scale == (1.0, 1.0)


def test_overrides_nest_and_parse_as_yaml():
    assert parse_overrides(["a.b=3", "a.c=x", "d=[1, 2]", "e=null"]) == {
        "a": {"b": 3, "c": "x"},
        "d": [1, 2],
        "e": None,
    }
    with pytest.raises(ConfigError, match="key=value"):
        parse_overrides(["trainer.max_epochs"])
    with pytest.raises(ConfigError, match="a is set to a value"):
        parse_overrides(["a=1", "a.b=2"])


def test_sweep_files_are_typed_too():
    with pytest.raises(ConfigError, match="trials must be an integer, got 'abc'"):
        load_sweep(ROOT / "sweeps/default.yaml", parse_overrides(["trials=abc"]))
    assert load_sweep(ROOT / "sweeps/default.yaml", {"trials": 3}).trials == 3


def test_the_documented_configuration_block_is_every_key_at_its_default():
    text = (ROOT / "docs/training.md").read_text()
    section = text[text.index("## Configuration") :]
    block = re.search(r"```yaml\n(.*?)```", section, re.S).group(1)
    data = yaml.safe_load(block)
    assert build(TrainConfig, data) == TrainConfig()

    def keys(d, prefix=""):
        return {
            k2
            for k, v in d.items()
            for k2 in (keys(v, f"{prefix}{k}.") if isinstance(v, dict) else [prefix + k])
        }

    assert keys(data) == keys(dataclasses.asdict(TrainConfig()))  # none missing, none extra


def test_every_recipe_in_configs_builds():
    for path in sorted((ROOT / "configs").glob("*.yaml")):
        load_config(path)
    assert load_config(ROOT / "configs/cpu.yaml", {"data": {"mode": "mono"}}).data.mode == "mono"


def test_the_configs_a_user_trains_by_name_build_the_grasp_head_and_the_thesis_configs_its_own():
    from types import SimpleNamespace

    from clfnet.data.config import DatasetConfig
    from clfnet.lit.run import build_module

    data = SimpleNamespace(dataset_config=DatasetConfig(samples=1))  # the network needs no store
    grasp = ["default", "cpu", "learn-grasp", "demo"]
    for name in grasp + ["thesis", "learn-thesis", "learn-thesis-state", "overfit"]:
        config = load_config(ROOT / f"configs/{name}.yaml", {"model": {"init": "none"}})
        module = build_module(config, data)
        expected = "grasp" if name in grasp else "thesis"
        assert config.model.head == expected and module.hparams.head == expected, name
        assert type(module.model).__name__ == ("GraspRegressor" if name in grasp else "ClfRegressor"), name
    assert load_config().model.head == "grasp" and load_config().model.refine  # the key's own default
    sweep = load_sweep(ROOT / "sweeps/default.yaml")
    assert load_config(ROOT / sweep.base_config).model.head == "grasp"  # the sweep tunes the head that servos
    assert set(sweep.space) >= {"loss.alpha", "loss.beta", "loss.gamma", "loss.dtheta", "optim.lr"}
    # make sweep-recipe's top rung is make learn-cpu's recipe at its own budget, trial 0 its values
    recipe = load_sweep(ROOT / "sweeps/recipe.yaml")
    base = load_config(ROOT / recipe.base_config)
    make_recipe = re.search(r"^RECIPE\s*\?=\s*(\S+)", (ROOT / "Makefile").read_text(), re.M)[1]
    assert recipe.base_config == make_recipe and recipe.baseline and recipe.rungs
    assert (recipe.budget().max_epochs, recipe.budget().limit_train) == (base.trainer.max_epochs, None)
    assert base.data.limit_train is None and recipe.space == sweep.space


BAD_INPUTS = [
    (["sweep", "--config", "sweeps/default.yaml", "--set", "trials=abc"], "trials must be an integer"),
    (["fit", "--config", "configs/cpu.yaml", "--set", "trainer.max_epochs=abc"], "trainer.max_epochs"),
    (["overfit", "--config", "configs/overfit.yaml", "--set", "loss.alpah=1"], "loss.alpah"),
    (["fit", "--config", "configs/missing.yaml"], "relative to the current folder"),
    (["evaluate", "--set", "time_limit=abc"], "episode.time_limit must be a number"),
    (["compare", "--config", "configs/cpu.yaml", "--set", "data.batch_size=many"], "data.batch_size"),
    (["generate", "--out", "x.zarr", "--config", "BAD_DATASET"], "sampling.sigma must be a number"),
    (["info", "missing.zarr"], "no dataset at missing.zarr"),
    (["show", "missing.zarr", "--index", "0", "--out", "x.png"], "no dataset at missing.zarr"),
    (["verify", "missing.zarr"], "no dataset at missing.zarr"),
    (["export-hdf5", "missing.zarr", "x.h5"], "no dataset at missing.zarr"),
    (["import-hdf5", "missing.h5", "x.zarr"], "no HDF5 file at missing.h5"),
    (["inspect", "../x"], "is not an MLflow run id"),
    (["evaluate", "--controller", "learned"], "needs --checkpoint"),
    (
        ["evaluate", "--controller", "learned", "--checkpoint", "missing.ckpt"],
        "no checkpoint at missing.ckpt",
    ),
    (["sweep", "--workers", "0"], "workers must be at least 1"),
    (["generate", "--out", "x.zarr", "--samples", "0"], "samples must be a positive integer"),
    (["generate", "--out", "x.zarr", "--samples", "4", "--shard", "3/2"], "shard"),
]


@pytest.mark.parametrize("argv, message", BAD_INPUTS, ids=[" ".join(a[:1] + a[-1:]) for a, _ in BAD_INPUTS])
def test_bad_input_is_one_line_and_exit_2(argv, message, tmp_path):
    bad = tmp_path / "dataset.yaml"
    bad.write_text("samples: 4\nsampling: {sigma: abc}\n")
    argv = [str(bad) if a == "BAD_DATASET" else a for a in argv]
    env = {**os.environ, "MLFLOW_TRACKING_URI": f"sqlite:///{tmp_path}/mlflow.db"}
    proc = clfnet(*argv, cwd=ROOT, env=env, timeout=120)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2, proc.stderr
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert lines[0].startswith(f"clfnet {argv[0]}: error:") and message in lines[0], lines[0]
    assert not (ROOT / "x.zarr").exists()


def test_python_dash_m_clfnet_is_the_same_one_line_in_a_process_of_its_own(tmp_path):
    # The test above forks its commands from preloaded modules (tests/cli.py); this one is the
    # entry point users type, from a cold start.
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "clfnet",
            "fit",
            "--config",
            "configs/cpu.yaml",
            "--set",
            "trainer.max_epochs=abc",
        ],
        cwd=ROOT,
        env={**os.environ, "MLFLOW_TRACKING_URI": f"sqlite:///{tmp_path}/mlflow.db"},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2 and proc.stdout == "", proc.stderr
    (line,) = proc.stderr.strip().splitlines()
    assert line.startswith("clfnet fit: error:") and "trainer.max_epochs" in line


def test_a_key_added_at_its_default_leaves_the_run_names_as_they_were():
    """A run trained before ``model.refine`` existed is found again by its config: the hash of a
    config with every added key at its default is the hash of the config without them."""
    import hashlib
    import json

    from clfnet.migrations import RUN_NAME_KEYS_ADDED

    config = load_config(overrides={"model": {"head": "grasp", "refine": False}})  # as before refine
    d = config.to_dict()
    d["run"] = {"experiment": d["run"]["experiment"]}
    del d["trainer"]["progress_bar"]
    for section, key, _ in RUN_NAME_KEYS_ADDED:
        del d[section][key]
    assert config.fingerprint() == hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()
    refined = load_config()  # refine is on by default since issue 25
    assert refined.model.refine and refined.run_name() != config.run_name()  # part of what the run is


def test_every_recipe_states_only_what_it_changes_from_what_it_inherits():
    from clfnet.config import flatten, load_yaml

    for path in sorted((ROOT / "configs").glob("*.yaml")):
        own = load_yaml(path)
        base = own.pop("base", None)
        inherited = flatten(dataclasses.asdict(load_config(path.parent / base) if base else TrainConfig()))
        resolved = flatten(dataclasses.asdict(load_config(path)))
        for key in flatten(own):
            assert resolved[key] != inherited.get(key), f"{path.name}: {key} repeats what it inherits"
    overfit = load_yaml(ROOT / "configs/overfit.yaml")
    assert "val_path" not in overfit["data"]  # an overfit run has no validation, and needs no store for it


#: make learn-cpu's run names are hashes of these (with the dataset's): the recipes composed by
#: base: must resolve to exactly the configs they were before (db5cdb7), on a CPU with bf16 and without.
LEARN_CPU_FINGERPRINTS = {
    ("learn-grasp", None): "4a70e61ce7ab",
    ("learn-grasp", "amx_bf16"): "2bcc0dff9ad7",
    # make learn-cpu's recipe since issue 37 (the Makefile's RECIPE; run grasp-stereo-fe84c2af0b)
    ("learn-grasp-tool", None): "1a11b17de2cc",
    ("learn-grasp-tool", "amx_bf16"): "daa5030d609d",
    ("learn-thesis", None): "f89782821cb5",
    ("learn-thesis-state", None): "429f6a8b27e1",
    ("cpu", None): "bf53ae2961c4",
    ("default", None): "e2aac29676f1",
}


def test_the_composed_recipes_keep_the_run_names_of_make_learn_cpu(monkeypatch):
    import clfnet.lit.config as lit_config

    for (name, bf16), fingerprint in LEARN_CPU_FINGERPRINTS.items():
        monkeypatch.setattr(lit_config, "cpu_bf16", lambda bf16=bf16: bf16)
        assert load_config(ROOT / f"configs/{name}.yaml").fingerprint()[:12] == fingerprint, (name, bf16)


def test_config_show_prints_the_resolved_recipe_and_where_each_value_came_from():
    result = clfnet("config", "show", "configs/cpu.yaml", "--set", "data.mode=mono", cwd=ROOT)
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    for line in (
        "  path: data/cpu.zarr  # configs/cpu.yaml",
        "  batch_size: 32  # configs/learn-grasp.yaml",
        "  trunk_size: 128  # configs/default.yaml",
        "  mode: mono  # --set",
        "  alpha: 1.0  # default",
    ):
        assert line in lines, result.stdout
    # What it prints is the config itself: read back, it builds the same TrainConfig.
    data: dict = {}
    for line in lines[1:]:
        text = line.split("  # ")[0]
        if not line.startswith(" "):
            section, _, value = text.partition(":")
            data[section] = yaml.safe_load(value) if value.strip() else {}
            continue
        key, _, value = text.strip().partition(": ")
        node = data[section]
        *parents, leaf = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = yaml.safe_load(value)
    assert build(TrainConfig, data) == load_config(ROOT / "configs/cpu.yaml", {"data": {"mode": "mono"}})


def test_a_base_that_loops_or_is_missing_is_one_line_and_exit_2(tmp_path):
    (tmp_path / "a.yaml").write_text("base: b.yaml\n")
    (tmp_path / "b.yaml").write_text("base: a.yaml\n")
    (tmp_path / "c.yaml").write_text("base: missing.yaml\ntrainer: {max_epochs: 2}\n")
    for name, message in (("a.yaml", "its base chain comes back to itself"), ("c.yaml", "no config file at")):
        result = clfnet("fit", "--config", str(tmp_path / name), cwd=tmp_path)
        assert message in one_error_line(result, "fit")
    assert not (tmp_path / "runs").exists()
