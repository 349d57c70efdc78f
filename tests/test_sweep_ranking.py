"""Which validation metric predicts the closed loop (issue 25): the Spearman table of
``clfnet sweep --closed-loop`` on constructed trials whose ranking is known."""

import math

import pytest

from clfnet.sweep.closed_loop import METRICS, best_predictor, correlation_markdown, correlations


def trials():
    reach = [0.1, 0.2, 0.3, 0.4, 0.5]
    grasp = [0.5, 0.4, 0.3, 0.2, 0.1]
    rows = []
    for k in range(5):
        rows.append(
            {
                "trial": k,
                "val/loss": [3.0, 1.0, 2.0, 5.0, 4.0][k],
                "val/mse_dV": [5.0, 4.0, 3.0, 2.0, 1.0][k],  # falls as reach rises: a perfect predictor
                "val/mse_V": [1.0, 2.0, 3.0, 4.0, 5.0][k],  # rises with reach: perfectly wrong
                "val/cosine": [0.1, 0.2, 0.3, 0.5, 0.4][k],  # one swap at the top
                "val/descent_fraction": 0.9,  # the same for every trial: no ranking
                "val/position_error_m": math.nan,  # the thesis head has none
                "val/yaw_error_deg": [1.0, 2.0, 4.0, 3.0, math.nan][k],  # four trials only, one swap
                "reach_rate": reach[k],
                "grasp_rate": grasp[k],
            }
        )
    return rows


def test_the_ranking_of_constructed_trials():
    table = {r["metric"]: r for r in correlations(trials())}
    assert list(table) == list(METRICS)
    assert table["val/mse_dV"]["reach_rate_rho"] == pytest.approx(1.0)  # lower is better: sign turned
    assert table["val/mse_dV"]["grasp_rate_rho"] == pytest.approx(-1.0)
    assert table["val/mse_V"]["reach_rate_rho"] == pytest.approx(-1.0)
    # ranks 1 2 3 5 4 against 1 2 3 4 5: sum d^2 = 2, rho = 1 - 6 * 2 / (5 * 24) = 0.9
    assert table["val/cosine"]["reach_rate_rho"] == pytest.approx(0.9)
    # -loss ranks 3 5 4 1 2 against 1..5: sum d^2 = 4 + 9 + 1 + 9 + 9 = 32, rho = 1 - 192 / 120 = -0.6
    assert table["val/loss"]["reach_rate_rho"] == pytest.approx(-0.6)
    assert table["val/mse_dV"]["reach_rate_p"] < 0.05 < table["val/loss"]["reach_rate_p"]
    assert math.isnan(table["val/descent_fraction"]["reach_rate_rho"])  # constant: no rank correlation
    assert table["val/position_error_m"]["n"] == 0 and math.isnan(
        table["val/position_error_m"]["reach_rate_rho"]
    )
    # yaw ranks 1 2 4 3 over the four trials that have it: rho 1 - 6 * 2 / (4 * 15) = 0.8, sign turned
    assert table["val/yaw_error_deg"]["n"] == 4
    assert table["val/yaw_error_deg"]["reach_rate_rho"] == pytest.approx(-0.8)
    assert best_predictor(list(table.values()))["metric"] == "val/mse_dV"
    assert best_predictor(list(table.values()), "grasp_rate")["metric"] == "val/mse_V"


def test_no_metric_that_ranks_reach_is_said_so():
    rows = trials()
    for r in rows:
        r["val/mse_dV"] = 6.0 - r["val/mse_dV"]  # now rises with reach
        r["val/cosine"], r["val/loss"], r["val/yaw_error_deg"] = 0.5, 1.0, math.nan
    table = correlations(rows)
    assert best_predictor(table) is None
    text = correlation_markdown(rows, table, episodes=20, seed=2)
    assert "No validation metric ranks the trials' reach." in text
    assert "| 4 | 50% | 10% |" in text  # the trials, best reach first
    assert text.index("| 4 | 50%") < text.index("| 0 | 10%")
