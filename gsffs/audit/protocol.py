"""The privacy attack of the paper's appendix, as an audit of exported scenes.

Protocol (paper, appendix "Privacy attack"; Pittaluga et al. 2019): one inversion model per
input kind (``gsffs.audit.inputs``) is trained on (map, real image) pairs of the training
scenes and scored on a held-out scene by PSNR and SSIM of its reconstructions against the real
images. Maps are made at the real images' poses: RGB and features from the full scene, labels
from the private scene file (exported here, then read back, as an attacker would), the 2D
segmentation from the private file's encoders on the real image.

Held-out data: another scene when one is given (the paper: six 7-Scenes scenes for training,
chess for evaluation); with a single scene (only ``eval_run``, or ``eval_run`` among the
training runs) its views are split into two disjoint parts by camera position
(``inputs.split_views``): one trains, the other evaluates.

Everything lands in ``out``: ``audit.json``, ``audit.md``, ``examples/*.png`` (original /
from features / from labels), ``inverters/<kind>.safetensors``, ``private/<scene>.safetensors``.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from gsffs.atomic import png_bytes, write_bytes_atomic, write_json_atomic, write_text_atomic
from gsffs.audit.config import AuditConfig
from gsffs.audit.inputs import (
    KIND_TITLES,
    ViewMaps,
    check_kinds,
    collect_maps,
    split_views,
    subsample,
)
from gsffs.audit.inverter import UNetInverter, reconstruct, save_inverter, train_inverter
from gsffs.audit.storage import storage_audit
from gsffs.configs import to_dict
from gsffs.data import Scene, load_scene
from gsffs.errors import InputError
from gsffs.model.scene_file import PrivateScene, SceneModel, export_private, resolve_model_path
from gsffs.threads import set_threads
from gsffs.train.losses import psnr, ssim

LPIPS_NOTE = (
    "LPIPS is not computed (null): it needs pretrained AlexNet/VGG weights and none are "
    "available offline here; PSNR and SSIM are computed with gsffs.train.losses."
)
TARGET_GAP_DB = 4.0  # labels at least this many dB below features (the target)
TARGET_LABEL_SSIM = 0.3  # SSIM from labels below this


@dataclass
class AuditScene:
    """One trained run, its scene and its private export."""

    name: str
    run: Path
    model_file: Path
    model: SceneModel
    private: PrivateScene
    private_file: Path
    scene: Scene
    storage: dict


def _unique_names(paths: list[Path]) -> list[str]:
    """The shortest trailing path parts that tell the runs apart (room_seed1_run, ...)."""
    for k in range(1, 6):
        names = ["_".join(p.resolve().parts[-k:]) for p in paths]
        if len(set(names)) == len(names):
            return names
    return [f"{p.name}_{j}" for j, p in enumerate(paths)]


def _run_dir(model_file: Path) -> Path:
    # RUN/model/scene.safetensors -> RUN; a bare scene file stands for itself.
    return model_file.parent.parent if model_file.parent.name == "model" else model_file.parent


def _data_path(model: SceneModel, model_file: Path) -> Path:
    data = model.meta.get("data")
    if not data or data == "None":
        raise InputError("the model does not record its data path (meta 'data')", model_file)
    path = Path(data)
    if not path.exists() and not path.is_absolute():
        path = _run_dir(model_file) / data  # a relative path from another working directory
    if not path.exists():
        raise InputError(
            f"the model was trained on {data!r}, which is not there any more", model_file
        )
    return path


def load_audit_scene(
    run: str | Path, name: str, out: Path, progress: bool = False, data: str | Path | None = None
) -> AuditScene:
    """Load a trained run with features, export its private scene into ``out/private`` and
    read it back from the file (what an attacker holds), with the storage audit. ``data``:
    the run's scene, where it is no longer at the path the run recorded."""
    model_file = resolve_model_path(run)
    model = SceneModel.load(model_file)
    if model.features is None:
        raise InputError(
            "the privacy audit needs a run with features (gsffs train --stage all)", model_file
        )
    scene = load_scene(
        _data_path(model, model_file) if data is None else data, downscale=model.downscale
    )
    private_file = out / "private" / f"{name}.safetensors"
    if progress:
        print(f"[privacy-audit] {name}: exporting the private scene -> {private_file}")
    export_private(model, private_file)
    private = PrivateScene.load(private_file)
    storage = storage_audit(model_file, private_file)
    return AuditScene(name, Path(run), model_file, model, private, private_file, scene, storage)


