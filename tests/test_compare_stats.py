"""The paired statistics of ``clfnet compare`` (issue 24) on constructed outcomes whose answer is
known: identical variants, a variant that wins every discordant pair, the detectable difference."""

import math

import numpy as np
import pytest
from scipy import stats

from clfnet.compare import answer, detectable_difference, paired_difference, paired_markdown
from clfnet.viewbins import label_bins


def outcomes(seeds=3, scenes=100, rate=0.8, seed=0):
    return np.random.default_rng(seed).random((seeds, scenes)) < rate


def test_identical_variants_differ_by_nothing():
    a = outcomes()
    d = paired_difference(a, a.copy())
    assert d["difference"] == 0 and d["low"] <= 0 <= d["high"]
    assert d["only_a"] == d["only_b"] == 0 and d["p"] == 1.0
    assert d["a"] == d["b"] == pytest.approx(a.mean()) and d["pairs"] == 300
    assert math.isnan(d["detectable"])  # no scene told them apart: nothing to size a test on


def test_a_variant_that_wins_every_discordant_pair():
    a = outcomes()
    b = a.copy()
    for s, c in np.argwhere(a)[:: max(1, int(a.sum()) // 10)][:10]:  # 10 scene x seed pairs flipped
        b[s, c] = False
    d = paired_difference(a, b)
    assert (d["only_a"], d["only_b"]) == (10, 0)
    assert d["p"] == pytest.approx(2 * 0.5**10)  # the exact McNemar test: both tails of Binomial(10, 1/2)
    assert d["difference"] == pytest.approx(10 / 300) and 0 < d["low"] <= d["difference"] <= d["high"]
    reversed_ = paired_difference(b, a)
    assert reversed_["difference"] == pytest.approx(-d["difference"]) and reversed_["high"] < 0


def test_the_detectable_difference_solves_connors_equation_and_shrinks_with_pairs():
    z_a, z_b = stats.norm.ppf(0.975), stats.norm.ppf(0.8)
    psi = 0.15
    d = detectable_difference(300, psi)
    assert 300 == pytest.approx((z_a * math.sqrt(psi) + z_b * math.sqrt(psi - d**2)) ** 2 / d**2)
    assert detectable_difference(1200, psi) == pytest.approx(d / 2, rel=0.05)  # about 1 / sqrt(pairs)
    assert detectable_difference(300, 0.3) > d  # more disagreement, more noise
    assert math.isnan(detectable_difference(300, 0.0)) and math.isnan(detectable_difference(3, 0.5))


def found(a, b):
    return {
        "reached": paired_difference(a, b),
        "grasped": paired_difference(a, a),
        "labels": ("stereo", "mono"),
        "names": ("grasp-stereo", "grasp-mono"),
    }


def test_the_answer_line_says_what_was_found_or_what_could_not_be():
    a = outcomes()
    b = a.copy()
    b[:, :40] = False  # mono misses 40 scenes in every seed
    helped = paired_markdown(found(a, b))
    assert helped[0] == "## stereo minus mono, scene by scene"
    assert any(line.startswith("stereo helps reach against mono by ") for line in helped)
    assert answer(found(b, a)).startswith("stereo hurts reach against mono by ")
    c = a.copy()
    c[0, np.flatnonzero(a[0])[:3]] = False  # three scenes each way: no difference, some discordance
    c[1, np.flatnonzero(~a[1])[:3]] = True
    same = paired_markdown(found(a, c))
    assert any(line.startswith("stereo against mono: no difference in reach larger than") for line in same)
    with pytest.raises(ValueError, match="two \\(seeds, scenes\\) arrays of one shape"):
        paired_difference(a, a[:, :50])


def test_view_bins_of_constructed_observations():
    left = [1.0, 0.95, 0.2, 1.0, 0.7, 0.0]
    right = [1.0, 0.3, 1.0, 0.6, 0.7, 0.0]
    bins = label_bins(left, right, [1.0, 2.0, 3.0, 1.5, 2.5, 3.5], edges=[1.8, 2.8])
    assert bins["views"].tolist() == [
        "both views clear",
        "right occluded",
        "left occluded",
        "partly hidden",  # whole in one view, 60% in the other: neither clear nor occluded
        "partly hidden",
        "partly hidden",
    ]
    assert bins["seen"].tolist() == [
        "seen >= 90%",
        "seen < 50%",
        "seen < 50%",
        "seen 50-90%",
        "seen 50-90%",
        "seen < 50%",
    ]
    assert bins["distance"].tolist() == [
        "near third",
        "middle third",
        "far third",
        "near third",
        "middle third",
        "far third",
    ]
    default = label_bins(left, right, [1.0, 2.0, 3.0, 1.5, 2.5, 3.5])  # thirds of what was seen
    assert sorted(default["distance"].tolist()).count("near third") == 2
