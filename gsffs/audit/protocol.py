"""The privacy attack of the paper's appendix, as an audit of exported scenes.

Protocol (paper, appendix "Privacy attack"; Pittaluga et al. 2019): one inversion model per
input kind (``gsffs.audit.inputs``) and held-out (target) scene, trained on (map, image)
pairs and scored on the target's own maps by PSNR and SSIM of its reconstructions against
the real images. Scored maps are made at the target's real poses: RGB and features rendered
from the full scene, labels rendered from the private scene file (exported here, then read
back, as an attacker would), the 2D segmentation of the scene's query nets on the image.

The attacker learns from images it owns, never the target's: the corpus (generated rooms of
varied layout and light, real scenes given as ``corpus``, the images of ``train_runs``, or,
with one scene only, the views of one part of it split by camera position,
``inputs.split_views``). It turns them into the target's map spaces with the target's own
query-side nets, which every client holds (``inputs.image_maps``; the private map itself
holds none): each scene's features and label numbering are its own, so another scene's maps
teach little about the target's. The RGB reference learns from the images themselves (an RGB
render is an image), once for all targets. With two or more held-out scenes the label renders
are also scored as the map alone yields them (``labels_without_nets``: decoded by another
scene's label inverter, the attacker who holds the private map but not its nets).

The attack counts only if it works: the gate (``GATE_DB``) asks RGB and feature inversion
to beat the constant image (the corpus's mean colour) by 6 and 3 dB on the held-out scenes.

Everything lands in ``out``: ``audit.json`` (with ``gate``, ``label_vs_feature_db``,
``label_without_nets_vs_feature_db`` and the ``comparison`` at the top level), ``audit.md``,
``examples/*.png`` (original / from features / from labels),
``inverters/<target>_<kind>.safetensors``, ``private/<target>.safetensors`` and its
``private/<target>.nets.safetensors``.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from gsffs.atomic import png_bytes, write_bytes_atomic, write_json_atomic, write_text_atomic
from gsffs.audit.config import GATE_DB, AuditConfig
from gsffs.audit.inputs import (
    KIND_TITLES,
    MAP_ONLY,
    ViewMaps,
    check_kinds,
    collect_maps,
    image_maps,
    split_views,
    subsample,
)
from gsffs.audit.inverter import UNetInverter, reconstruct, save_inverter, train_inverter
from gsffs.audit.storage import storage_audit
from gsffs.configs import to_dict
from gsffs.data import Scene, load_scene
from gsffs.errors import InputError
from gsffs.model.query_nets import QueryNets, nets_path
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
    nets: QueryNets  # its query-side nets, read back from their file (what a client holds)
    scene: Scene
    storage: dict


@dataclass
class Corpus:
    """The attacker's images ([3, H, W] float32) and where each group came from."""

    images: list[torch.Tensor]
    sources: list[dict]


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
    run: str | Path,
    name: str,
    out: Path,
    progress: bool = False,
    data: str | Path | None = None,
    levels: Sequence[str] | None = None,
) -> AuditScene:
    """Load a trained run with features, export its private scene (the labels of ``levels``,
    default all) into ``out/private`` and read it back from the file (what an attacker
    holds), with the storage audit. ``data``: the run's scene, where it is no longer at the
    path the run recorded."""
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
    export_private(model, private_file, levels=levels)
    private = PrivateScene.load(private_file)
    nets = QueryNets.load(nets_path(private_file))
    storage = storage_audit(model_file, private_file)
    return AuditScene(
        name, Path(run), model_file, model, private, private_file, nets, scene, storage
    )


def corpus_downscale(folder: str | Path, configured: float, target_width: float) -> float:
    """The downscale a corpus scene loads at: ``configured`` if positive, else (0, auto) the
    one that brings its median image width to ``target_width``, the held-out scenes' working
    width. The inverter is scored at the targets' scale, so it must learn at that scale: a
    U-Net that learnt from thumbnails (generated rooms at native / 8 are 20 px wide) does not
    carry over to 160 px views, whatever its capacity."""
    if configured > 0:
        return float(configured)
    native = load_scene(folder, downscale=1.0)
    width = float(np.median([c.width for c in native.cameras]))
    return max(1.0, width / max(target_width, 1.0))


def _scene_images(scene: Scene, indices: list[int]) -> list[torch.Tensor]:
    return [torch.from_numpy(scene.load_image(i)).permute(2, 0, 1).contiguous() for i in indices]


