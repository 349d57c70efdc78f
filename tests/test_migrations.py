"""clfnet.migrations: files of clfnet's earlier formats load as today's, and each default lives
once (the constructors of modules and models declare none of their own)."""

import inspect

import torch
from helpers import DATASET, tiny_module

from clfnet import migrations
from clfnet.lit.checkpoints import load_module
from clfnet.lit.module import ClfLitModule


def as_before_the_keys_existed(module) -> dict:
    """``module``'s checkpoint as the first clfnet versions wrote it: none of the keys added since
    (where the module has the value those versions meant), the removed ones, the old weight names."""
    hparams = dict(module.hparams)
    for key, value, _ in migrations.CHECKPOINT_KEYS_ADDED:
        if key != "dataset" and hparams[key] == value:
            del hparams[key]
    hparams["top_k"] = 20
    renamed = {new: old for old, new in migrations.STATE_DICT_RENAMED.items()}
    state = {}
    for key, value in module.state_dict().items():
        new = next((n for n in renamed if key.startswith(n)), None)
        state[renamed[new] + key[len(new) :] if new else key] = value
    return {"hyper_parameters": hparams, "state_dict": state}


def test_a_checkpoint_of_the_first_format_loads_and_gives_the_same_outputs(tmp_path):
    torch.manual_seed(0)
    module = tiny_module(model={"head": "thesis", "pool": "avg", "refine": False}).eval()
    old = as_before_the_keys_existed(module)
    assert "head" not in old["hyper_parameters"] and "model.backbone.conv1.weight" in old["state_dict"]
    torch.save(old, tmp_path / "old.ckpt")
    loaded = load_module(tmp_path / "old.ckpt").eval()
    assert loaded.hparams["head"] == "thesis" and "top_k" not in loaded.hparams
    images, joints = torch.randn(2, 2, 3, 32, 32), torch.randn(2, 6, dtype=torch.float64)
    with torch.no_grad():
        torch.testing.assert_close(loaded(images, joints)[0], module(images, joints)[0], rtol=0, atol=0)


def test_a_dataset_from_before_the_approach_scale_is_isotropic():
    dataset = {**DATASET.to_dict()}
    del dataset["approach_scale"]
    hparams = migrations.checkpoint_hparams({"mode": "stereo", "dataset": dataset})
    assert hparams["dataset"]["approach_scale"] == dataset["position_scale"]
    assert migrations.checkpoint_hparams({"mode": "stereo"})["dataset"] is None  # the default scene


def test_no_constructor_declares_a_default_for_a_configured_value():
    from clfnet.models.encoder import ImageEncoder, build_backbone
    from clfnet.models.grasp import GraspRegressor
    from clfnet.models.regressor import ClfRegressor

    for built in (
        ClfLitModule.__init__,
        GraspRegressor.__init__,
        ClfRegressor.__init__,
        ImageEncoder.__init__,
    ):
        defaults = [p.name for p in inspect.signature(built).parameters.values() if p.default is not p.empty]
        assert defaults == [], (built.__qualname__, defaults)
    assert all(p.default is p.empty for p in inspect.signature(build_backbone).parameters.values())
    # The module takes exactly what a config gives it, and every key a checkpoint may lack.
    arguments = set(inspect.signature(ClfLitModule.__init__).parameters) - {"self"}
    assert set(tiny_module().hparams) == arguments
    assert {key for key, _, _ in migrations.CHECKPOINT_KEYS_ADDED} <= arguments


def test_an_episode_row_of_the_first_logs_reads_as_today_s():
    from clfnet.control.episode import EpisodeConfig
    from clfnet.control.stats import classify

    row = {"index": 0, "reached": False, "outcome": "timeout", "grasped": False}
    new = migrations.episode_row(row, classify(EpisodeConfig()))
    assert (
        new["grasp_attempted"] is False and new["shadow_cosine"] == [] and new["failure"] == "stopped_short"
    )
    assert new["calibration_deg"] == [] and new["table_offset_m"] is None  # it corrected and measured nothing
    new["calibration_deg"].append(1.0)  # each row its own list, not the defaults'
    assert migrations.episode_row(row, classify(EpisodeConfig()))["calibration_deg"] == []
    assert (
        migrations.episode_row({**row, "failure": "estimate"}, classify(EpisodeConfig()))["failure"]
        == "estimate"
    )
    assert migrations.episodes_header({"controller": "oracle", "episode": {"time_limit": 5.0}}) == {
        "controller": "oracle",
        "weights_sha256": None,
        # rendered at full resolution then, with no barrier on the table, no settle after a reach
        "episode": {
            "render_scale": 1,
            "table_barrier": 0.0,
            "table_margin": 0.005,
            "settle_time": 0.0,
            "time_limit": 5.0,
        },
    }
