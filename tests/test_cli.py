"""The gsffs CLI: scene-info on every real data set, JSON and human output, error exit."""

from __future__ import annotations

import json
from pathlib import Path

import pycolmap
import pytest

from gsffs import cli


def _run(capsys: pytest.CaptureFixture, *argv: str) -> tuple[int, str, str]:
    rc = cli.main(list(argv))
    out = capsys.readouterr()
    return rc, out.out, out.err


@pytest.mark.realdata
@pytest.mark.parametrize(
    ("name", "fmt", "n", "splits", "res"),
    [
        ("fox", "nerf", 67, {"mapping": 50, "query": 17}, {"270x480": 67}),
        ("dino", "colmap", 16, {"mapping": 12, "query": 4}, {"640x480": 16}),
        ("stairs", "7scenes", 12, {"mapping": 6, "query": 6}, {"640x480": 12}),
    ],
)
def test_scene_info_json(capsys, request, name, fmt, n, splits, res) -> None:
    path = request.getfixturevalue(f"{name}_dir")
    args = ["scene-info", "--data", str(path), "--json"]
    if name == "fox":
        args += ["--downscale", "4"]
    rc, out, err = _run(capsys, *args)
    assert rc == 0, err
    s = json.loads(out)
    assert s["format"] == fmt and s["num_images"] == n
    assert s["splits"] == splits and s["resolutions"] == res
    assert s["has_depth"] is (name == "stairs")
    assert s["has_masks"] is False and s["num_points"] == 0
    assert s["scale"]["median_camera_distance"] > 0
    assert len(s["scale"]["bbox_extent"]) == 3
    assert s["undistorted_on_load"] == (67 if name == "fox" else 0)
    if name == "stairs":
        assert s["source"]["pseudo_gt"] == "dslam"


@pytest.mark.realdata
def test_scene_info_human(capsys, fox_dir: Path) -> None:
    rc, out, _ = _run(capsys, "scene-info", "--data", str(fox_dir), "--downscale", "4")
    assert rc == 0
    assert "format:      nerf" in out and "mapping=50" in out and "query=17" in out
    assert "270x480" in out and "fx=343.88" in out and "depth:       no" in out


@pytest.mark.realdata
def test_scene_info_binary_model(capsys, dino_dir: Path, tmp_path: Path) -> None:
    model = tmp_path / "sparse" / "0"
    model.mkdir(parents=True)
    pycolmap.Reconstruction(str(dino_dir / "sparse" / "0")).write_binary(str(model))
    (tmp_path / "images").symlink_to(dino_dir / "images")
    rc, out, err = _run(
        capsys, "scene-info", "--data", str(tmp_path), "--json", "--format", "colmap"
    )
    assert rc == 0, err
    s = json.loads(out)
    assert s["source"]["model_format"] == "binary" and s["num_images"] == 16
    assert s["splits"] == {"mapping": 16}  # no split files were written beside it
    assert any("no split" in x for x in s["notes"])
    assert s["intrinsics"][0]["fx"] == pytest.approx(3310.4)


def test_input_error_exit_2(capsys, tmp_path: Path) -> None:
    rc, out, err = _run(capsys, "scene-info", "--data", str(tmp_path / "missing"))
    assert rc == cli.EXIT_INPUT_ERROR == 2
    assert "path not found" in err and str(tmp_path / "missing") in err
    assert "Traceback" not in err and out == ""


def test_registry_plugs_in_commands(capsys) -> None:
    @cli.command("echo-test", "test only", lambda p: p.add_argument("word"))
    def _echo(args) -> int:
        print(args.word)
        return 3

    try:
        rc, out, _ = _run(capsys, "echo-test", "hi")
        assert rc == 3 and out.strip() == "hi"
    finally:
        del cli.COMMANDS["echo-test"]
    with pytest.raises(SystemExit):
        cli.main(["no-such-command"])


def _choices(parser, command: str, option: str) -> list[str]:
    sub = next(a for a in parser._actions if a.dest == "command").choices[command]
    return list(next(a for a in sub._actions if option in a.option_strings).choices)


def test_profile_and_format_choices_come_from_the_registries() -> None:
    from gsffs.audit.config import AUDIT_PROFILES
    from gsffs.data import FORMATS
    from gsffs.localize.config import LOCALIZE_PROFILES
    from gsffs.train.config import TRAIN_PROFILES

    parser = cli.build_parser()
    assert _choices(parser, "train", "--profile") == list(TRAIN_PROFILES)
    assert _choices(parser, "localize", "--profile") == list(LOCALIZE_PROFILES)
    assert _choices(parser, "privacy-audit", "--profile") == list(AUDIT_PROFILES)
    for command in ("scene-info", "train", "render", "localize"):
        assert _choices(parser, command, "--format") == ["auto", *FORMATS]


def test_a_profile_is_a_fresh_config_and_unknown_names_are_refused() -> None:
    from gsffs.errors import InputError
    from gsffs.train.config import TRAIN_PROFILES

    first = TRAIN_PROFILES["cpu"]
    first.geometry.iterations = 1
    assert TRAIN_PROFILES["cpu"].geometry.iterations != 1  # a caller's change stays its own
    with pytest.raises(InputError, match=r"unknown training profile 'gpu'.*'cpu'.*'paper'"):
        TRAIN_PROFILES["gpu"]