def _image_metrics(pred: torch.Tensor, target: torch.Tensor) -> dict:
    return {"psnr": psnr(pred, target), "ssim": float(ssim(pred.clamp(0, 1), target))}


def _mean(rows: list[dict], key: str) -> float:
    return float(np.mean([r[key] for r in rows])) if rows else float("nan")


def _train(kind: str, inputs: list[torch.Tensor], targets: list[torch.Tensor], cfg: AuditConfig,
           progress: bool, desc: str) -> tuple[UNetInverter, object]:  # fmt: skip
    torch.manual_seed(cfg.seed)
    model = UNetInverter(int(inputs[0].shape[0]), cfg.inverter_width, cfg.inverter_depth)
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
        desc=desc,
    )
    return model, history


def _score(model: UNetInverter, ev: ViewMaps, kind: str, constant_psnr: float) -> tuple[dict, list]:
    """An inverter's reconstructions of ``ev.maps[kind]`` scored against the real images."""
    rows, recon = [], []
    for name, x, y in zip(ev.view_names, ev.maps[kind], ev.targets, strict=True):
        pred = reconstruct(model, x.float())
        recon.append(pred)
        rows.append({"name": name, **_image_metrics(pred, y.permute(1, 2, 0))})
    r = {
        "title": KIND_TITLES[kind],
        "channels": int(ev.channels(kind)),
        "psnr": _mean(rows, "psnr"),
        "ssim": _mean(rows, "ssim"),
        "above_constant_db": _mean(rows, "psnr") - constant_psnr,
        "lpips": None,
        "per_image": rows,
    }
    return r, recon


