"""``clfnet robustness``: controllers driven over the same held-out scenes, each scene once at
nominal and once per (factor, severity) of :mod:`clfnet.control.perturb`, and what each factor
costs them: reach and grasp with Wilson intervals, the paired drop from nominal with a bootstrap
interval over scenes and the exact McNemar p, and the failure classes.

Each (controller, factor, severity) is a *cell*: one :class:`~clfnet.control.runner.Evaluation`
in its own folder, ``<out>/<controller>/<factor>=<severity>``, which resumes where it stopped; a
finished cell is read back, not driven again. Outputs in ``<out>``: ``rows.csv`` (a row per
controller, factor, severity and scene), ``report.md``, ``robustness.png`` (success against
severity, a panel per factor, a line per controller) and, with MLflow, a parent run whose children
are the cells' evaluations, with the table as an MLflow table.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

from clfnet.control.failures import ESTIMATE_MISSES, FAILURE_CLASSES
from clfnet.control.perturb import FACTORS, NOMINAL, Perturbation

#: Columns of ``rows.csv``, in order.
COLUMNS = (
    "controller",
    "factor",
    "severity",
    "scene",
    "reached",
    "grasped",
    "outcome",
    "failure",
    "position_error_m",
    "calibration_deg",  # each camera's correction, ";"-separated, where --calibration tool made one
    "calibration_focal",  # each camera's fitted focal ratio, ";"-separated (hand-eye-focal)
    "table_offset_mm",  # the table's height as --geometry fitted or per-cube measured it (else empty)
)
#: Seconds one episode takes per worker, for the estimate printed before a suite starts: a learned
#: controller in lockstep 8 with ONNX Runtime on 2 AMD EPYC cores (``make bench-loop``: 904 s for
#: 100 episodes on 2 workers); the oracle (and the open-loop controller after its first look)
#: render nothing.
PRIOR_SECONDS = {"oracle": 1.5, "learned": 18.0}


def parse_factors(specs: list[str] | None, push_at: float = Perturbation.push_at) -> list[Perturbation]:
    """``--factor NAME`` (its default severities), ``NAME=S1,S2,...`` or ``nominal`` -> the
    perturbations to drive, nominal first (every drop is measured from it). None: every factor.
    ``push_at``: when a ``push`` comes (the fraction of the starting distance covered)."""
    perturbations = [Perturbation()]
    for spec in specs or list(FACTORS):
        name, _, values = spec.partition("=")
        if name == NOMINAL:
            if values:
                raise ValueError("--factor nominal takes no severities")
            continue
        if name not in FACTORS:
            raise ValueError(
                f"unknown factor {name!r}; `clfnet robustness --list` names them: {', '.join(FACTORS)}"
            )
        try:
            severities = [float(v) for v in values.split(",")] if values else list(FACTORS[name].severities)
        except ValueError:
            raise ValueError(f"--factor {spec}: severities must be numbers separated by commas") from None
        for severity in severities:
            p = Perturbation(name, severity, push_at if name == "push" else Perturbation.push_at)
            p.check()
            if p not in perturbations:
                perturbations.append(p)
    return perturbations


def factor_list() -> str:
    """What ``--list`` prints: each factor, its kind, unit, default severities and what it does."""
    lines = []
    for f in FACTORS.values():
        severities = ", ".join(f"{s:g}" for s in f.severities)
        lines.append(
            f"{f.name} ({f.kind}, {f.unit}; default {severities}; range {f.lowest:g} to {f.highest:g}): {f.what}"
        )
    return "\n".join(lines)


@dataclass
class Cell:
    controller: str
    perturbation: Perturbation
    summary: dict
    rows: list[dict]
    folder: Path


def cell_rows(cell: Cell) -> list[dict]:
    """The cell's episodes as rows of ``rows.csv``."""
    p = cell.perturbation
    return [
        {
            "controller": cell.controller,
            "factor": p.factor,
            "severity": p.severity,
            "scene": r["index"],
            "reached": bool(r["reached"]),
            "grasped": bool(r["grasped"]),
            "outcome": r["outcome"],
            "failure": r["failure"] or "",
            "position_error_m": r["position_error"],
            "calibration_deg": ";".join(f"{a:.3f}" for a in r["calibration_deg"]),
            "calibration_focal": ";".join(f"{s:.4f}" for s in r["calibration_focal"]),
            "table_offset_mm": "" if r["table_offset_m"] is None else f"{1000 * r['table_offset_m']:.1f}",
        }
        for r in cell.rows
    ]


