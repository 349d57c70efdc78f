"""Two variants trained alike and driven in the same scenes, compared scene by scene
(``clfnet compare``, ``make compare``).

One ``--config``: its stereo and its mono model (the variant axis ``data.mode``). Two: the two
configs, which may differ only in the keys ``--vary`` names (two heads, two precisions, with
and without temporal fusion). Each variant trains with the same training seeds on the same
data, is measured on the same validation split and drives the same held-out scenes; so every
scene x seed gives a pair of outcomes, and the paired statistics (``paired_difference``) say
how far apart the variants are, with an interval, and how small a difference this budget could
have found. Where a second view should help is binned by ``clfnet.viewbins``.

A variant's training is an ordinary run of its config (``trainer.seed`` and, on the mode axis,
``data.mode`` set): the stereo run of seed 0 is the run ``clfnet fit --config`` makes, so a model
``make learn-cpu`` trained is reported, not trained again; trainings and evaluations resume, so an
interrupted compare continues where it stopped. The results go to ``report.md``, ``rows.json``,
``paired.csv`` and ``compare.png`` and to an MLflow parent run whose children are the training and
the evaluation runs, with the paired table (one row per scene x seed x variant).
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from clfnet.config import build, merge
from clfnet.tracking import PARENT_TAG, Tracking, flatten, log_table, resolve_tracking_uri

VAL_METRICS = ("val/mse_V", "val/mse_dV", "val/cosine", "val/descent_fraction", "val/position_error_m")
LOOP_METRICS = (
    "reach_rate",
    "grasp_rate",
    "V_decrease_fraction",
    "shadow_cosine_mean",
    "shadow_target_error_median_m",
)
MODES = ("stereo", "mono")
OUTCOMES = ("reached", "grasped")
ALPHA = 0.05  # the tests' level, two-sided
PAIRED_TABLE = "paired_episodes.json"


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
    a, b = (flatten(dataclasses.asdict(load_config(p, overrides))) for p in config_paths)
    differ = sorted(k for k in a.keys() | b.keys() if a.get(k) != b.get(k))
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


def min_pairs(alpha: float = ALPHA) -> int:
    """The fewest scene x seed pairs with which the exact McNemar test can reach ``p < alpha`` at
    all (every pair discordant, all one way): 6 at 5%."""
    from clfnet.control.evaluate import mcnemar_p

    n = 1
    while mcnemar_p(n, 0) >= alpha:
        n += 1
    return n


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
    first, second = (flatten(scene_config(d)) for d in (datasets[0], datasets[-1]))
    differ = sorted(k for k in first.keys() | second.keys() if first.get(k) != second.get(k))
    if differ:
        raise ValueError(
            f"the variants were trained for different scenes ({configs[0].data.path} and {configs[-1].data.path} "
            f"differ in {', '.join(differ)}): each would drive scenes the other was not trained for"
        )
    return datasets[0]


def seconds_per_batch(cfg, batches: int = 3):
    """Training seconds per batch of ``cfg`` on its own data and model, and the model: a throwaway
    fit of ``batches`` + 1 batches (the first is the warm-up), nothing logged or saved."""
    import tempfile

    import lightning.pytorch as pl
    import torch

    from clfnet.data.datamodule import ClfDataModule
    from clfnet.lit.run import build_module

    class Clock(pl.Callback):
        def __init__(self):
            self.seconds, self.start = [], 0.0

        def on_train_batch_start(self, *args):
            self.start = time.perf_counter()

        def on_train_batch_end(self, *args):
            self.seconds.append(time.perf_counter() - self.start)

    datamodule = ClfDataModule(cfg.data)
    module = build_module(cfg, datamodule)
    # The same steps without the plateau schedule, which waits for a validation this fit skips.
    module.configure_optimizers = lambda: torch.optim.Adam(module.parameters(), lr=cfg.optim.lr)
    clock = Clock()
    with tempfile.TemporaryDirectory() as tmp:
        pl.Trainer(
            max_steps=batches + 1,
            limit_val_batches=0,
            accelerator=cfg.trainer.accelerator,
            precision=cfg.trainer.resolved_precision(cfg.trainer.uses_gpu()),
            logger=False,
            enable_checkpointing=False,
            enable_progress_bar=False,
            enable_model_summary=False,
            callbacks=[clock],
            default_root_dir=tmp,
        ).fit(module, datamodule)
    return float(np.median(clock.seconds[1:])), datamodule


def seconds_per_episode(cfg, dataset, episode, workers: int) -> float:
    """At most what one closed-loop episode of ``cfg``'s model costs with ``workers`` side by
    side: every control step to the time limit, each a render of the views and one inference."""
    import torch

    from clfnet.data.datamodule import ClfDataModule
    from clfnet.lit.run import build_module
    from clfnet.sim.scene import Scene

    module = build_module(cfg, ClfDataModule(cfg.data)).eval()
    views = 2 if cfg.data.mode == "stereo" else 1
    size = cfg.data.augment_config.size
    images, joints = torch.rand(1, views, 3, size, size), torch.zeros(1, 6)
    with torch.no_grad(), Scene(dataset.sim) as scene:
        module(images, joints)  # warm-up
        start = time.perf_counter()
        for _ in range(3):
            module(images, joints)
            for name in ("left", "right")[:views]:
                scene.render(name)
        step = (time.perf_counter() - start) / 3
    return step * episode.time_limit / episode.control_period / workers


def _duration(seconds: float) -> str:
    minutes = round(seconds / 60)
    return f"{minutes // 60} h {minutes % 60:02d} min" if minutes >= 60 else f"{max(minutes, 1)} min"


def estimate(jobs, episodes: int, episode, dataset, out: Path, workers: int) -> str:
    """How long the trainings and episodes still to do will take, from the configs' epoch counts
    and step rates timed now (``seconds_per_batch``, ``seconds_per_episode``); finished trainings
    and logged episodes cost nothing. ``jobs``: ``(variant, seed, cfg)``."""
    from clfnet.data import store as store_mod
    from clfnet.lit.checkpoints import choose_run_dir, read_record

    total, parts, measured = 0.0, [], {}  # measured: variant name -> (epoch s, episode s)
    trainings = driven = 0
    for variant, seed, cfg in jobs:
        log = out / f"{variant.name}-seed{seed}" / "episodes.jsonl"
        done = max(0, len(log.read_text().splitlines()) - 1) if log.is_file() else 0
        todo_episodes = max(0, episodes - done)
        digest = store_mod.open_store(cfg.data.path).attrs["config_hash"]
        record = read_record(choose_run_dir(cfg, digest))
        finished = record.get("finished") and cfg.trainer.max_epochs <= record["finished"]["max_epochs"]
        if finished and not todo_episodes:
            continue
        epoch, per_episode = measured.get(variant.name, (None, None))
        if not finished:
            if epoch is None:
                batch, datamodule = seconds_per_batch(cfg)
                train_batches = math.ceil(len(datamodule.train_indices) / cfg.data.batch_size)
                if cfg.trainer.limit_train_batches is not None:
                    train_batches = min(train_batches, int(cfg.trainer.limit_train_batches))
                val_batches = math.ceil(len(datamodule.val_indices) / cfg.data.batch_size)
                # A validation batch is a forward pass: about a third of a training step.
                epoch = batch * (train_batches + val_batches / 3)
            total += epoch * cfg.trainer.max_epochs
            trainings += 1
        if per_episode is None:
            per_episode = seconds_per_episode(cfg, dataset, episode, workers)
        measured[variant.name] = (epoch, per_episode)
        total += per_episode * todo_episodes
        driven += todo_episodes
    for name, (epoch, per_episode) in measured.items():
        epoch = "" if epoch is None else f"an epoch {_duration(epoch)}, "
        parts.append(f"{name}: {epoch}an episode at most {per_episode:.1f} s")
    if not (trainings or driven):
        return "compare: every training and episode is done: reporting"
    return (
        f"compare: {trainings} training(s) and {driven} episode(s) to run, about {_duration(total)} at most"
        f" ({'; '.join(parts)})"
    )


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
    from clfnet.control.controllers import LearnedController
    from clfnet.control.episode import EpisodeConfig
    from clfnet.control.evaluate import episode_rows, evaluate, log_to_mlflow
    from clfnet.lit.config import load_config
    from clfnet.lit.run import fit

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
        if resolve_tracking_uri(cfg.run.tracking_uri, cfg.run.root) != tracking.uri:
            cfg.run.tracking_uri = tracking.uri  # the children go where their parent run goes
        start = time.perf_counter()
        result = fit(cfg)  # a rerun: the finished runs are reported, not retrained
        run = tracking.client.get_run(result.run_id)
        seconds = time.perf_counter() - start
        if result.already_finished:  # what training took when it ran
            seconds = (run.info.end_time - run.info.start_time) / 1000
        checkpoint = result.best_checkpoint or result.last_checkpoint
        row = {
            "variant": variant.name,
            "label": variant.label,
            "head": cfg.model.head,
            "mode": cfg.data.mode,
            "seed": seed,
            "run_id": result.run_id,
            "checkpoint": checkpoint,
            "train_s": seconds,
            **{k: run.data.metrics.get(k) for k in VAL_METRICS},
        }
        controller = LearnedController.load(checkpoint)
        folder = out / f"{variant.name}-seed{seed}"
        summary = evaluate(
            controller,
            controller.dataset,
            episodes=episodes,
            out_dir=folder,
            config=episode,
            record=1,
            progress=False,
            workers=workers,
        )
        episodes_of[variant.name, seed] = [e for e in episode_rows(folder) if e["index"] < episodes]
        row["evaluation_run_id"], _ = log_to_mlflow(
            summary, folder, tracking.uri, result.run_id, episodes_of[variant.name, seed]
        )
        row.update({k: summary.get(k) for k in LOOP_METRICS})
        row.update({f"unreached_{c}": k for c, k in summary["failure_classes"].items()})
        row["inference_hz"] = 1000 / summary["step_ms"]["inference"]
        row["loop_hz"] = summary["control_rate_hz"]
        row["scene_seed"], row["scenes"] = summary["seed"], summary["scenes"]
        rows.append(row)
        say(
            f"compare: {n}/{len(jobs)} {variant.name} seed {seed}: reach {summary['reach_rate']:.0%}, "
            f"grasp {summary['grasp_rate']:.0%}"
        )
    views = None
    if all(cfg.model.head == "grasp" for _, _, cfg in jobs):
        views = where(jobs, rows, episodes_of, out, dataset, episodes, episode)
    return write_report(
        rows, episodes_of, views, out, tracking, base.run.experiment, config_paths, axis, episodes
    )


def detectable_difference(pairs: int, discordant: float, alpha: float = 0.05, power: float = 0.8) -> float:
    """The smallest difference of two rates that the two-sided McNemar test on ``pairs`` paired
    outcomes detects with ``power`` at level ``alpha``, when a fraction ``discordant`` of the pairs
    disagree (Connor's normal approximation, n = (z_a sqrt(psi) + z_b sqrt(psi - d^2))^2 / d^2,
    solved for d with scipy); NaN where no pair disagreed or too few pairs for any."""
    from scipy import optimize, stats

    z_a, z_b = stats.norm.ppf(1 - alpha / 2), stats.norm.ppf(power)
    psi = discordant
    if psi <= 0 or pairs <= z_a**2:
        return math.nan

    def gap(d):
        return pairs * d**2 - (z_a * math.sqrt(psi) + z_b * math.sqrt(max(psi - d**2, 0.0))) ** 2

    return float(optimize.brentq(gap, 1e-9, math.sqrt(psi)))


def mean_interval(values, confidence: float = 0.95, seed: int = 0) -> tuple[float, float, float]:
    """The mean of ``values`` and its BCa bootstrap interval (``scipy.stats.bootstrap``); where
    every value is alike (all 0, say) there is nothing to resample and the interval is the mean."""
    from scipy import stats

    values = np.asarray(values, dtype=float)
    mean = float(values.mean())
    if np.ptp(values) == 0:
        return mean, mean, mean
    found = stats.bootstrap(
        (values,), np.mean, confidence_level=confidence, method="BCa", rng=np.random.default_rng(seed)
    )
    return mean, float(found.confidence_interval.low), float(found.confidence_interval.high)


def paired_difference(a, b, confidence: float = 0.95, power: float = 0.8, seed: int = 0) -> dict:
    """Two variants' outcomes (True where the episode reached, say) in the same scenes with the same
    training seeds, as ``(seeds, scenes)`` arrays: each one's rate and its spread over seeds; the
    paired difference a - b with a bootstrap interval over scenes (``scipy.stats.bootstrap``,
    BCa, of each scene's difference averaged over the seeds); the exact McNemar test on the
    discordant scene x seed pairs (:func:`~clfnet.control.evaluate.mcnemar_p`); and the smallest difference this
    many pairs could detect at the discordance seen (:func:`detectable_difference`)."""

    from clfnet.control.evaluate import mcnemar_p

    a, b = np.asarray(a, dtype=bool), np.asarray(b, dtype=bool)
    if a.ndim != 2 or a.shape != b.shape:
        raise ValueError(
            f"paired outcomes must be two (seeds, scenes) arrays of one shape, got {a.shape}, {b.shape}"
        )
    per_scene = (a.astype(float) - b.astype(float)).mean(axis=0)
    difference, low, high = mean_interval(per_scene, confidence, seed)
    only_a, only_b = int((a & ~b).sum()), int((~a & b).sum())
    p = mcnemar_p(only_a, only_b)
    rates_a, rates_b = a.mean(axis=1), b.mean(axis=1)
    return {
        "a": float(rates_a.mean()),
        "a_sd": float(rates_a.std(ddof=1)) if len(rates_a) > 1 else math.nan,
        "b": float(rates_b.mean()),
        "b_sd": float(rates_b.std(ddof=1)) if len(rates_b) > 1 else math.nan,
        "difference": difference,
        "low": low,
        "high": high,
        "only_a": only_a,
        "only_b": only_b,
        "pairs": int(a.size),
        "p": p,
        "detectable": detectable_difference(a.size, (only_a + only_b) / a.size, 1 - confidence, power),
    }


def _outcomes(episodes_of, name: str, seeds: list[int], key: str) -> np.ndarray:
    return np.array([[e[key] for e in episodes_of[name, seed]] for seed in seeds], dtype=bool)


def check_pairing(rows: list[dict], episodes_of: dict) -> None:
    """Both variants drove the same scenes: the same scene seed and kind in every evaluation, and
    the same episode indices for every training seed."""
    scenes = {(r["scene_seed"], r["scenes"]) for r in rows}
    if len(scenes) > 1:
        raise ValueError(
            f"the evaluations drove different scene sets {sorted(scenes)}: they cannot be paired"
        )
    indices = {tuple(e["index"] for e in found) for found in episodes_of.values()}
    if len(indices) > 1:
        raise ValueError("the variants' evaluations hold different episodes: they cannot be paired")


def paired_variants(rows: list[dict], episodes_of: dict) -> dict:
    """The first variant against the second, episode by episode over the seeds both trained, for
    reach and grasp (:func:`paired_difference`); empty where a side is missing."""
    names = list(dict.fromkeys(r["variant"] for r in rows))
    seeds = sorted({r["seed"] for r in rows})
    if len(names) != 2 or not all((n, s) in episodes_of for n in names for s in seeds):
        return {}
    check_pairing(rows, episodes_of)
    a, b = names
    return {
        key: paired_difference(*(_outcomes(episodes_of, n, seeds, key) for n in names)) for key in OUTCOMES
    } | {
        "names": (a, b),
        "labels": tuple(next(r["label"] for r in rows if r["variant"] == n) for n in names),
    }


def _in_order(kind: str, labels) -> list[str]:
    from clfnet.viewbins import BINS

    return [b for b in BINS[kind] if b in set(labels)]


def where(jobs, rows: list[dict], episodes_of: dict, out: Path, dataset, episodes: int, episode) -> dict:
    """The target's position error on validation and reach in the loop, per view bin
    (``clfnet.viewbins``), for both variants and their paired difference."""
    import pandas as pd

    from clfnet.viewbins import label_bins, scene_views, validation_errors

    names = list(dict.fromkeys(r["variant"] for r in rows))
    seeds = sorted({r["seed"] for r in rows})
    errors = []
    for (variant, seed, cfg), row in zip(jobs, rows, strict=True):
        cache = out / f"{variant.name}-seed{seed}" / "validation_errors.parquet"  # the folder's weights'
        if not cache.is_file():
            validation_errors(cfg, row["checkpoint"]).to_parquet(cache, index=False)
        errors.append(pd.read_parquet(cache).assign(variant=variant.name, seed=seed))
    errors = pd.concat(errors)
    keys = ["sample", "cube", "seen_left", "seen_right", "distance_m"]
    per_cube = errors.pivot_table(index=keys, columns="variant", values="error_m", aggfunc="mean").dropna()
    per_cube = per_cube.reset_index()
    bins = label_bins(per_cube.seen_left, per_cube.seen_right, per_cube.distance_m)
    validation = []
    for kind, labels in bins.items():
        for label in _in_order(kind, labels):
            part = per_cube[labels == label]
            if len(names) != 2:
                mean = low = high = math.nan
            elif len(part) < 3:  # too few cubes to resample: the interval is the mean
                mean = low = high = float((part[names[0]] - part[names[1]]).mean())
            else:
                mean, low, high = mean_interval(part[names[0]] - part[names[1]])
            validation.append(
                {"bins": kind, "bin": label, "cubes": len(part), **{n: float(part[n].mean()) for n in names}}
                | {"difference": mean, "low": low, "high": high}
            )
    first = rows[0]
    scenes = scene_views(dataset, first["scene_seed"], first["scenes"], episodes, episode)
    scene_bins = label_bins(scenes.seen_left, scenes.seen_right, scenes.distance_m)
    for kind, labels in scene_bins.items():
        scenes[kind] = labels
    loop = []
    if len(names) == 2 and all((n, s) in episodes_of for n in names for s in seeds):
        a, b = (_outcomes(episodes_of, n, seeds, "reached") for n in names)
        for kind, labels in scene_bins.items():
            for label in _in_order(kind, labels):
                mask = labels == label
                d = paired_difference(a[:, mask], b[:, mask])
                loop.append({"bins": kind, "bin": label, "scenes": int(mask.sum()), **d})
    return {"validation": validation, "loop": loop, "scenes": scenes, "names": names}


def paired_table(rows: list[dict], episodes_of: dict, scenes) -> list[dict]:
    """One row per scene x training seed x variant: how the episode ended, and its scene's start
    as the cameras saw it (``scenes``: ``clfnet.viewbins.scene_views``, with its bins; or None)."""
    table = []
    for r in rows:
        for e in episodes_of[r["variant"], r["seed"]]:
            row = {
                "scene": e["index"],
                "scene_seed": r["scene_seed"],
                "seed": r["seed"],
                "variant": r["variant"],
                **{
                    k: e.get(k)
                    for k in ("reached", "grasped", "outcome", "failure", "position_error", "angle_error_deg")
                },
            }
            if scenes is not None and e["index"] in scenes.index:
                row.update({k: v for k, v in scenes.loc[e["index"]].items()})
            table.append(row)
    return table


def _pts(x) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{100 * x:.0f}"


def answer(found: dict) -> str:
    """The one-sentence answer: what the paired difference in reach found, or what it could not."""
    d, (a, b) = found["reached"], found["labels"]
    if d["low"] > 0 or d["high"] < 0:
        return (
            f"{a} {'helps' if d['difference'] > 0 else 'hurts'} reach against {b} by {100 * abs(d['difference']):.0f} "
            f"points ({100 * d['low']:+.0f} to {100 * d['high']:+.0f}, 95% interval; exact McNemar p = {d['p']:.2g})."
        )
    if not math.isfinite(d["detectable"]):
        return f"{a} against {b}: no scene told them apart in reach ({d['pairs']} scene x seed pairs, none discordant)."
    return (
        f"{a} against {b}: no difference in reach larger than {_pts(d['detectable'])} points could be found at this "
        f"budget ({d['pairs']} scene x seed pairs; measured {100 * d['difference']:+.1f}, "
        f"{100 * d['low']:+.1f} to {100 * d['high']:+.1f})."
    )


def paired_markdown(found: dict) -> list[str]:
    """The paired section of the report: per outcome, the rates, the difference with its interval
    and McNemar's p, what the budget could detect; and the answer."""
    if not found:
        return []
    a, b = found["labels"]
    lines = [
        f"## {a} minus {b}, scene by scene",
        "",
        f"| outcome | {a} | {b} | {a} - {b} (95% CI) | discordant ({a} / {b}), exact McNemar p | smallest detectable |",
        "|---|---|---|---|---|---|",
    ]
    for key in OUTCOMES:
        d = found[key]
        lines.append(
            f"| {key} | {_pts(d['a'])}% ± {_pts(d['a_sd'])} | {_pts(d['b'])}% ± {_pts(d['b_sd'])} | "
            f"{100 * d['difference']:+.1f} ({100 * d['low']:+.1f} to {100 * d['high']:+.1f}) | "
            f"{d['only_a']} / {d['only_b']}, p = {d['p']:.3g} | {_pts(d['detectable'])} points |"
        )
    return [
        *lines,
        "",
        "Rates: mean ± standard deviation over training seeds, in points. Interval: bootstrap over scenes "
        "(BCa) of each scene's difference averaged over seeds. Smallest detectable: at 80% power, two-sided "
        "5%, for the discordance seen.",
        "",
        answer(found),
        "",
    ]


def where_markdown(views: dict | None) -> list[str]:
    if not views:
        return []
    names = views["names"]
    a, b = names if len(names) == 2 else (names[0], "-")
    lines = [
        "## Where a second view should help",
        "",
        "Validation: every present cube of every validation sample, its position error averaged over the "
        "seeds (bins: `clfnet/viewbins.py`; the worse view's seen fraction, one view occluded, distance "
        "from the rig).",
        "",
        f"| bins | bin | cubes | {a} error (mm) | {b} error (mm) | {a} - {b} (mm, 95% CI) |",
        "|---|---|---|---|---|---|",
    ]
    for v in views["validation"]:
        mm = [f"{1000 * v[n]:.1f}" for n in names]
        diff = (
            f"{1000 * v['difference']:+.1f} ({1000 * v['low']:+.1f} to {1000 * v['high']:+.1f})"
            if math.isfinite(v["difference"])
            else "-"
        )
        lines.append(f"| {v['bins']} | {v['bin']} | {v['cubes']} | {' | '.join(mm)} | {diff} |")
    if views["loop"]:
        lines += [
            "",
            "In the loop: each held-out scene by its start (the cube the true cLf is smallest for, as the "
            "cameras see it before the arm moves); reach pooled over seeds.",
            "",
            f"| bins | bin | scenes | {a} reach | {b} reach | {a} - {b} (points, 95% CI) | discordant, p |",
            "|---|---|---|---|---|---|---|",
        ]
        for d in views["loop"]:
            lines.append(
                f"| {d['bins']} | {d['bin']} | {d['scenes']} | {_pts(d['a'])}% | {_pts(d['b'])}% | "
                f"{100 * d['difference']:+.0f} ({100 * d['low']:+.0f} to {100 * d['high']:+.0f}) | "
                f"{d['only_a']} / {d['only_b']}, p = {d['p']:.2g} |"
            )
    return [*lines, ""]


def plot(found: dict, rows: list[dict], path: Path) -> None:
    """Reach and grasp per variant (each seed a dot, the mean with its 95% bootstrap interval) and
    the paired difference with its interval."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(found["names"])
    fig, (left, right) = plt.subplots(1, 2, figsize=(9, 3.6), gridspec_kw={"width_ratios": [3, 2]})
    for i, key in enumerate(OUTCOMES):
        d = found[key]
        rate = {"reached": "reach_rate", "grasped": "grasp_rate"}[key]
        for j, (name, mean, sd) in enumerate(
            zip(names, (d["a"], d["b"]), (d["a_sd"], d["b_sd"]), strict=True)
        ):
            x = i * 3 + j
            seeds = [100 * r[rate] for r in rows if r["variant"] == name]
            left.scatter([x] * len(seeds), seeds, color=f"C{j}", alpha=0.5, s=14)
            left.errorbar(
                x,
                100 * mean,
                yerr=0 if not math.isfinite(sd) else 100 * sd,
                fmt="s",
                color=f"C{j}",
                capsize=4,
                label=name if i == 0 else None,
            )
    left.set_xticks([0.5, 3.5], list(OUTCOMES))
    left.set_ylabel("% of held-out scenes")
    left.set_title("mean ± sd over seeds (dots: each seed)", fontsize=9)
    left.set_ylim(0, 105)
    left.legend(loc="lower right", fontsize=8)
    for i, key in enumerate(OUTCOMES):
        d = found[key]
        right.errorbar(
            100 * d["difference"],
            i,
            xerr=[[100 * (d["difference"] - d["low"])], [100 * (d["high"] - d["difference"])]],
            fmt="o",
            color="k",
            capsize=4,
        )
        if math.isfinite(d["detectable"]):
            right.axvspan(
                -100 * d["detectable"],
                100 * d["detectable"],
                ymin=i / 2 + 0.1,
                ymax=i / 2 + 0.4,
                color="0.85",
                zorder=0,
            )
    right.axvline(0, color="0.5", lw=0.8)
    right.set_yticks([0, 1], list(OUTCOMES))
    right.set_ylim(-0.5, 1.5)
    right.set_xlabel(f"{names[0]} - {names[1]} (points)")
    right.set_title("paired difference, 95% CI (grey: not detectable)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _mean_std(values) -> str:
    v = np.array([x for x in values if x is not None], dtype=float)
    if len(v) == 0:
        return "-"
    return f"{v.mean():.4g} ± {v.std(ddof=1):.2g}" if len(v) > 1 else f"{v[0]:.4g}"


def write_report(
    rows,
    episodes_of,
    views,
    out: Path,
    tracking: Tracking,
    experiment: str,
    config_paths,
    axis,
    episodes: int,
) -> dict:
    """``report.md``, ``rows.json``, ``paired.csv``, ``compare.png``; the MLflow parent run of the
    training and evaluation runs, with the mean metrics, the paired table and the files."""
    import pandas as pd

    from clfnet.control.episode import FAILURE_CLASSES

    failures = [f"unreached_{c}" for c in FAILURE_CLASSES]  # why the unreached episodes failed, counted
    columns = [*VAL_METRICS, *LOOP_METRICS, *failures, "train_s", "inference_hz", "loop_hz"]
    variants = list(dict.fromkeys(r["variant"] for r in rows))
    seeds = len({r["seed"] for r in rows})
    configs = ", ".join(f"`{p}`" for p in config_paths)
    lines = [
        f"# {' against '.join(variants)} ({configs}, varying {', '.join(axis)}): {seeds} seed(s), "
        f"{episodes} held-out episodes each",
        "",
        "| metric | " + " | ".join(variants) + " |",
        "|---|" + "---|" * len(variants),
    ]
    for col in columns:
        cells = [_mean_std(r.get(col) for r in rows if r["variant"] == v) for v in variants]
        lines.append(f"| {col} | " + " | ".join(cells) + " |")
    lines += ["", "Mean ± standard deviation over seeds.", ""]
    found = paired_variants(rows, episodes_of)
    lines += paired_markdown(found)
    lines += where_markdown(views)
    lines += ["The runs:", ""]
    lines += [
        f"- {r['variant']} seed {r['seed']}: training run {r['run_id']}"
        + (f", evaluation run {r['evaluation_run_id']}" if r.get("evaluation_run_id") else "")
        for r in rows
    ]
    report = "\n".join(lines) + "\n"
    (out / "report.md").write_text(report)
    (out / "rows.json").write_text(json.dumps(rows, indent=2))
    table = pd.DataFrame(paired_table(rows, episodes_of, views["scenes"] if views else None))
    table.to_csv(out / "paired.csv", index=False)
    if found:
        plot(found, rows, out / "compare.png")
    metrics = {}
    for v in variants:
        for col in columns:
            values = [r[col] for r in rows if r["variant"] == v and r.get(col) is not None]
            if values:
                metrics[f"{v}/{col.replace('/', '_')}"] = float(np.mean(values))
    for key in OUTCOMES if found else ():
        for stat in ("difference", "low", "high", "p", "detectable"):
            metrics[f"paired/{key}_{stat}"] = found[key][stat]
    with tracking.run(experiment, "compare-" + "-".join(variants)) as pid:
        params = {
            "configs": ",".join(config_paths),
            "episodes": episodes,
            "seeds": seeds,
            "axis": ",".join(axis),
        }
        tracking.log(pid, metrics=metrics, params=params)
        if found:
            tracking.client.set_tag(pid, "clfnet.answer", answer(found))
        for r in rows:
            for child in (r["run_id"], r.get("evaluation_run_id")):
                if child:
                    tracking.client.set_tag(child, PARENT_TAG, pid)
        if len(table):
            log_table(tracking.client, pid, table, PAIRED_TABLE)
        for name in ("report.md", "rows.json", "paired.csv", "compare.png"):
            if (out / name).is_file():
                tracking.client.log_artifact(pid, str(out / name))
    return {
        "report": report,
        "rows": rows,
        "paired": found,
        "answer": answer(found) if found else None,
        "views": views,
        "mlflow_parent_run_id": pid,
        "path": str(out / "report.md"),
    }
