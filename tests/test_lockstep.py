"""Episodes in lockstep (issue 34): K episodes stepped together, the network called once per step
for all of them, give the outcomes of the one-at-a-time loop on the same scenes."""

import pytest
from helpers import DATASET, oracle, tiny_module

from clfnet.control.controllers import LearnedController, TeacherForced
from clfnet.control.episode import EpisodeConfig
from clfnet.control.fusion import FusionConfig
from clfnet.control.runner import Evaluation

#: Long enough for the oracle to reach some of the scenes (a random network reaches none).
CONFIG = EpisodeConfig(time_limit=4.0)
#: Row fields that are not the episode's outcome: the wall time it took.
NOT_OUTCOME = ("timing",)


def rows(controller, tmp_path, name, config=CONFIG, **settings):
    evaluation = Evaluation(DATASET, 5, tmp_path / name, config=config, record=1, progress=False, **settings)
    return evaluation.run(controller).rows


def outcome(row):
    return {k: v for k, v in row.items() if k not in NOT_OUTCOME}


def test_the_oracle_in_lockstep_is_the_oracle_one_at_a_time(tmp_path):
    # The oracle's answers do not depend on a batch: every field but the timing is equal.
    alone = rows(oracle(), tmp_path, "alone")
    together = rows(oracle(), tmp_path, "together", lockstep=3)
    assert [r["index"] for r in together] == list(range(5))
    assert [outcome(r) for r in together] == [outcome(r) for r in alone]
    assert any(r["reached"] for r in alone)
    assert len({r["steps"] for r in alone}) > 1  # episodes of different lengths: lanes refill unevenly
    assert (tmp_path / "together" / "episode_000.gif").is_file()


def test_lockstep_workers_give_the_rows_of_one_process(tmp_path):
    alone = rows(oracle(), tmp_path, "alone", lockstep=2)
    pooled = rows(oracle(), tmp_path, "pooled", lockstep=2, workers=2)
    assert [outcome(r) for r in pooled] == [outcome(r) for r in alone]


def counted(controller: LearnedController) -> list[int]:
    """The batch size of every call of ``controller``'s network, as it makes them."""
    batches, forward = [], controller.module.model.forward

    def forward_counted(images, descriptor, *rest):
        batches.append(len(descriptor))
        return forward(images, descriptor, *rest)

    controller.module.model.forward = forward_counted
    return batches


@pytest.mark.parametrize("variant", ["plain", "fused", "far-yaw", "episode-presence", "teacher"])
def test_a_learned_controller_in_lockstep_makes_one_call_per_step(tmp_path, variant):
    module = tiny_module()
    learned = LearnedController(module, DATASET)
    controller = {
        "plain": learned,
        "fused": learned.fused(FusionConfig()),
        "far-yaw": learned.holding_yaw("far", far_m=0.3),  # each lane holds its own cubes' yaws
        "episode-presence": learned.holding_presence("episode"),  # and its own episode's logits
        "teacher": TeacherForced(learned, oracle()),
    }[variant]
    short = EpisodeConfig(time_limit=1.0)
    alone = rows(controller, tmp_path, "alone", short)
    batches = counted(learned)
    together = rows(controller, tmp_path, "together", short, lockstep=3)
    assert max(batches) == 3 and sum(batches) == sum(r["steps"] for r in together)
    assert len(batches) < sum(batches)  # fewer calls than observations: they were batched
    for a, b in zip(alone, together, strict=True):
        # Batched float32 differs from batch 1 in the last bits: the same outcome, errors equal
        # to far below the reach test's 2 cm.
        assert (a["outcome"], a["reached"], a["grasped"], a["steps"]) == (
            b["outcome"],
            b["reached"],
            b["grasped"],
            b["steps"],
        )
        assert b["position_error"] == pytest.approx(a["position_error"], abs=1e-5)
        assert b["V_pred"] == pytest.approx(a["V_pred"], rel=1e-4, abs=1e-6)


def test_lockstep_is_checked(tmp_path):
    with pytest.raises(ValueError, match="lockstep must be a positive integer"):
        Evaluation(DATASET, 2, tmp_path / "x", lockstep=0).run(oracle())
    assert not (tmp_path / "x").exists()