def _check_channels(sets: list[ViewMaps], kinds: list[str]) -> None:
    for kind in kinds:
        chans = {s.scene_name: s.channels(kind) for s in sets}
        if len(set(chans.values())) > 1:
            raise InputError(
                f"the scenes' {kind} maps have different channel counts {chans}: one inverter "
                "needs the same feature dim, levels and number of classes in every scene"
            )


def _image_metrics(pred: torch.Tensor, target: torch.Tensor) -> dict:
    return {"psnr": psnr(pred, target), "ssim": float(ssim(pred.clamp(0, 1), target))}


def _mean(rows: list[dict], key: str) -> float:
    return float(np.mean([r[key] for r in rows])) if rows else float("nan")


def run_audit(
    train_runs: Sequence[str | Path],
    eval_run: str | Path,
    out: str | Path,
    cfg: AuditConfig,
    progress: bool = True,
    eval_data: str | Path | None = None,
) -> dict:
    """Run the inversion attack and the storage audit; returns the report (also written to
    ``out/audit.json`` and ``out/audit.md``). ``eval_data``: the eval run's scene, if it
    moved since training."""
    t_start = time.perf_counter()
    kinds = check_kinds(list(cfg.kinds))
    if cfg.n_threads > 0:
        set_threads(cfg.n_threads)
    n_threads = cfg.n_threads or None
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    say = print if progress else (lambda *a, **k: None)

    # ---- scenes: distinct runs, the eval run last -------------------------------------------
    eval_file = resolve_model_path(eval_run).resolve()
    others, seen, eval_in_train = [], {eval_file}, False
    for run in train_runs:
        f = resolve_model_path(run).resolve()
        eval_in_train |= f == eval_file
        if f not in seen:
            seen.add(f)
            others.append(Path(run))
    # The eval scene also trains (or is the only one): split it into two disjoint parts.
    split_eval = eval_in_train or not others
    names = _unique_names([*others, Path(eval_run)])
    scenes = [
        load_audit_scene(r, n, out, progress, data=eval_data if r is eval_run else None)
        for r, n in zip([*others, eval_run], names, strict=True)
    ]
    ev = scenes[-1]

    # ---- views ------------------------------------------------------------------------------
    all_eval = list(range(len(ev.scene)))
    split_info = None
    if split_eval:
        part_a, part_b, split_info = split_views(ev.scene.centers, all_eval, cfg.split_gap)
        part_a = subsample(part_a, cfg.max_views_per_scene)
        part_b = subsample(part_b, cfg.max_views_per_scene)
        split_info["num_train_views"], split_info["num_eval_views"] = len(part_a), len(part_b)
        split_info["train_views"] = [ev.scene.names[i] for i in part_a]
        split_info["eval_views"] = [ev.scene.names[i] for i in part_b]
    else:
        part_a, part_b = [], subsample(all_eval, cfg.max_views_per_scene)
    train_sets_spec = [
        (s, subsample(list(range(len(s.scene))), cfg.max_views_per_scene)) for s in scenes[:-1]
    ]
    if part_a:
        train_sets_spec.append((ev, part_a))
    if split_eval and not others:
        mode = "one scene, two disjoint parts by camera position"
    elif split_eval:
        mode = "other scenes + one part of the eval scene; evaluated on its other part"
    else:
        mode = "held-out scene"
    say(f"[privacy-audit] protocol: {mode}")

    t0 = time.perf_counter()
    train_sets = [
        collect_maps(s.name, s.model, s.private, s.scene, idx, kinds, n_threads, progress)
        for s, idx in train_sets_spec
    ]
    eval_set = collect_maps(
        ev.name, ev.model, ev.private, ev.scene, part_b, kinds, n_threads, progress
    )
    render_s = time.perf_counter() - t0
    _check_channels([*train_sets, eval_set], kinds)
    targets = [t for s in train_sets for t in s.targets]
    say(
        f"[privacy-audit] maps: {len(targets)} training views, {len(eval_set.targets)} held-out "
        f"views ({render_s:.0f} s)"
    )

    # ---- one inverter per kind --------------------------------------------------------------
    results: dict[str, dict] = {}
    recon: dict[str, list[torch.Tensor]] = {}
    for kind in kinds:
        inputs = [m for s in train_sets for m in s.maps[kind]]
        torch.manual_seed(cfg.seed)
        model = UNetInverter(int(inputs[0].shape[0]), cfg.inverter_width, cfg.inverter_depth)
        say(f"[privacy-audit] training the inverter from {kind} ({inputs[0].shape[0]} channels)")
        history = train_inverter(
            model,
            inputs,
            targets,
            cfg.iterations,
            cfg.batch_size,
            cfg.crop_size,
            cfg.lr,
            cfg.lambda_ssim,
            cfg.flip,
            cfg.seed,
            cfg.log_interval,
            progress,
            desc=f"inverter[{kind}]",
        )
        weights = out / "inverters" / f"{kind}.safetensors"
        save_inverter(weights, model, {"input_kind": kind, "config": to_dict(cfg)})
        recon[kind] = []
        rows = []
        for name, x, y in zip(
            eval_set.view_names, eval_set.maps[kind], eval_set.targets, strict=True
        ):
            pred = reconstruct(model, x.float())
            recon[kind].append(pred)
            rows.append({"name": name, **_image_metrics(pred, y.permute(1, 2, 0))})
        results[kind] = {
            "title": KIND_TITLES[kind],
            "channels": int(inputs[0].shape[0]),
            "psnr": _mean(rows, "psnr"),
            "ssim": _mean(rows, "ssim"),
            "lpips": None,
            "train_seconds": history.seconds,
            "final_loss": history.final_loss,
            "loss_history": {"iterations": history.iterations, "losses": history.losses},
            "weights": str(weights),
            "per_image": rows,
        }
        say(
            f"[privacy-audit] {kind}: PSNR {results[kind]['psnr']:.2f} dB, SSIM "
            f"{results[kind]['ssim']:.3f} ({history.seconds:.0f} s)"
        )

    # A floor to read the numbers against: every pixel the mean training colour.
    mean_rgb = torch.stack([t.float().mean((1, 2)) for t in targets]).mean(0)
    base_rows = [
        _image_metrics(mean_rgb.expand(*y.shape[1:], 3).contiguous(), y.permute(1, 2, 0))
        for y in eval_set.targets
    ]
    baseline = {"psnr": _mean(base_rows, "psnr"), "ssim": _mean(base_rows, "ssim")}

    examples = _write_examples(out, eval_set, recon, kinds, cfg.num_examples)
    comparison = {}
    if "features" in results and "labels" in results:
        gap = results["features"]["psnr"] - results["labels"]["psnr"]
        comparison = {
            "label_psnr_below_feature_db": gap,
            "target_gap_db": TARGET_GAP_DB,
            "meets_gap_target": bool(gap >= TARGET_GAP_DB),
            "label_ssim": results["labels"]["ssim"],
            "target_label_ssim_below": TARGET_LABEL_SSIM,
            "meets_label_ssim_target": bool(results["labels"]["ssim"] < TARGET_LABEL_SSIM),
        }
    report = {
        "kind": "gsffs.privacy_audit",
        "protocol": {
            "mode": mode,
            "train_scenes": [
                {"name": s.name, "run": str(s.run), "num_views": len(idx)}
                for s, idx in train_sets_spec
            ],
            "eval_scene": {"name": ev.name, "run": str(ev.run), "num_views": len(part_b)},
            "split": split_info,
            "rendered": {k: KIND_TITLES[k] for k in kinds},
            "targets": "the real images at the same poses (Scene.load_image)",
        },
        "config": to_dict(cfg),
        "results": results,
        "baseline_mean_colour": baseline,
        "comparison": comparison,
        "lpips_note": LPIPS_NOTE,
        "storage": {s.name: s.storage for s in scenes},
        "storage_ok": all(s.storage["private_scene"]["ok"] for s in scenes),
        "examples": [str(p) for p in examples],
        "seconds": {"render": render_s, "total": time.perf_counter() - t_start},
    }
    write_json_atomic(out / "audit.json", report)
    write_text_atomic(out / "audit.md", markdown_report(report, out))
    say(f"[privacy-audit] report -> {out / 'audit.md'}, {out / 'audit.json'}")
    return report