def table(cells: list[Cell]) -> list[dict]:
    """Per cell: reach and grasp with Wilson intervals, the paired drop of each from the
    controller's nominal cell (bootstrap interval over scenes, exact McNemar p) and the failures."""
    nominal = {c.controller: c for c in cells if c.perturbation.factor == NOMINAL}
    out = []
    for c in cells:
        base = nominal[c.controller]
        row = {
            "controller": c.controller,
            "factor": c.perturbation.factor,
            "severity": c.perturbation.severity,
            "episodes": len(c.rows),
            "reach": c.summary["reach_rate"],
            "reach_ci95": c.summary["reach_ci95"],
            "grasp": c.summary["grasp_rate"],
            "grasp_ci95": c.summary["grasp_ci95"],
            "failures": c.summary["failure_classes"],
            "estimate_misses": c.summary["estimate_misses"],
        }
        for key, name in (("reached", "reach"), ("grasped", "grasp")):
            row[f"{name}_drop"] = _paired(c.rows, base.rows, key)
        out.append(row)
    return out


def _paired(rows_a: list[dict], rows_b: list[dict], key: str) -> dict:
    """``key``'s paired difference a - b over the scenes both drove (matched by scene index):
    the bootstrap interval over scenes, the exact McNemar p and the discordant counts."""
    from clfnet.compare.stats import paired_difference

    b = {r["index"]: r[key] for r in rows_b}
    scenes = [r["index"] for r in rows_a if r["index"] in b]
    a = {r["index"]: r[key] for r in rows_a}
    d = paired_difference([[a[s] for s in scenes]], [[b[s] for s in scenes]])
    return {k: d[k] for k in ("difference", "low", "high", "p", "only_a", "only_b")}


def between(cells: list[Cell]) -> list[dict]:
    """Every pair of controllers but the oracle (whose own table says what the task costs), in
    every world both drove: the later one's reach and grasp paired against the earlier one's on
    the same scenes (b - a: open loop against closed, mono against stereo, one training against
    another)."""
    by = {}
    for c in cells:
        if c.controller != "oracle":
            by.setdefault(c.controller, {})[c.perturbation.label] = c
    names = list(by)
    out = []
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            for label, cb in by[b].items():
                ca = by[a].get(label)
                if ca is None:
                    continue
                out.append(
                    {
                        "a": a,
                        "b": b,
                        "factor": cb.perturbation.factor,
                        "severity": cb.perturbation.severity,
                        **{
                            name: _paired(cb.rows, ca.rows, key)
                            for key, name in (("reached", "reach"), ("grasped", "grasp"))
                        },
                    }
                )
    return out


def _points(x: float) -> str:
    return f"{100 * x:+.0f}"


def markdown(
    found: list[dict], episodes: int, seed: int, scenes: str, pairs: list[dict] | None = None
) -> str:
    """``report.md``: a table per controller, a row per factor and severity; then, given
    :func:`between`'s ``pairs``, a table per pair of controllers."""
    lines = [
        "# Robustness",
        "",
        f"{episodes} {scenes} scenes of seed {seed}, each driven at nominal and once per factor and severity "
        "(`clfnet robustness --list` says what each does). Reach and grasp: rate (Wilson 95% interval). "
        "Change: paired against the same controller at nominal, in points (bootstrap 95% interval over "
        "scenes; exact McNemar p).",
    ]
    for controller in dict.fromkeys(r["controller"] for r in found):
        lines += [
            "",
            f"## {controller}",
            "",
            "| factor | severity | reach | change | p | grasp | change | p | unreached: approach / wrong cube / estimate (position, angle, both) / stopped short |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for r in (r for r in found if r["controller"] == controller):
            cells = _world(r["factor"], r["severity"])
            for name in ("reach", "grasp"):
                low, high = r[f"{name}_ci95"]
                drop = r[f"{name}_drop"]
                cells.append(f"{100 * r[name]:.0f}% ({100 * low:.0f}-{100 * high:.0f})")
                if r["factor"] == NOMINAL:
                    cells += ["", ""]
                else:
                    cells.append(
                        f"{_points(drop['difference'])} ({_points(drop['low'])} to {_points(drop['high'])})"
                    )
                    cells.append(f"{drop['p']:.2g}")
            f, e = r["failures"], r["estimate_misses"]
            f = {**f, "estimate": f"{f['estimate']} ({', '.join(str(e[k]) for k in ESTIMATE_MISSES)})"}
            cells.append(" / ".join(str(f[k]) for k in FAILURE_CLASSES))
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines + _between_markdown(pairs or [])) + "\n"


