"""The best and worst samples of a benchmark as one picture (``<name>_best3_worst3.png`` of an evaluation).

``choose_best_worst`` ranks the scored samples of one setting by Rel^p; ``best_worst_grid`` draws the chosen
ones, each as a row input | GT z | aligned predicted z | error (``pointdit.visualize.prediction_panel``: a
header naming the columns in metres) under a label with its rank, Rel^p and id, wrapped onto more lines where
it is wider than the picture (``datakit.label_band``, the one text style of every picture). The
prediction is shown after the same affine alignment the metrics use, so the picture and the score agree.
Reading and predicting the chosen samples is the evaluation loop's job (``pointdit.evaluate.runner``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

Choice = tuple[str, int, float, int, str]  # (best | worst, rank from 1, Rel^p, manifest row, sample id)


def choose_best_worst(per_sample: list[dict[str, Any]], setting: str, k: int = 3) -> list[Choice]:
    """The best k samples by Rel^p (best first), then the worst k (worst first) that are not among the best."""
    scored = sorted((r[setting]["rel_p"], r["row"], r["id"]) for r in per_sample if r.get(setting))
    best = scored[:k]
    worst = [x for x in scored[::-1][:k] if x not in best]
    return [("best", i + 1, *x) for i, x in enumerate(best)] + [
        ("worst", i + 1, *x) for i, x in enumerate(worst)
    ]


def best_worst_grid(
    chosen: list[Choice],
    images: torch.Tensor,
    gt: np.ndarray,
    pred: np.ndarray,
    valid: np.ndarray,
) -> np.ndarray:
    """uint8 picture of the chosen samples: ``images`` (N,3,S,S) in [0,1], ``gt`` / ``pred`` (N,S,S,3) float32
    (the prediction in its normalised frame), ``valid`` (N,S,S) bool, in the order of ``chosen``."""
    from pointdit.evaluate.alignment import align_points_affine
    from pointdit.visualize import prediction_panel

    if not len(chosen) == len(images) == len(gt) == len(pred) == len(valid):
        raise ValueError(
            f"best_worst_grid: {len(chosen)} choices but {len(images)} images, {len(gt)} GT, "
            f"{len(pred)} predictions, {len(valid)} masks"
        )
    aligned, labels = [], []
    for j, (kind, rank, rel, _row, sid) in enumerate(chosen):
        scale, shift = align_points_affine(pred[j], gt[j], valid[j], sample_id=sid)
        aligned.append((pred[j] * scale + shift).astype(np.float32))
        labels.append(f"{kind} {rank}: Rel^p {100 * rel:.2f}  {sid}")
    if not chosen:
        return np.zeros((0, 0, 3), np.uint8)
    return prediction_panel(
        images.cpu(),
        torch.from_numpy(np.stack(gt)).permute(0, 3, 1, 2),
        torch.from_numpy(np.stack(aligned)).permute(0, 3, 1, 2),
        torch.from_numpy(np.stack(valid)),
        unit="m",  # the benchmark's metric points; the prediction aligned onto them
        row_labels=labels,  # wrapped to the picture's width: never cut
    )


__all__ = ["Choice", "best_worst_grid", "choose_best_worst"]