def _write_examples(
    out: Path,
    eval_set: ViewMaps,
    recon: dict[str, list[torch.Tensor]],
    kinds: list[str],
    count: int,
) -> list[Path]:
    """Triptychs original / from features / from labels (the kinds present, in that order)."""
    n = len(eval_set.targets)
    if count <= 0 or n == 0:
        return []
    shown = [k for k in ("features", "labels") if k in kinds] or kinds[:2]
    written = []
    for j in dict.fromkeys(np.linspace(0, n - 1, min(count, n)).round().astype(int).tolist()):
        tiles = [eval_set.targets[j].float().permute(1, 2, 0).numpy()]
        tiles += [recon[k][j].numpy() for k in shown]
        stem = Path(eval_set.view_names[j]).stem
        path = out / "examples" / f"{eval_set.scene_name}_{stem}_triptych.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        write_bytes_atomic(path, png_bytes(np.concatenate(tiles, 1)))
        written.append(path)
    return written


def _fmt(v: float | None, digits: int = 2) -> str:
    return "null" if v is None or not np.isfinite(v) else f"{v:.{digits}f}"


def markdown_report(report: dict, out: Path) -> str:
    """The human report: protocol, the attack table, the comparison, storage, examples."""
    p = report["protocol"]
    trains = ", ".join(f"`{s['name']}` ({s['num_views']} views)" for s in p["train_scenes"])
    ev = p["eval_scene"]
    lines = [
        "# Privacy audit: image inversion attack",
        "",
        f"Protocol: {p['mode']}. Inverters (U-Net, width {report['config']['inverter_width']}, "
        f"depth {report['config']['inverter_depth']}, {report['config']['iterations']} "
        f"iterations each) trained on {trains}; scored on `{ev['name']}` "
        f"({ev['num_views']} views) against the real images.",
    ]
    if p["split"]:
        s = p["split"]
        lines.append(
            f"Split: {s['method']}; {s['num_train_views']} train / {s['num_eval_views']} eval "
            f"views, {s['num_dropped_views']} dropped near the cut (gap {s['gap_fraction']})."
        )
    lines += [
        "",
        "| input | channels | PSNR (dB) | SSIM | LPIPS | train s |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for r in report["results"].values():
        lines.append(
            f"| {r['title']} | {r['channels']} | {_fmt(r['psnr'])} | {_fmt(r['ssim'], 3)} | "
            f"null | {r['train_seconds']:.0f} |"
        )
    b = report["baseline_mean_colour"]
    lines.append(
        f"| constant image (mean training colour) | 0 | {_fmt(b['psnr'])} | "
        f"{_fmt(b['ssim'], 3)} | null | - |"
    )
    lines += ["", report["lpips_note"], ""]
    c = report["comparison"]
    if c:
        gap_ok = "met" if c["meets_gap_target"] else "NOT met"
        ssim_ok = "met" if c["meets_label_ssim_target"] else "NOT met"
        lines.append(
            f"Labels vs features: reconstructions from label renders are "
            f"{_fmt(c['label_psnr_below_feature_db'])} dB below those from feature renders "
            f"(target >= {c['target_gap_db']:.0f} dB: {gap_ok}); SSIM from labels "
            f"{_fmt(c['label_ssim'], 3)} (target < {c['target_label_ssim_below']}: {ssim_ok})."
        )
        lines.append("")
    lines += [
        "## Storage",
        "",
        "| scene | Gaussians | full file (MiB) | full B / Gaussian (file; Gaussian arrays) | "
        "private file (MiB) | private B / Gaussian (geometry + labels) | encoders (MiB) | "
        "private file check |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    mib = 1024 * 1024
    problems = []
    for name, st in report["storage"].items():
        f, pr = st["full_scene"], st["private_scene"]
        lines.append(
            f"| {name} | {f['num_gaussians']} | {f['file_bytes'] / mib:.2f} | "
            f"{f['bytes_per_gaussian_file']:.1f}; {f['bytes_per_gaussian_arrays']:.1f} | "
            f"{pr['file_bytes'] / mib:.2f} | "
            f"{pr['bytes_per_gaussian']:.1f} | {pr['encoder_bytes'] / mib:.2f} | "
            f"{'ok' if pr['ok'] else 'FAILED'} |"
        )
        problems += [f"- `{name}`: {msg}" for msg in pr["problems"]]
    lines.append("")
    lines.append(
        "The check: every byte of the private file is geometry, one integer label per Gaussian "
        "per level, the mapping cameras' poses and intrinsics, the query-side encoder weights "
        "or the header (gsffs.model.scene_file.BYTE_CLASSES), and the file passes the private "
        "scene's schema (gsffs.model.scene_file.validate_private)."
    )
    if problems:
        lines += ["", "Problems:", *problems]
    if report["examples"]:
        shown = [k for k in ("features", "labels") if k in report["results"]]
        lines += [
            "",
            "## Examples",
            "",
            f"Left to right: original, from {', from '.join(shown)}.",
            "",
        ]
        for path in report["examples"]:
            rel = Path(path).relative_to(out) if Path(path).is_relative_to(out) else Path(path)
            lines.append(f"![{rel.stem}]({rel.as_posix()})")
    lines += ["", f"Total time: {report['seconds']['total']:.0f} s."]
    return "\n".join(lines) + "\n"
