"""`gsffs train` killed mid-run resumes to the same model; render and eval-nvs write outputs."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest
from synthetic import make_scene

from gsffs.checkpoint import load_checkpoint
from gsffs.cli import main

SETTINGS = [
    "geometry.iterations=80",
    "total_iterations=80",
    "geometry.downscale_until=10",
    "geometry.densify_from=20",
    "geometry.densify_interval=20",
    "geometry.densify_interval_late=20",
    "geometry.densify_late_from=40",
    "geometry.densify_until=200",
    "geometry.render_mode=ewa",
    "geometry.opacity_reset_interval=1000",
    "checkpoint_interval=10",
    "preview_interval=40",
    "n_threads=1",
]


def _train_cmd(data, out, *extra):
    sets = [a for s in SETTINGS for a in ("--set", s)]
    return [
        sys.executable,
        "-m",
        "gsffs.cli",
        "train",
        "--data",
        str(data),
        "--out",
        str(out),
        "--quiet",
        *sets,
        *extra,
    ]


@pytest.fixture(scope="module")
def synth_dir(tmp_path_factory):
    return make_scene(tmp_path_factory.mktemp("synth_cli"))


def test_killed_run_resumes_to_the_same_result(synth_dir, tmp_path):
    straight = tmp_path / "straight"
    subprocess.run(_train_cmd(synth_dir, straight), check=True, timeout=300)
    killed = tmp_path / "killed"
    proc = subprocess.Popen(_train_cmd(synth_dir, killed), start_new_session=True)
    ckpt = killed / "checkpoints" / "latest.safetensors"
    deadline = time.time() + 240
    while time.time() < deadline:
        if ckpt.is_file() and load_checkpoint(ckpt)[1]["iteration"] >= 30:
            break
        if proc.poll() is not None:
            pytest.fail("the run finished before it could be killed; make it longer")
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (killed / "model" / "scene.safetensors").exists()
    subprocess.run(_train_cmd(synth_dir, killed, "--resume"), check=True, timeout=300)
    a, meta_a = load_checkpoint(straight / "model" / "scene.safetensors")
    b, meta_b = load_checkpoint(killed / "model" / "scene.safetensors")
    assert meta_a["iteration"] == meta_b["iteration"] == 80
    assert a.keys() == b.keys()
    for key in a:
        assert a[key].shape == b[key].shape, key
        assert (a[key] - b[key]).abs().max() < 1e-5, key
    lines = (killed / "metrics.jsonl").read_text().splitlines()
    assert json.loads(lines[-1])["iteration"] == 80
    assert list((killed / "previews").glob("iter_*.png"))


def test_render_and_eval_nvs(synth_dir, tmp_path, capsys):
    run = tmp_path / "run"
    sets = [a for s in SETTINGS for a in ("--set", s)]
    assert main(["train", "--data", str(synth_dir), "--out", str(run), "--quiet", *sets]) == 0
    out = tmp_path / "renders"
    assert main(["render", "--model", str(run), "--data", str(synth_dir), "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == [
        "view001_depth.png",
        "view001_rgb.png",
        "view005_depth.png",
        "view005_rgb.png",
    ]
    capsys.readouterr()
    assert main(["eval-nvs", "--model", str(run), "--data", str(synth_dir), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["num_images"] == 2 and report["mean_psnr"] > 15


def test_bad_override_is_a_clear_error(synth_dir, tmp_path, capsys):
    code = main(
        [
            "train",
            "--data",
            str(synth_dir),
            "--out",
            str(tmp_path / "x"),
            "--set",
            "geometry.nope=1",
        ]
    )
    assert code == 2
    assert "unknown config key 'geometry.nope'" in capsys.readouterr().err
