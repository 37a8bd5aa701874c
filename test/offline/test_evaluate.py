"""The evaluation's tables (offline.evaluation.evaluate), on made-up errors."""
import numpy as np
import pytest


def test_table_ii_cells_bin_by_link_visibility_and_count_half_turns():
    """Table II's cells: joint j's error binned by link j's visibility; the half-turn share is per cell."""
    from offline.evaluation.evaluate import PAPER_TABLE_II, table_ii

    vis = np.zeros((6, 7))
    vis[:, 1] = [0.25, 0.35, 0.45, 0.65, 0.95, 0.85]  # link 1: two in 30 %, one in 50 %, one in 70 %, one > 90 %
    err = np.zeros((6, 6))
    err[:, 0] = [3.0, 4.0, 10.0, 180.0, 1.0, 50.0]
    t = table_ii(err, vis, half_turn=err[:, 0] > 90)
    assert t[1]["30"] == {"rmse": pytest.approx(np.sqrt(12.5)), "count": 2, "paper": PAPER_TABLE_II[1][30],
                          "half_turn_fraction": 0.0}
    assert t[1]["70"]["half_turn_fraction"] == 1.0 and t[1]["70"]["rmse"] == pytest.approx(180.0)
    assert t[1][">90"]["count"] == 1 and t[1][">90"]["paper"] is None  # 0.85 is in no bin
    assert t[2]["30"] == {"rmse": None, "count": 0, "paper": PAPER_TABLE_II[2][30], "half_turn_fraction": None}
    assert "half_turn_fraction" not in table_ii(err, vis)[1]["30"]
