"""What is compared and how it runs: the two variants (``plan``), the checks made before anything
trains (the budget, the scenes), then every variant x seed trained (or its finished run reused),
driven in the held-out scenes and logged, and the report written."""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from clfnet.compare.estimate import estimate
from clfnet.compare.report import LOOP_METRICS, VAL_METRICS, write_report
from clfnet.compare.stats import ALPHA, min_pairs, where
from clfnet.config import build, differences, merge
from clfnet.tracking import Tracking, flatten, resolve_tracking_uri

MODES = ("stereo", "mono")


@dataclass(frozen=True)
class Variant:
    """One side of the comparison: a config and what this side sets on it."""

    name: str  # grasp-stereo, or the config's file name
    label: str  # what the answer calls it: stereo, or the name
    config_path: str
    overrides: dict


def plan(config_paths: list[str], vary: list[str] | None, overrides: dict) -> tuple[list[Variant], list[str]]:
    """The two variants and the variant axis (the keys they may differ in). Bad input (a third
    config, two configs differing outside ``vary`` or not at all) fails here, in one line."""
    from clfnet.lit.config import load_config

    if len(config_paths) == 1:
        (path,) = config_paths
        if vary:
            raise ValueError(
                "--vary is for two --config files; one config compares its stereo and mono models"
            )
        head = load_config(path, overrides).model.head  # a bad config fails before anything runs
        return [Variant(f"{head}-{m}", m, path, {"data": {"mode": m}}) for m in MODES], ["data.mode"]
    if len(config_paths) != 2:
        raise ValueError(
            f"compare takes one --config (its stereo against its mono model) or two (A against B), "
            f"got {len(config_paths)}"
        )
    configs = [dataclasses.asdict(load_config(p, overrides)) for p in config_paths]
    differ = differences(*configs)
    a, b = (flatten(c) for c in configs)
    if not differ:
        raise ValueError(f"{config_paths[0]} and {config_paths[1]} train the same model: nothing to compare")
    shown = ", ".join(f"{k} ({a.get(k)!r} against {b.get(k)!r})" for k in differ)
    if not vary:
        raise ValueError(
            f"the two --config files differ in {shown}: name the variant axis with --vary KEY[,KEY]"
        )
    outside = [k for k in differ if not any(k == v or k.startswith(v + ".") for v in vary)]
    if outside:
        shown = ", ".join(f"{k} ({a.get(k)!r} against {b.get(k)!r})" for k in outside)
        raise ValueError(
            f"the two --config files differ in more than --vary {','.join(vary)}: also in {shown}"
        )
    names = [Path(p).stem for p in config_paths]
    if names[0] == names[1]:
        names = [f"{n}-{side}" for n, side in zip(names, "ab", strict=True)]
    return [Variant(n, n, p, {}) for n, p in zip(names, config_paths, strict=True)], list(vary)


def check_budget(seeds: int, episodes: int, workers: int) -> None:
    if seeds < 1 or episodes < 1 or workers < 1:
        raise ValueError(
            f"--seeds, --episodes and --workers must be at least 1, got {seeds}, {episodes}, {workers}"
        )
    need = min_pairs()
    if seeds * episodes < need or episodes < 2:
        raise ValueError(
            f"--episodes {episodes} x --seeds {seeds} = {seeds * episodes} scene x seed pair(s): the exact McNemar "
            f"test cannot reach p < {ALPHA} with fewer than {need} (even if all went one way), and the "
            f"interval needs 2 scenes: give --episodes {max(2, math.ceil(need / seeds))} or more"
        )


def scene_config(dataset) -> dict:
    """What draws a dataset's closed-loop scenes: the simulated lab and the sampling."""
    return {"sim": dataset.sim.to_dict(), "sampling": dataclasses.asdict(dataset.sampling)}


def check_scenes(configs) -> object:
    """The dataset config both variants trained for (they drive its held-out scenes); two
    stores that draw different scenes are refused: each model would drive scenes the other
    was not trained for."""
    from clfnet.data import store as store_mod

    datasets = []
    for cfg in configs:
        path = Path(cfg.data.path)
        if not path.exists():
            raise ValueError(
                f"data.path {path} does not exist: make it with `clfnet generate` (`make data-learn`)"
            )
        datasets.append(store_mod.config_of(store_mod.open_store(path)))
    differ = differences(scene_config(datasets[0]), scene_config(datasets[-1]))
    if differ:
        raise ValueError(
            f"the variants were trained for different scenes ({configs[0].data.path} and {configs[-1].data.path} "
            f"differ in {', '.join(differ)}): each would drive scenes the other was not trained for"
        )
    return datasets[0]


