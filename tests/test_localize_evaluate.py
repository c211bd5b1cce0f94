"""Pose evaluation against direct computations on hand-made poses."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from gsffs.atomic import write_json_atomic
from gsffs.localize.evaluate import evaluate_poses, markdown_table, plot_cumulative


def _pose(angle_deg: float, center) -> np.ndarray:
    a = math.radians(angle_deg)
    rot = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    w2c = np.eye(4)
    w2c[:3, :3] = rot
    w2c[:3, 3] = -rot @ np.asarray(center, float)
    return w2c


@pytest.fixture()
def poses():
    gt = {f"q{i}": _pose(10 * i, [i, 0, 0]) for i in range(4)}
    est = {
        "q0": _pose(0 + 2, [0.03, 0, 0]),  # 3 cm, 2 deg
        "q1": _pose(10 + 0.5, [1, 0.004, 0.003]),  # 5 mm, 0.5 deg
        "q2": _pose(20 + 180, [2, 0, 0]),  # right place, flipped: 180 deg
        # q3 missing
        "extra": _pose(0, [0, 0, 0]),
    }
    return est, gt


def test_metric_errors_medians_and_recalls(poses):
    est, gt = poses
    r = evaluate_poses(est, gt, metric=True, scene_distance=2.0)
    by = {q["name"]: q for q in r["per_query"]}
    assert by["q0"]["t_err_cm"] == pytest.approx(3.0) and by["q0"]["r_err"] == pytest.approx(2.0)
    assert by["q1"]["t_err"] == pytest.approx(0.005) and by["q1"]["r_err"] == pytest.approx(0.5)
    assert by["q2"]["t_err"] == pytest.approx(0.0, abs=1e-12) and by["q2"][
        "r_err"
    ] == pytest.approx(180)
    assert not by["q3"]["found"] and by["q3"]["t_err"] == math.inf
    assert r["num_found"] == 3 and r["num_extra"] == 1
    # medians over 4 queries, the missing one infinite: t = (0.005, 0.03) -> mid = 0.0175... sorted
    # t = [0, 0.005, 0.03, inf] -> 0.0175; r = [0.5, 2, 180, inf] -> 91
    assert r["median_t_err"] == pytest.approx(0.0175)
    assert r["median_r_err_deg"] == pytest.approx(91.0)
    assert r["median_t_rel"] == pytest.approx(0.0175 / 2.0)
    assert r["recall_5cm_5deg"] == pytest.approx(0.5)  # q0 and q1
    ladder = {s["label"]: s["recall"] for s in r["ladder"]}
    assert ladder["1cm/1deg"] == pytest.approx(0.25)  # q1 only
    assert ladder["3cm/3deg"] == pytest.approx(0.5)
    assert ladder["500cm/10deg"] == pytest.approx(0.5)  # the flip fails even the loosest step


def test_relative_ladder_for_non_metric_scenes(poses):
    est, gt = poses
    r = evaluate_poses(est, gt, metric=False, scene_distance=1.0)
    assert "recall_5cm_5deg" not in r
    ladder = {s["label"]: s["recall"] for s in r["ladder"]}
    assert ladder["1%/1deg"] == pytest.approx(0.25)
    assert ladder["5%/5deg"] == pytest.approx(0.5)


def test_table_plot_and_strict_json(poses, tmp_path):
    est, gt = poses
    r = evaluate_poses(est, gt, metric=True, scene_distance=2.0)
    table = markdown_table({"method": r})
    assert "| method | 3/4 |" in table and "50.0%" in table
    plot_cumulative({"method": r}, tmp_path / "cdf.png")
    assert (tmp_path / "cdf.png").stat().st_size > 1000
    write_json_atomic(tmp_path / "r.json", r)
    back = json.loads((tmp_path / "r.json").read_text())
    assert back["per_query"][3]["t_err"] is None
