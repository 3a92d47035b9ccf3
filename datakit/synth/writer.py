"""The raw writer: ``write_raw`` renders ``SynthConfig.n`` samples into the layout of ``datakit.synth.layout``
(``RAW_LAYOUT`` there is the one description of the files), optionally in parallel processes.

Why the bytes depend on nothing but each sample's (seed, split, index) and the rendering fields: a tree can be
extended (``start_index``), rendered by any number of workers, or regenerated, and the converter's resume and
the tests' checksums still agree.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from datakit.raw.codecs import write_json, write_png_rgb, write_png_u8, write_png_u16
from datakit.synth.config import RenderedScene, SynthConfig
from datakit.synth.layout import (
    CONFIG_FILE,
    META_FILE,
    README_FILE,
    README_TEXT,
    SCENE_FILES,
    SCENES_DIR,
    SKY_VALUE,
    scene_id,
)
from datakit.synth.render import render_sample

_FILES = dict(SCENE_FILES)


def write_scene(scene_dir: str | Path, scene: RenderedScene) -> Path:
    """Write one scene's files (rgb, depth, sky, intrinsics, meta) into ``scene_dir``."""
    d = Path(scene_dir)
    d.mkdir(parents=True, exist_ok=True)
    h, w = scene.image.shape[:2]
    write_png_rgb(d / _FILES["rgb"], scene.image)
    write_png_u16(d / _FILES["depth"], scene.depth_mm)
    write_png_u8(d / _FILES["sky"], np.where(scene.sky, SKY_VALUE, 0).astype(np.uint8))
    k = scene.k
    intr = {
        "fx": float(k[0, 0]),
        "fy": float(k[1, 1]),
        "cx": float(k[0, 2]),
        "cy": float(k[1, 2]),
        "width": int(w),
        "height": int(h),
        "convention": "corner",
    }
    write_json(d / _FILES["intrinsics"], intr)
    (d / META_FILE).write_text(json.dumps(_jsonable(scene.meta), indent=1, sort_keys=True), encoding="utf-8")
    return d


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def _write_one(args: tuple[SynthConfig, str, int]) -> str:
    cfg, out, index = args
    scene = render_sample(cfg, index)
    return str(write_scene(Path(out) / SCENES_DIR / scene_id(cfg.split, index), scene))


def write_raw(out_dir: str | Path, cfg: SynthConfig, progress: bool = True) -> list[Path]:
    """Render ``cfg.n`` scenes (indices ``start_index ..``) into the raw layout (``RAW_LAYOUT``) under ``out_dir``.

    Returns the scene folders in index order. The bytes written depend only on ``cfg``'s rendering fields and
    each sample's (seed, split, index), not on ``n``, ``workers`` or what else is in the folder.
    """
    from tqdm.auto import tqdm

    if cfg.n < 0 or cfg.start_index < 0:
        raise ValueError(f"n and start_index must be >= 0, got n={cfg.n} start_index={cfg.start_index}")
    if min(cfg.hw()) < 1 or (cfg.aspect_range is not None and min(cfg.aspect_range) <= 0):
        raise ValueError(f"bad image size {cfg.size} / aspect range {cfg.aspect_range}")
    out = Path(out_dir)
    (out / SCENES_DIR).mkdir(parents=True, exist_ok=True)
    (out / README_FILE).write_text(README_TEXT, encoding="utf-8")
    record = {
        k: v for k, v in dataclasses.asdict(cfg).items() if k != "workers"
    }  # bytes independent of workers
    (out / CONFIG_FILE).write_text(json.dumps(_jsonable(record), indent=1, sort_keys=True), encoding="utf-8")
    jobs = [(cfg, str(out), i) for i in range(cfg.start_index, cfg.start_index + cfg.n)]
    bar = tqdm(total=len(jobs), desc="synth", unit="img", disable=not progress)
    paths: list[Path] = []
    run: Callable[[tuple[SynthConfig, str, int]], str] = _write_one
    try:
        if cfg.workers > 1 and len(jobs) > 1:
            import multiprocessing as mp

            with mp.get_context("spawn").Pool(min(cfg.workers, len(jobs))) as pool:
                for p in pool.imap(run, jobs, chunksize=4):
                    paths.append(Path(p))
                    bar.update(1)
        else:
            for job in jobs:
                paths.append(Path(run(job)))
                bar.update(1)
    finally:
        bar.close()
    return paths