def compare(
    config_paths: list[str],
    seeds: int,
    episodes: int,
    overrides: dict,
    episode_overrides: dict,
    out_dir: str | Path,
    tracking_uri: str | None = None,
    workers: int = 1,
    vary: list[str] | None = None,
    say=None,
) -> dict:
    """Train, evaluate and compare the variants of ``config_paths`` (see the module's docstring);
    ``say`` gets the time estimate and the progress (default: stderr)."""
    from clfnet.control.episode import EpisodeConfig
    from clfnet.lit.config import load_config

    say = say or (lambda line: print(line, file=sys.stderr, flush=True))
    check_budget(seeds, episodes, workers)
    episode = build(EpisodeConfig, episode_overrides, where="episode")
    episode.check()
    variants, axis = plan(config_paths, vary, overrides)
    jobs = []
    for variant in variants:
        for seed in range(seeds):
            extra = merge(variant.overrides, {"trainer": {"seed": seed, "progress_bar": False}})
            jobs.append((variant, seed, load_config(variant.config_path, merge(overrides, extra))))
    dataset = check_scenes([cfg for _, seed, cfg in jobs if seed == 0])
    base = jobs[0][2]
    tracking = Tracking(resolve_tracking_uri(tracking_uri or base.run.tracking_uri, base.run.root))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    say(estimate(jobs, episodes, episode, dataset, out, workers))
    rows, episodes_of = [], {}
    for n, (variant, seed, cfg) in enumerate(jobs, 1):
        row, episodes_of[variant.name, seed] = train_and_drive(
            variant, seed, cfg, tracking, out, episodes, episode, workers
        )
        rows.append(row)
        say(
            f"compare: {n}/{len(jobs)} {variant.name} seed {seed}: reach {row['reach_rate']:.0%}, "
            f"grasp {row['grasp_rate']:.0%}"
        )
    views = None
    if all(cfg.model.head == "grasp" for _, _, cfg in jobs):
        views = where(jobs, rows, episodes_of, out, dataset, episodes, episode)
    return write_report(
        rows, episodes_of, views, out, tracking, base.run.experiment, config_paths, axis, episodes
    )


def train_and_drive(
    variant, seed: int, cfg, tracking: Tracking, out: Path, episodes: int, episode, workers: int
):
    """One variant at one training seed: its fit (a finished one is reported, not retrained), its
    evaluation in the held-out scenes and that evaluation's MLflow run. The variant's row of the
    report, and its episodes."""
    from clfnet.control.controllers import LearnedController
    from clfnet.control.runner import Evaluation
    from clfnet.control.tracking import log_to_mlflow
    from clfnet.lit.run import fit

    if resolve_tracking_uri(cfg.run.tracking_uri, cfg.run.root) != tracking.uri:
        cfg.run.tracking_uri = tracking.uri  # the children go where their parent run goes
    start = time.perf_counter()
    trained = fit(cfg)
    run = tracking.client.get_run(trained.run_id)
    seconds = time.perf_counter() - start
    if trained.already_finished:  # what training took when it ran
        seconds = (run.info.end_time - run.info.start_time) / 1000
    checkpoint = trained.best_checkpoint or trained.last_checkpoint
    row = {
        "variant": variant.name,
        "label": variant.label,
        "head": cfg.model.head,
        "mode": cfg.data.mode,
        "seed": seed,
        "run_id": trained.run_id,
        "checkpoint": checkpoint,
        "train_s": seconds,
        **{k: run.data.metrics.get(k) for k in VAL_METRICS},
    }
    controller = LearnedController.load(checkpoint)
    folder = out / f"{variant.name}-seed{seed}"
    evaluation = Evaluation(
        controller.dataset, episodes, folder, config=episode, record=1, progress=False, workers=workers
    )
    evaluated = evaluation.run(controller)
    summary = evaluated.summary
    row["evaluation_run_id"], _ = log_to_mlflow(summary, folder, tracking.uri, trained.run_id, evaluated.rows)
    row.update({k: summary.get(k) for k in LOOP_METRICS})
    row.update({f"unreached_{c}": k for c, k in summary["failure_classes"].items()})
    row["inference_hz"] = 1000 / summary["step_ms"]["inference"]
    row["loop_hz"] = summary["control_rate_hz"]
    row["scene_seed"], row["scenes"] = summary["seed"], summary["scenes"]
    return row, evaluated.rows