def _world(factor: str, severity: float) -> list[str]:
    unit = FACTORS[factor].unit if factor in FACTORS else ""
    return [factor, f"{severity:g} {unit}".strip() if factor != NOMINAL else ""]


def _between_markdown(pairs: list[dict]) -> list[str]:
    """A table per pair of :func:`between`: the later controller's change against the earlier one."""
    lines = []
    for a, b in dict.fromkeys((r["a"], r["b"]) for r in pairs):
        lines += [
            "",
            f"## {b} against {a}, paired",
            "",
            f"The same scenes in each world: {b}'s reach and grasp minus {a}'s, in points (bootstrap 95% "
            f"interval over scenes; scenes only {b} / only {a} reached or grasped; exact McNemar p).",
            "",
            "| factor | severity | reach | only b / only a | p | grasp | only b / only a | p |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for r in (r for r in pairs if (r["a"], r["b"]) == (a, b)):
            cells = _world(r["factor"], r["severity"])
            for name in ("reach", "grasp"):
                d = r[name]
                cells += [
                    f"{_points(d['difference'])} ({_points(d['low'])} to {_points(d['high'])})",
                    f"{d['only_a']} / {d['only_b']}",
                    f"{d['p']:.2g}",
                ]
            lines.append("| " + " | ".join(cells) + " |")
    return lines


def write_rows(path: Path, cells: list[Cell]) -> None:
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=COLUMNS)
        writer.writeheader()
        for cell in cells:
            writer.writerows(cell_rows(cell))