def run_audit(
    train_runs: Sequence[str | Path],
    eval_runs: str | Path | Sequence[str | Path],
    out: str | Path,
    cfg: AuditConfig,
    progress: bool = True,
    eval_data: str | Path | None = None,
    corpus: Sequence[str | Path] = (),
) -> dict:
    """Run the inversion attack on every held-out run and the storage audit; returns the
    report (also written to ``out/audit.json`` and ``out/audit.md``).

    The attacker's corpus: the images of ``corpus`` (scene folders, loaded at
    ``cfg.corpus_downscale``) and of ``train_runs``. A held-out run also among
    ``train_runs``, or a single one with no corpus at all, is split in two by camera
    position: one part's images join the corpus, the other is scored. ``eval_data``: the
    (single) eval run's scene, if it moved since training."""
    t_start = time.perf_counter()
    kinds = check_kinds(list(cfg.kinds))
    if cfg.n_threads > 0:
        set_threads(cfg.n_threads)
    n_threads = cfg.n_threads or None
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    say = print if progress else (lambda *a, **k: None)
    evals = [eval_runs] if isinstance(eval_runs, str | Path) else list(eval_runs)
    if not evals:
        raise InputError("the audit needs at least one held-out run")
    if eval_data is not None and len(evals) > 1:
        raise InputError("--data names the scene of one eval run; several were given")
    if cfg.attacker_nets not in ("target", "other"):
        raise InputError(f"attacker_nets must be 'target' or 'other', got {cfg.attacker_nets!r}")
    if cfg.attacker_nets == "other" and len(evals) < 2:
        raise InputError("attacker_nets=other maps through another held-out scene's nets: "
                         f"give two or more held-out runs, got {len(evals)}")  # fmt: skip

    # ---- the held-out scenes and the runs whose images only are the attacker's -----------
    eval_files = {resolve_model_path(r).resolve() for r in evals}
    train_only, split_files = [], set()
    for run in train_runs:
        f = resolve_model_path(run).resolve()
        if f in eval_files:
            split_files.add(f)
        elif f not in {resolve_model_path(r).resolve() for r in train_only}:
            train_only.append(Path(run))
    if not train_only and not corpus and len(evals) == 1:
        split_files = set(eval_files)
    folders = [Path(f) for f in corpus]
    # names that tell every source apart (room_seed0_run, room_seed1_scene, ...)
    names = _unique_names([*train_only, *map(Path, evals), *folders])
    eval_names = names[len(train_only) : len(train_only) + len(evals)]
    folder_names = names[len(train_only) + len(evals) :]
    targets = [
        load_audit_scene(r, n, out, progress, data=eval_data, levels=cfg.private_levels)
        for r, n in zip(evals, eval_names, strict=True)
    ]

    images: list[torch.Tensor] = []
    sources: list[dict] = []
    for run, name in zip(train_only, names, strict=False):
        model_file = resolve_model_path(run)
        model = SceneModel.load(model_file)
        scene = load_scene(_data_path(model, model_file), downscale=model.downscale)
        idx = subsample(list(range(len(scene))), cfg.max_views_per_scene)
        images += _scene_images(scene, idx)
        sources.append({"name": name, "kind": "trained run (its images)", "num_views": len(idx)})
    target_width = float(np.median([c.width for t in targets for c in t.scene.cameras]))
    for folder, name in zip(folders, folder_names, strict=True):
        downscale = corpus_downscale(folder, cfg.corpus_downscale, target_width)
        scene = load_scene(folder, downscale=downscale)
        idx = subsample(list(range(len(scene))), cfg.max_views_per_scene)
        images += _scene_images(scene, idx)
        sources.append({"name": name, "kind": "corpus scene", "num_views": len(idx),
                        "downscale": downscale, "width": scene.cameras[0].width})  # fmt: skip
    eval_views: dict[str, list[int]] = {}
    splits: dict[str, dict] = {}
    for t in targets:
        all_views = list(range(len(t.scene)))
        if t.model_file.resolve() in split_files:
            part_a, part_b, info = split_views(t.scene.centers, all_views, cfg.split_gap)
            part_a = subsample(part_a, cfg.max_views_per_scene)
            part_b = subsample(part_b, cfg.max_views_per_scene)
            info["num_train_views"], info["num_eval_views"] = len(part_a), len(part_b)
            info["train_views"] = [t.scene.names[i] for i in part_a]
            info["eval_views"] = [t.scene.names[i] for i in part_b]
            splits[t.name] = info
            images += _scene_images(t.scene, part_a)
            sources.append({"name": t.name, "kind": "one part of a held-out scene",
                            "num_views": len(part_a)})  # fmt: skip
            eval_views[t.name] = part_b
        else:
            eval_views[t.name] = subsample(all_views, cfg.max_views_per_scene)
    if len(splits) == len(targets) and not train_only and not corpus:
        mode = (
            "one scene, two disjoint parts by camera position"
            if len(targets) == 1
            else "each scene in two disjoint parts by camera position: one part's images in "
            "the corpus, the other part scored"
        )
    elif splits:
        mode = "corpus + one part of the held-out scene; scored on its other part"
    else:
        mode = "held-out scenes"
    say(f"[privacy-audit] protocol: {mode}; corpus {len(images)} images")

    # ---- per target: its maps, its inverters, the scores ---------------------------------
    mean_rgb = torch.stack([im.mean((1, 2)) for im in images]).mean(0)
    results: dict[str, dict] = {}
    baselines: dict[str, dict] = {}
    examples: list[Path] = []
    shared: dict[str, tuple] = {}  # kind -> (inverter, history): kinds independent of the target
    label_inverters: dict[str, tuple] = {}  # target -> (its label inverter, weights file)
    label_maps: dict[str, ViewMaps] = {}  # target -> its label renders, for the map-alone row
    render_s = 0.0
    for ti, t in enumerate(targets):
        nets = t.nets if cfg.attacker_nets == "target" else targets[(ti + 1) % len(targets)].nets
        t0 = time.perf_counter()
        ev = collect_maps(
            t.name,
            t.model,
            t.private,
            t.nets,
            t.scene,
            eval_views[t.name],
            kinds,
            n_threads,
            progress,
        )
        render_s += time.perf_counter() - t0
        base_rows = [
            _image_metrics(mean_rgb.expand(*y.shape[1:], 3).contiguous(), y.permute(1, 2, 0))
            for y in ev.targets
        ]
        baselines[t.name] = {"psnr": _mean(base_rows, "psnr"), "ssim": _mean(base_rows, "ssim")}
        results[t.name], recon = {}, {}
        for kind in kinds:
            if kind in shared:
                model, history = shared[kind]
            else:
                inputs = [
                    image_maps(nets, im.permute(1, 2, 0), [kind], t.private.levels)[kind].to(
                        torch.float16
                    )
                    for im in images
                ]
                if inputs[0].shape[0] != ev.channels(kind):
                    raise InputError(
                        f"{kind}: the attacker's nets give {inputs[0].shape[0]} channels, the "
                        f"target {t.name} renders {ev.channels(kind)} (attacker_nets="
                        f"{cfg.attacker_nets}: the scenes differ in classes, levels or dims)"
                    )
                say(f"[privacy-audit] {t.name}: inverter from {kind} ({inputs[0].shape[0]} ch)")
                model, history = _train(kind, inputs, images, cfg, progress, f"inverter[{kind}]")
                del inputs
                if kind == "rgb":
                    shared[kind] = (model, history)
            stem = kind if kind in shared else f"{t.name}_{kind}"
            weights = out / "inverters" / f"{stem}.safetensors"
            save_inverter(weights, model, {"input_kind": kind, "config": to_dict(cfg)})
            r, recon[kind] = _score(model, ev, kind, baselines[t.name]["psnr"])
            r.update(
                train_seconds=history.seconds,
                final_loss=history.final_loss,
                loss_history={"iterations": history.iterations, "losses": history.losses},
                weights=str(weights),
            )
            results[t.name][kind] = r
            if kind == "labels":
                label_inverters[t.name] = (model, weights)
                label_maps[t.name] = ViewMaps(
                    t.name, ev.view_names, ev.targets, {MAP_ONLY: ev.maps["labels"]}
                )
            say(
                f"[privacy-audit] {t.name} {kind}: PSNR {r['psnr']:.2f} dB "
                f"({r['above_constant_db']:+.2f} over the constant image), SSIM {r['ssim']:.3f}"
            )
        examples += _write_examples(out, ev, recon, kinds, cfg.num_examples)
        del ev, recon

    # The map alone: an attacker who holds a private map but not its query nets has to
    # decode its labels through some other scene's nets. Target i's label inverter learnt
    # from the corpus mapped through scene i's nets, so for scene i + 1 it is exactly the
    # inverter attacker_nets=other trains (same images, seed and settings): scored again on
    # the next scene's label renders, without training anything more.
    if cfg.attacker_nets == "target" and len(label_maps) >= 2:
        names = list(label_maps)
        for j, name in enumerate(names):
            donor = names[(j + 1) % len(names)]  # whose nets the inverter learnt through
            model, weights = label_inverters[donor]
            r, _ = _score(model, label_maps[name], MAP_ONLY, baselines[name]["psnr"])
            r.update(decoded_through=donor, weights=str(weights))
            results[name][MAP_ONLY] = r
            say(
                f"[privacy-audit] {name} labels, the map alone (decoded through {donor}'s "
                f"nets): PSNR {r['psnr']:.2f} dB ({r['above_constant_db']:+.2f})"
            )
    del label_maps

    scored = [*kinds, MAP_ONLY] if MAP_ONLY in results[targets[0].name] else kinds
    summary = {
        kind: {
            "title": KIND_TITLES[kind],
            "psnr": float(np.mean([results[t][kind]["psnr"] for t in results])),
            "ssim": float(np.mean([results[t][kind]["ssim"] for t in results])),
            "above_constant_db": float(
                np.mean([results[t][kind]["above_constant_db"] for t in results])
            ),
        }
        for kind in scored
    }
    gate = {"thresholds_db": dict(GATE_DB), "passed": None}
    for kind, key in (("rgb", "rgb_above_constant_db"), ("features", "feature_above_constant_db")):
        gate[key] = summary[kind]["above_constant_db"] if kind in summary else None
    if all(gate[k] is not None for k in ("rgb_above_constant_db", "feature_above_constant_db")):
        gate["passed"] = bool(
            gate["rgb_above_constant_db"] >= GATE_DB["rgb"]
            and gate["feature_above_constant_db"] >= GATE_DB["features"]
        )
    comparison = {}
    label_vs_feature = None
    if "features" in summary and "labels" in summary:
        label_vs_feature = summary["features"]["psnr"] - summary["labels"]["psnr"]
        comparison = {
            "label_psnr_below_feature_db": label_vs_feature,
            "per_scene_db": {
                t: results[t]["features"]["psnr"] - results[t]["labels"]["psnr"] for t in results
            },
            "target_gap_db": TARGET_GAP_DB,
            "meets_gap_target": bool(label_vs_feature >= TARGET_GAP_DB),
            "label_ssim": summary["labels"]["ssim"],
            "target_label_ssim_below": TARGET_LABEL_SSIM,
            "meets_label_ssim_target": bool(summary["labels"]["ssim"] < TARGET_LABEL_SSIM),
            # What the targets can be against this attack: an inverter that learnt no more
            # than the mean colour scores the constant image, so the widest gap that means
            # "labels hide more" is the features' lead over it, and a label SSIM under the
            # constant's would mean an inverter worse than the mean colour, not more privacy.
            "widest_gap_db": summary["features"]["above_constant_db"],
            "constant_ssim": float(np.mean([b["ssim"] for b in baselines.values()])),
        }
        if MAP_ONLY in summary:
            below = summary["features"]["psnr"] - summary[MAP_ONLY]["psnr"]
            comparison["map_alone"] = {
                "label_psnr_below_feature_db": below,
                "meets_gap_target": bool(below >= TARGET_GAP_DB),
                "label_ssim": summary[MAP_ONLY]["ssim"],
                "meets_label_ssim_target": bool(summary[MAP_ONLY]["ssim"] < TARGET_LABEL_SSIM),
                "label_above_constant_db": summary[MAP_ONLY]["above_constant_db"],
            }
    report = {
        "kind": "gsffs.privacy_audit",
        "gate": gate,
        "label_vs_feature_db": label_vs_feature,
        # the same for an attacker holding the private map but not its query nets
        "label_without_nets_vs_feature_db": comparison.get("map_alone", {}).get(
            "label_psnr_below_feature_db"
        ),
        "comparison": comparison,
        "protocol": {
            "mode": mode,
            "attack": (
                "inverters learn from the attacker's images mapped by the target's own "
                "query-side nets (gsffs.audit.inputs.image_maps); RGB from the images themselves"
                if cfg.attacker_nets == "target"
                else "inverters learn from the attacker's images mapped by ANOTHER held-out "
                "scene's query-side nets (attacker_nets=other: the map without its nets); RGB "
                "from the images themselves"
            ),
            "corpus": sources,
            "corpus_images": len(images),
            "eval_scenes": [
                {"name": t.name, "run": str(t.run), "num_views": len(eval_views[t.name])}
                for t in targets
            ],
            "splits": splits,
            "rendered": {k: KIND_TITLES[k] for k in kinds},
            "targets": "the real images at the same poses (Scene.load_image)",
        },
        "config": to_dict(cfg),
        "summary": summary,
        "results": results,
        "baseline_mean_colour": baselines,
        "lpips_note": LPIPS_NOTE,
        "storage": {t.name: t.storage for t in targets},
        "storage_ok": all(
            t.storage["private_scene"]["ok"] and t.storage["query_nets"]["ok"] for t in targets
        ),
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
    """The human report: protocol, the gate, the attack tables, the comparison, storage,
    examples."""
    p, cfg = report["protocol"], report["config"]
    corpus = ", ".join(
        f"`{s['name']}` ({s['num_views']} images"
        + (f" {s['width']} px wide" if "width" in s else "")
        + f", {s['kind']})"
        for s in p["corpus"]
    )
    lines = [
        "# Privacy audit: image inversion attack",
        "",
        f"Protocol: {p['mode']}. Attack: {p['attack']}. Inverters (U-Net, width "
        f"{cfg['inverter_width']}, depth {cfg['inverter_depth']}, {cfg['iterations']} "
        f"iterations each) learn from {p['corpus_images']} images: {corpus}; scored on "
        + ", ".join(f"`{e['name']}` ({e['num_views']} views)" for e in p["eval_scenes"])
        + " against the real images.",
    ]
    for name, s in p["splits"].items():
        lines.append(
            f"Split of `{name}`: {s['method']}; {s['num_train_views']} corpus / "
            f"{s['num_eval_views']} scored views, {s['num_dropped_views']} dropped near the cut "
            f"(gap {s['gap_fraction']})."
        )
    g = report["gate"]
    if g["passed"] is not None:
        lines += [
            "",
            f"**Gate ({'passed' if g['passed'] else 'FAILED'})**: RGB inversion "
            f"{_fmt(g['rgb_above_constant_db'])} dB above the constant image (needs >= "
            f"{g['thresholds_db']['rgb']:.0f}), feature inversion "
            f"{_fmt(g['feature_above_constant_db'])} dB (needs >= "
            f"{g['thresholds_db']['features']:.0f}), means over the held-out scenes."
            + ("" if g["passed"] else " The attack is too weak to judge the others."),
        ]
    scenes = list(report["results"])
    lines += [
        "",
        "| input | "
        + " | ".join(f"{t}: PSNR / SSIM / over constant" for t in scenes)
        + " | mean PSNR | mean SSIM |",
        "| --- | " + " | ".join("---" for _ in scenes) + " | --- | --- |",
    ]
    for kind, sm in report["summary"].items():
        cells = [
            f"{_fmt(r['psnr'])} / {_fmt(r['ssim'], 3)} / {r['above_constant_db']:+.2f}"
            for r in (report["results"][t][kind] for t in scenes)
        ]
        lines.append(
            f"| {sm['title']} | "
            + " | ".join(cells)
            + f" | {_fmt(sm['psnr'])} | {_fmt(sm['ssim'], 3)} |"
        )
    base = report["baseline_mean_colour"]
    lines.append(
        "| constant image (mean corpus colour) | "
        + " | ".join(f"{_fmt(base[t]['psnr'])} / {_fmt(base[t]['ssim'], 3)} / -" for t in scenes)
        + f" | {_fmt(float(np.mean([base[t]['psnr'] for t in scenes])))} | "
        f"{_fmt(float(np.mean([base[t]['ssim'] for t in scenes])), 3)} |"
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
            f"{_fmt(c['label_ssim'], 3)} (target < {c['target_label_ssim_below']}: {ssim_ok}); "
            "the attacker holds the scene's query nets (any client does)."
        )
        if "widest_gap_db" in c:
            lines += [
                "",
                f"Against this attack the gap can be at most {_fmt(c['widest_gap_db'])} dB "
                "(labels that taught the inverter no more than the mean colour would score the "
                f"constant image), and the constant image's own SSIM is "
                f"{_fmt(c['constant_ssim'], 3)}: a label score below the constant image's says "
                "the inverter did worse than the mean colour.",
            ]
        if "map_alone" in c:
            m = c["map_alone"]
            lines += [
                "",
                "The map alone (an attacker holding the private map, not its query nets: the "
                "labels decoded through another held-out scene's nets, by that scene's label "
                f"inverter): {_fmt(m['label_psnr_below_feature_db'])} dB below the feature "
                f"renders (target: {'met' if m['meets_gap_target'] else 'NOT met'}), "
                f"{m['label_above_constant_db']:+.2f} dB over the constant image, SSIM "
                f"{_fmt(m['label_ssim'], 3)} "
                f"(target: {'met' if m['meets_label_ssim_target'] else 'NOT met'}).",
            ]
        lines.append("")
    lines += [
        "## Storage",
        "",
        "| scene | Gaussians | full file (MiB) | full B / Gaussian (file; Gaussian arrays) | "
        "private file (MiB) | private B / Gaussian (geometry + labels) | private file check | "
        "query nets file, the clients' (MiB) | nets file check |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    mib = 1024 * 1024
    problems = []
    for name, st in report["storage"].items():
        f, pr, nets = st["full_scene"], st["private_scene"], st["query_nets"]
        lines.append(
            f"| {name} | {f['num_gaussians']} | {f['file_bytes'] / mib:.2f} | "
            f"{f['bytes_per_gaussian_file']:.1f}; {f['bytes_per_gaussian_arrays']:.1f} | "
            f"{pr['file_bytes'] / mib:.2f} | {pr['bytes_per_gaussian']:.1f} | "
            f"{'ok' if pr['ok'] else 'FAILED'} | {nets['file_bytes'] / mib:.2f} | "
            f"{'ok' if nets['ok'] else 'FAILED'} |"
        )
        problems += [f"- `{name}`: {msg}" for msg in pr["problems"]]
        problems += [f"- `{name}` nets: {msg}" for msg in nets["problems"]]
    lines.append("")
    lines.append(
        "The check: every byte of the private file is geometry, one integer label per Gaussian "
        "per level, the mapping cameras' poses and intrinsics or the header "
        "(gsffs.model.scene_file.BYTE_CLASSES), and the file passes the private scene's schema "
        "(gsffs.model.scene_file.validate_private). The query-side nets are a file apart "
        "(NAME.nets.safetensors, for the clients), checked against their own schema "
        "(gsffs.model.query_nets.validate_query_nets: encoder weights and conventions only)."
    )
    if problems:
        lines += ["", "Problems:", *problems]
    if report["examples"]:
        shown = [k for k in ("features", "labels") if k in report["summary"]]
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
