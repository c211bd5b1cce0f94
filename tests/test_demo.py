"""`gsffs demo --quick` runs the whole pipeline and improves on its retrieval initialisation."""

from __future__ import annotations

import json

from gsffs.cli import main


def test_quick_demo_end_to_end(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--quick", "--quiet", "--out", str(out)]) == 0
    results = json.loads((out / "results.json").read_text())
    reports = results["reports"]
    retrieval, feature = reports["retrieval"], reports["GSFFs-PR Feature"]
    # Feature refinement beats its starting poses on both medians.
    assert feature["median_r_err_deg"] < retrieval["median_r_err_deg"]
    assert feature["median_t_err"] < retrieval["median_t_err"]
    # Privacy ran on the private scene for every query (its accuracy is reported, not asserted:
    # the quick schedule is too short for the label field; see the demo's results.md).
    assert (
        reports["GSFFs-PR Privacy"]["num_found"] == reports["GSFFs-PR Privacy"]["num_queries"] > 0
    )
    storage = results["storage"]
    assert storage["private_scene_bytes"] < storage["full_scene_bytes"]
    for name in (
        "results.md",
        "errors.png",
        "poses_feature.txt",
        "poses_privacy.txt",
        "poses_retrieval.txt",
        "private_scene.safetensors",
    ):
        assert (out / name).is_file(), name
    assert list((out / "renders").glob("*_rgb.png")) and list(
        (out / "renders").glob("*_features.png")
    )