def plot(path: Path, found: list[dict]) -> None:
    """Reach (solid) and grasp (dashed) against severity, a panel per factor, a line per controller;
    each panel's nominal point at severity 0."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    factors = [f for f in dict.fromkeys(r["factor"] for r in found) if f != NOMINAL] or [NOMINAL]
    columns = min(4, len(factors))
    rows = math.ceil(len(factors) / columns)
    fig, axes = plt.subplots(rows, columns, figsize=(4 * columns, 3 * rows), squeeze=False)
    controllers = list(dict.fromkeys(r["controller"] for r in found))
    for ax, factor in zip(axes.flat, factors, strict=False):
        for k, controller in enumerate(controllers):
            mine = [r for r in found if r["controller"] == controller]
            nominal = [r for r in mine if r["factor"] == NOMINAL]
            points = sorted(nominal + [r for r in mine if r["factor"] == factor], key=lambda r: r["severity"])
            x = [r["severity"] for r in points]
            colour = f"C{k}"
            ax.plot(x, [r["reach"] for r in points], "o-", color=colour, label=f"{controller} reach")
            ax.plot(
                x, [r["grasp"] for r in points], "s--", color=colour, alpha=0.6, label=f"{controller} grasp"
            )
        unit = FACTORS[factor].unit if factor in FACTORS else ""
        ax.set(title=factor, xlabel=unit, ylim=(-0.05, 1.05))
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(factors) :]:
        ax.axis("off")
    axes.flat[0].set_ylabel("success")
    axes.flat[0].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _folder_name(controller) -> str:
    return (
        controller.name
        if controller.checkpoint is None
        else f"{controller.name}-{controller.weights_sha256[:8]}"
    )


def labels(controllers: list) -> list[str]:
    """Each controller's name in the report: its own, or with its weights' hash where another
    controller has the same name (two trainings of one head, ``--checkpoint A --checkpoint B``).
    Refused: one controller given twice (the same name and weights)."""
    names = [c.name for c in controllers]
    out = [_folder_name(c) if names.count(c.name) > 1 else c.name for c in controllers]
    twice = sorted({label for label in out if out.count(label) > 1})
    if twice:
        raise ValueError(f"{twice[0]} is given twice: drive each controller and weights once")
    return out


@dataclass
class Suite:
    """``controllers`` x ``perturbations`` (nominal first) over ``episodes`` scenes of ``seed``."""

    controllers: list
    perturbations: list[Perturbation]
    dataset: object  # the DatasetConfig whose scene the episodes are drawn in
    episodes: int
    out: Path
    seed: int = 0
    scenes: str = "heldout"
    config: object = None  # EpisodeConfig; None: the defaults
    workers: int = 1
    lockstep: int = 1
    progress: bool = True

    def evaluation(self, controller, perturbation: Perturbation):
        from clfnet.control.episode import EpisodeConfig
        from clfnet.control.runner import Evaluation

        return Evaluation(
            self.dataset,
            self.episodes,
            Path(self.out) / _folder_name(controller) / perturbation.label,
            seed=self.seed,
            scenes=self.scenes,
            config=self.config or EpisodeConfig(),
            record=0,
            progress=self.progress,
            workers=self.workers,
            lockstep=self.lockstep,
            perturbation=perturbation,
        )

    def check(self) -> None:
        """Every world's settings and that its scenes can be drawn, before anything is written."""
        if not self.controllers:
            raise ValueError("no controller to drive: give --controller")
        labels(self.controllers)
        for p in self.perturbations:
            self.evaluation(self.controllers[0], p).check()

    def remaining(self) -> dict[str, int]:
        """Episodes still to drive, per controller (a cell's log holds the ones it finished)."""
        left = {}
        for controller, label in zip(self.controllers, labels(self.controllers), strict=True):
            n = 0
            for p in self.perturbations:
                log = self.evaluation(controller, p).out_dir / "episodes.jsonl"
                done = max(len(log.read_text().splitlines()) - 1, 0) if log.is_file() else 0
                n += max(self.episodes - done, 0)
            left[label] = n
        return left

    def estimate(self) -> str:
        """The line printed before the suite starts: how many episodes are left and how long they take."""
        left = self.remaining()
        seconds = sum(
            n * PRIOR_SECONDS["learned" if c.views else "oracle"] / self.workers  # it renders or not
            for c, n in zip(self.controllers, left.values(), strict=True)
        )
        cells = len(self.controllers) * len(self.perturbations)
        return (
            f"robustness: {len(self.controllers)} controllers x {len(self.perturbations)} worlds = {cells} cells of "
            f"{self.episodes} episodes; {sum(left.values())} episodes left, about {seconds / 3600:.1f} h on "
            f"{self.workers} worker(s) (at {PRIOR_SECONDS['learned']:g} s per learned and "
            f"{PRIOR_SECONDS['oracle']:g} s per oracle episode and worker)"
        )

    def run(self, uri: str | None = None) -> list[Cell]:
        """Drive every cell (a finished one is read back), then write the outputs; with ``uri``,
        the parent MLflow run and a child per cell."""
        self.check()
        cells = []
        for controller, label in zip(self.controllers, labels(self.controllers), strict=True):
            for p in self.perturbations:
                result = self.evaluation(controller, p).run(controller)
                cells.append(Cell(label, p, result.summary, result.rows, result.out_dir))
        found = table(cells)
        out = Path(self.out)
        write_rows(out / "rows.csv", cells)
        (out / "report.md").write_text(markdown(found, self.episodes, self.seed, self.scenes, between(cells)))
        plot(out / "robustness.png", found)
        if uri is not None:
            log_suite(uri, cells, found, out)
        return cells


def log_suite(uri: str, cells: list[Cell], found: list[dict], out: Path) -> str:
    """The parent run ``robustness`` (the report, the figure, ``rows.csv`` and the table as an MLflow
    table) with each cell's evaluation as a child run; the parent's id."""
    from clfnet.control.tracking import EVALUATE_EXPERIMENT, log_to_mlflow
    from clfnet.tracking import Tracking, log_table

    tracking = Tracking(uri)
    with tracking.run(
        EVALUATE_EXPERIMENT, "robustness", tags={"clfnet.robustness": str(out.resolve())}
    ) as parent:
        for cell in cells:
            log_to_mlflow(cell.summary, cell.folder, uri, None, cell.rows, parent=parent)
        rows = [
            {
                **{k: r[k] for k in ("controller", "factor", "severity", "episodes", "reach", "grasp")},
                "reach_change": r["reach_drop"]["difference"],
                "reach_p": r["reach_drop"]["p"],
                "grasp_change": r["grasp_drop"]["difference"],
            }
            for r in found
        ]
        import pandas as pd

        log_table(tracking.client, parent, pd.DataFrame(rows), "robustness_table.json")
        for name in ("report.md", "robustness.png", "rows.csv"):
            tracking.client.log_artifact(parent, str(out / name))
    return parent
