"""Evaluate: benchmark shards to the paper's tables -- predict, align (MoGe), score, report.

Owns ``runner`` (the evaluation loop), ``setup`` (config, settings, benchmarks, rows), ``alignment`` and
``anchor_search`` (MoGe's scale + shift alignment), ``metric_inputs`` (input checks), ``metrics`` (Rel /
delta1, boundary F1), ``tables`` (the paper-layout report) and ``pictures`` (best and worst samples).
May import: ``pointdit.model``, ``pointdit.train`` (checkpoints, batches), ``pointdit.loading``,
``pointdit.visualize`` and ``datakit`` (the face). Used by the command line and the pipelines.
"""

from __future__ import annotations

from datakit import lazy_exports

_EXPORTS: dict[str, tuple[str, str]] = {
    "run_evaluation": ("pointdit.evaluate.runner", "run_evaluation"),
    "EvalConfig": ("pointdit.evaluate.runner", "EvalConfig"),
    "Benchmark": ("pointdit.evaluate.runner", "Benchmark"),
    "evaluate_benchmark": ("pointdit.evaluate.runner", "evaluate_benchmark"),
    "align_points": ("pointdit.evaluate.alignment", "align_points"),
    "align_depth": ("pointdit.evaluate.alignment", "align_depth"),
}

__all__ = sorted(_EXPORTS)

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
