"""Bad input to the CLI's outputs, scores, arguments and signals (the readers and model files
have their own suites: test_data_bad_input.py, test_model_file_errors.py).

Each case of the tables runs ``gsffs.cli.main`` in this process on a small trained run and
expects a non-zero exit with a one-line error naming the path and the problem, and nothing
written over what the user had; the others check what must survive (finished queries, the
model file) and what must be written (the format the suffix names, distinct render names).
"""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from synthetic import make_scene, one_line_error, run_cli, small_joint_config

from gsffs import cli
from gsffs.data import load_scene
from gsffs.geometry import read_poses, write_poses
from gsffs.model.query_nets import nets_path
from gsffs.model.scene_file import PrivateScene, SceneModel, export_private
from gsffs.train.nvs import output_stems
from gsffs.train.trainer import Trainer

# 3 + 3 steps rarely pass the probe: without search=off the fallback search would run each time
FAST = ["--set", "coarse_steps=3", "--set", "fine_steps=3", "--set", "search=off", "--quiet"]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A scene (8 views, 2 queries), a run trained with features, and its private scene."""
    root = tmp_path_factory.mktemp("bad_input")
    data = make_scene(root / "data", n_views=8)
    cfg = small_joint_config(40, 60, 20, 30)
    Trainer(load_scene(data), cfg, root / "run").train(progress=False)
    export_private(SceneModel.load(root / "run"), root / "private.safetensors")
    return {"data": data, "run": root / "run", "private": root / "private.safetensors"}


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# ---- class 1/2: outputs checked before the work, never over an input --------------------------


def _output_cases(r, tmp: Path) -> list[tuple[list, tuple[str, ...]]]:
    model_file = r["run"] / "model" / "scene.safetensors"
    folder = tmp / "a_folder"
    folder.mkdir(exist_ok=True)
    a_file = tmp / "a_file.txt"
    a_file.write_text("x\n")
    other_model = tmp / "other.safetensors"
    other_model.write_bytes(model_file.read_bytes())
    init = tmp / "init.txt"
    scene = load_scene(r["data"])
    write_poses(init, {scene.names[i]: scene.w2c[i] for i in scene.split("query")})
    loc = ["localize", "--model", r["run"], "--data", r["data"], *FAST]
    return [
        (["export-private", "--model", r["run"], "--out", model_file], ("one of this command",)),
        (["export-private", "--model", model_file, "--out", model_file], ("one of this command",)),
        (["export-private", "--model", r["run"], "--out", other_model], ("--force",)),
        (["export-private", "--model", r["run"], "--out", tmp / "p.bin"], (".safetensors",)),
        (["export-private", "--model", r["run"], "--out", folder], ("is a folder",)),
        ([*loc, "--out", folder], ("is a folder", str(folder))),
        ([*loc, "--out", a_file / "poses.txt"], ("is a file, not a folder",)),
        ([*loc, "--out", "/proc/gsffs-test/poses.txt"], ("cannot write in folder",)),
        ([*loc, "--out", tmp / "poses.json"], ("must not end in .json",)),
        ([*loc, "--init-poses", init, "--out", init], ("one of this command's inputs",)),
        (["render", "--model", r["run"], "--data", r["data"], "--out", a_file], ("is a file",)),
        (
            ["evaluate", "--poses", init, "--data", r["data"], "--json", init],
            ("one of this command's inputs",),
        ),
        (["evaluate", "--poses", init, "--data", r["data"], "--plot", tmp / "x.txt"], ("format",)),
        (["train", "--data", r["data"], "--out", a_file], ("is a file, not a folder",)),
    ]


def test_outputs_are_checked_before_the_work_and_never_overwrite_inputs(run, tmp_path, capsys):
    cases = _output_cases(run, tmp_path)
    model_file = run["run"] / "model" / "scene.safetensors"
    before = {p: _digest(p) for p in (model_file, tmp_path / "other.safetensors")}
    for argv, words in cases:
        rc, err = run_cli(capsys, *argv)
        one_line_error(rc, err, *words)
        assert "[localize]" not in err  # refused before any query ran
    assert before == {p: _digest(p) for p in before}


def test_train_does_not_start_over_in_a_trained_run(run, capsys):
    model_file = run["run"] / "model" / "scene.safetensors"
    before = _digest(model_file)
    rc, err = run_cli(capsys, "train", "--data", run["data"], "--out", run["run"], "--quiet")
    one_line_error(rc, err, "holds a run", "--resume", "--force")
    assert _digest(model_file) == before


def test_force_overwrites_a_model_file(run, tmp_path, capsys):
    target = tmp_path / "private.safetensors"
    target.write_bytes(run["private"].read_bytes())
    rc, err = run_cli(capsys, "export-private", "--model", run["run"], "--out", target)
    assert rc == 2 and "--force" in err
    rc, err = run_cli(capsys, "export-private", "--model", run["run"], "--out", target, "--force")
    assert rc == 0, err


def test_localize_writes_each_query_and_resumes(run, tmp_path, capsys):
    out = tmp_path / "poses.txt"
    args = ["localize", "--model", run["run"], "--data", run["data"], "--out", out, *FAST]
    rc, err = run_cli(capsys, *args)
    assert rc == 0, err
    full = read_poses(out)
    assert len(full) == 2
    # As if the run had been stopped after its first query: the files hold that one only.
    first = next(iter(full))
    write_poses(out, {first: full[first]})
    rc, err = run_cli(capsys, *args, "--resume")
    assert rc == 0, err
    assert "resuming: 1 of 2 queries" in err
    resumed = read_poses(out)
    assert list(resumed) == list(full)
    np.testing.assert_allclose(resumed[first], full[first], atol=1e-9)
    rc, err = run_cli(capsys, *args[:-1], "--set", "fine_steps=4", "--quiet", "--resume")
    one_line_error(rc, err, "cannot resume", "other settings (config)")


def test_render_names_keep_their_folders_and_count_what_exists(run, tmp_path, capsys):
    stems = output_stems(["seq-01/frame-000000.color.png", "seq-02/frame-000000.color.png"])
    assert list(stems.values()) == [
        Path("seq-01/frame-000000.color"),
        Path("seq-02/frame-000000.color"),
    ]
    assert output_stems(["images/a.jpg", "images/b.jpg"]) == {
        "images/a.jpg": Path("a"), "images/b.jpg": Path("b")
    }  # fmt: skip
    assert output_stems(["../../etc/x.png"]) == {"../../etc/x.png": Path("x")}
    out = tmp_path / "renders"
    rc, err = run_cli(capsys, "render", "--model", run["run"], "--data", run["data"], "--out", out)
    assert rc == 0, err
    files = [p for p in out.rglob("*") if p.is_file()]
    assert not [p for p in files if p.name.startswith(".")]  # no temp files left
    assert len(files) >= 2 * 2  # rgb + depth (+ feature strips) per query


def test_an_os_error_while_writing_is_one_line(run, tmp_path, capsys, monkeypatch):
    """The checks pass, then the disk fills up: one line naming the file, no traceback."""
    import errno

    import gsffs.atomic

    def full_disk(path, *a, **k):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    poses = tmp_path / "gt.txt"
    write_poses(poses, _gt(run))
    monkeypatch.setattr(gsffs.atomic, "write_text_atomic", full_disk)  # the JSON report's
    report = tmp_path / "report.json"
    rc, err = run_cli(capsys, "evaluate", "--poses", poses, "--data", run["data"], "--json", report)
    one_line_error(rc, err, str(report), "No space left on device")


def test_png_files_are_written_whole_and_keep_their_bit_depth(tmp_path):
    from PIL import Image

    from gsffs.atomic import png_bytes, write_png_atomic

    depth = (np.arange(12, dtype=np.uint16) * 5000).reshape(3, 4)
    write_png_atomic(tmp_path / "d.png", depth)
    np.testing.assert_array_equal(np.asarray(Image.open(tmp_path / "d.png")), depth)
    rgb = np.linspace(0, 1, 24, dtype=np.float32).reshape(2, 4, 3)
    assert png_bytes(rgb)[:4] == b"\x89PNG"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.png"]  # no temp file left


# ---- class 3/5: evaluate scores what it can, refuses what cannot be right ---------------------


def _gt(run) -> dict[str, np.ndarray]:
    scene = load_scene(run["data"])
    return {scene.names[i]: scene.w2c[i] for i in scene.split("query")}


def test_evaluate_refuses_files_that_match_nothing(run, tmp_path, capsys):
    gt = _gt(run)
    empty = tmp_path / "empty.txt"
    empty.write_text("# nothing\n")
    other = tmp_path / "other.txt"
    write_poses(other, {f"elsewhere/{i}.jpg": w for i, w in enumerate(gt.values())})
    for path, words in ((empty, ("holds no poses",)), (other, ("none of its 2 poses",))):
        rc, err = run_cli(capsys, "evaluate", "--poses", path, "--data", run["data"])
        one_line_error(rc, err, str(path), *words)


def test_evaluate_matches_names_by_their_end_and_says_so(run, tmp_path, capsys):
    gt = _gt(run)
    by_base = tmp_path / "base.txt"  # names with the folders of another machine in front
    write_poses(by_base, {f"/home/someone/images/{n}": w for n, w in gt.items()})
    rc = cli.main(["evaluate", "--poses", str(by_base), "--data", str(run["data"])])
    out = capsys.readouterr()
    assert rc == 0, out.err
    assert "2 pose(s) matched by the end of their name" in out.err
    assert f"| 2/{len(gt)} |" in out.out


@pytest.mark.parametrize("suffix", ["pdf", "svg", "png"])
def test_evaluate_plot_is_written_in_the_format_its_suffix_names(run, tmp_path, capsys, suffix):
    poses = tmp_path / "gt.txt"
    write_poses(poses, _gt(run))
    plot = tmp_path / f"curves.{suffix}"
    rc, err = run_cli(capsys, "evaluate", "--poses", poses, "--data", run["data"], "--plot", plot)
    assert rc == 0, err
    head = plot.read_bytes()[:8]
    assert {"pdf": b"%PDF", "png": b"\x89PNG", "svg": b"<?xml"}[suffix] in head
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["gt.txt", plot.name])


# ---- class 7: arguments ----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("argv", "words"),
    [
        (["--workers", "0"], "integer >= 1"),
        (["--workers", "-2"], "integer >= 1"),
        (["--downscale", "inf"], "finite number > 0"),
        (["--downscale", "0"], "finite number > 0"),
        (["--downscale", "nan"], "finite number > 0"),
        (["--downscale", "abc"], "number > 0"),
    ],
)
def test_bad_arguments_are_refused_by_the_parser(run, tmp_path, capsys, argv, words):
    rc, err = run_cli(
        capsys, "localize", "--model", run["run"], "--data", run["data"], "--out",
        tmp_path / "p.txt", *argv,
    )  # fmt: skip
    assert rc == 2 and words in err and "Traceback" not in err


def test_errors_speak_of_the_command_that_was_run(run, tmp_path, capsys):
    for cmd in ("render", "eval-nvs"):
        extra = ["--out", tmp_path / "r"] if cmd == "render" else []
        rc, err = run_cli(capsys, cmd, "--model", run["private"], "--data", run["data"], *extra)
        one_line_error(rc, err, f"gsffs {cmd} needs the full model", str(run["private"]))
        assert "--mode" not in err
    out = tmp_path / "x.safetensors"
    rc, err = run_cli(capsys, "export-private", "--model", run["private"], "--out", out)
    one_line_error(rc, err, "export-private needs the full model")
    rc, err = run_cli(capsys, "privacy-audit", "--data", run["data"], "--out", tmp_path / "a")
    one_line_error(rc, err, "--eval-scene")
    # A bad list is refused before the room family is generated and trained (minutes), not after.
    rc, err = run_cli(capsys, "privacy-audit", "--out", tmp_path / "b", "--set", "kinds=[rgb]")
    one_line_error(rc, err, "input kinds must be among")
    assert not (tmp_path / "b" / "scenes").exists()


def test_the_run_records_its_data_path_resolved(run):
    meta = SceneModel.load(run["run"]).meta
    assert Path(meta["data"]).is_absolute() and Path(meta["data"]) == run["data"].resolve()


# ---- class 8: signals ------------------------------------------------------------------------


def test_sigterm_stops_localize_cleanly_and_keeps_finished_queries(run, tmp_path):
    out = tmp_path / "poses.txt"
    cmd = [
        sys.executable, "-m", "gsffs.cli", "localize", "--model", str(run["run"]),
        "--data", str(run["data"]), "--out", str(out),
    ]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True, env=env)
    seen = []
    for line in proc.stderr:
        seen.append(line)
        if "[localize] 1/2" in line and "elapsed" in line:  # the first query is written
            proc.send_signal(signal.SIGTERM)
            break
    rest = proc.stderr.read()
    rc = proc.wait(timeout=120)
    assert rc == 143, "".join(seen) + rest
    assert "SIGTERM" not in rest and "Aborted" not in rest and "Traceback" not in rest, rest
    assert "--resume" in rest
    assert len(read_poses(out)) == 1


def test_query_labels_writes_what_the_client_sends(run, tmp_path, capsys):
    from gsffs.localize.query import load_query_labels

    out = tmp_path / "labels"
    rc, err = run_cli(
        capsys, "query-labels", "--model", run["private"], "--data", run["data"], "--out", out
    )
    assert rc == 0, err
    files = sorted(out.glob("*.labels.safetensors"))
    assert len(files) == 2
    q = load_query_labels(files[0])
    assert set(q.labels) == {"coarse", "fine"} and q.labels["fine"].shape == (q.height, q.width)
    assert q.name in load_scene(run["data"]).names and q.camera is not None

    # A server's view: the private scene with its mapping cameras and the label files, no
    # data folder; the poses are those of privacy localization of the query images.
    private = tmp_path / "served.safetensors"
    rc, err = run_cli(capsys, "export-private", "--model", run["run"], "--out", private)
    assert rc == 0, err
    assert len(PrivateScene.load(private).views) == len(load_scene(run["data"]).split("mapping"))
    served, from_images = tmp_path / "served.txt", tmp_path / "images.txt"
    rc, err = run_cli(
        capsys, "localize", "--model", private, "--query-labels", out, "--out", served, *FAST
    )
    assert rc == 0, err
    rc, err = run_cli(
        capsys, "localize", "--model", run["run"], "--data", run["data"], "--mode", "privacy",
        "--out", from_images, *FAST,
    )  # fmt: skip
    assert rc == 0, err
    a, b = read_poses(served), read_poses(from_images)
    assert list(a) == list(b) and len(a) == 2
    for name in a:
        np.testing.assert_allclose(a[name], b[name], atol=1e-6)

    empty = tmp_path / "empty"
    empty.mkdir()
    cases = [
        (["--model", private, "--query-labels", out, "--mode", "feature"], "privacy mode"),
        (["--model", private], "--query-labels"),
        (["--model", run["private"], "--query-labels", out], "holds no mapping views"),
        (["--model", private, "--query-labels", empty], "no query label files"),
        (["--model", private, "--query-labels", out, "--workers", "2"], "--workers"),
        (["--model", private, "--query-labels", out, "--nets", private], "needs none"),
        (["--model", run["run"], "--data", run["data"], "--nets", private], "its own nets"),
    ]
    for argv, words in cases:
        rc, err = run_cli(capsys, "localize", *argv, "--out", tmp_path / "x.txt", *FAST)
        one_line_error(rc, err, words)

    # The map alone cannot turn query images into labels: that takes the clients' nets file,
    # found beside the map (NAME.nets.safetensors) or named with --nets.
    assert nets_path(private).is_file()
    lone = tmp_path / "lone" / "served.safetensors"
    lone.parent.mkdir()
    lone.write_bytes(private.read_bytes())
    on_images = ["localize", "--data", run["data"], "--mode", "privacy", *FAST]
    rc, err = run_cli(capsys, *on_images, "--model", lone, "--out", tmp_path / "y.txt")
    one_line_error(rc, err, "query nets file not found", str(nets_path(lone)))
    with_nets = tmp_path / "with_nets.txt"
    rc, err = run_cli(
        capsys, *on_images, "--model", lone, "--nets", nets_path(private), "--out", with_nets
    )
    assert rc == 0, err
    for name, w2c in read_poses(with_nets).items():
        np.testing.assert_allclose(w2c, b[name], atol=1e-6)
    rc, err = run_cli(
        capsys, "query-labels", "--model", nets_path(private), "--data", run["data"],
        "--out", tmp_path / "labels_from_nets",
    )  # fmt: skip
    assert rc == 0, err
    again = load_query_labels(tmp_path / "labels_from_nets" / files[0].name)
    for lv, m in q.labels.items():  # the nets file labels as the map's neighbour does
        np.testing.assert_array_equal(again.labels[lv], m)
    rc, err = run_cli(
        capsys, "export-private", "--model", run["run"], "--out", tmp_path / "p.safetensors",
        "--data", tmp_path / "nowhere",
    )  # fmt: skip
    one_line_error(rc, err, "--no-views")
