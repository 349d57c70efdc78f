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

The package's rooms: ``protocol`` (the variants, the checks before anything runs, and the
trainings and evaluations), ``estimate`` (how long what is left will take), ``stats`` (the paired
statistics and the view bins), ``report`` (the report's files and its MLflow parent run).
"""

from clfnet.compare.protocol import compare, plan
from clfnet.compare.report import PAIRED_TABLE, answer, paired_markdown, write_report
from clfnet.compare.stats import check_pairing, detectable_difference, min_pairs, paired_difference

__all__ = [
    "PAIRED_TABLE",
    "answer",
    "check_pairing",
    "compare",
    "detectable_difference",
    "min_pairs",
    "paired_difference",
    "paired_markdown",
    "plan",
    "write_report",
]
