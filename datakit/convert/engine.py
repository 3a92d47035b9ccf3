"""The conversion engine: discover -> plan shards -> one task per shard -> manifest.

Each task owns whole shards: it loads, validates and cleans its samples, writes the shard under a temporary
name, renames it into place and only then publishes a small "part" file with the manifest rows and the
failures of that shard. The driver writes the manifest from the parts in plan order, so the output is
identical whatever the number of workers, and a rerun skips every shard whose part is published (resume
after a crash or Ctrl-C). Tasks run on Ray (local by default, a cluster with ``address``) or in-process
(``use_ray=False``, the same code path, for tests and debugging).

Nothing is silently dropped: discovered = converted + failed, and samples the dataset itself excludes are
listed separately with their reason.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import re
import shutil
import sys
import time
import traceback
from collections import Counter
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from datakit.convert.publish import loc, out_location, write_shard_at
from datakit.convert.src_links import check_links
from datakit.fields import Rule, check_value
from datakit.format import manifest as mf
from datakit.format.shard_codecs import ImageCodecSpec
from datakit.format.shards import SHARD_FORMAT_VERSION, SHARDS_DIR, check_points_dtype, write_shard
from datakit.schema import Sample
from datakit.sources import SampleRef, Source, get_source, parse_options
from datakit.store.core import is_url, parse_temp_name
from datakit.store.lock import writer_lock

PARTS_DIR = "parts"
PLAN_FILE = "plan.json"


@dataclass
class ConvertConfig:
    source: str
    src: str | Path
    out: str | Path
    options: Any = None  # the source's Options instance, or a dict of key -> value (strings are parsed)
    shard_size: int = 64
    workers: int | None = None  # local Ray CPUs; None = all cores
    address: str | None = None  # join an existing Ray cluster
    connect_timeout: float | None = 30.0  # seconds to wait for that cluster (None: Ray's own, unbounded)
    limit: int | None = None  # convert only the first N discovered samples
    use_ray: bool = True
    progress: bool = True
    points_dtype: str | None = None  # float16 | float32; None = the converter's default (benchmarks: float32)
    image_codec: str = "lossless"  # or "jpeg:Q" (opt-in lossy); recorded in the manifest metadata
    follow_external_symlinks: bool = False  # read through links out of --src (convert.src_links)


@dataclass
class ConversionReport:
    dataset: str
    out: str
    discovered: int
    converted: int
    failed: int
    excluded: int
    shards_total: int
    shards_reused: int
    counters: dict[str, float] = field(default_factory=dict)
    seconds: float = 0.0

    def summary(self) -> str:
        lines = [
            f"{self.dataset}: discovered {self.discovered}, converted {self.converted}, failed {self.failed}"
            f" (excluded by the dataset: {self.excluded})",
            f"shards: {self.shards_total} ({self.shards_reused} reused from a previous run), {self.seconds:.1f} s",
        ]
        if self.counters:
            lines.append("counters: " + ", ".join(f"{k}={v:g}" for k, v in sorted(self.counters.items())))
        if self.failed:
            lines.append(f"failures listed in {loc(self.out, mf.FAILURES_FILE)}")
        return "\n".join(lines)


@dataclass(frozen=True)
class ShardPlan:
    name: str
    refs: tuple[SampleRef, ...]
    points_dtype: str = "float16"  # how the shard stores its samples (datakit.format.shards.write_shard)
    image_codec: str = "lossless"


def build_options(source_cls: type[Source], options: Any) -> Any:
    """The source's Options from an instance or a dict (strings are parsed); errors name the source."""
    if options is None:
        return source_cls.Options()
    if isinstance(options, dict):
        try:
            if all(isinstance(v, str) for v in options.values()):
                return parse_options(source_cls.Options, options)
            return source_cls.Options(**options)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{source_cls.name}: {exc}") from None
    return options


def plan_shards(refs: list[SampleRef], shard_size: int) -> list[ShardPlan]:
    """Group references by their known resolution (first-seen order), then cut into shards of ``shard_size``."""
    if shard_size < 1:
        raise ValueError(f"shard size must be >= 1, got {shard_size}")
    groups: dict[Any, list[SampleRef]] = {}
    for ref in refs:
        groups.setdefault(ref.hw, []).append(ref)
    plans: list[ShardPlan] = []
    for group in groups.values():
        for start in range(0, len(group), shard_size):
            plans.append(ShardPlan(f"shard_{len(plans):05d}", tuple(group[start : start + shard_size])))
    return plans


def shard_storage(cfg: ConvertConfig, source: Source) -> dict[str, str]:
    """How the shards store samples (validated before any work starts): recorded in the manifest metadata."""
    dtype = cfg.points_dtype or getattr(source, "points_dtype", "float16")
    return {
        "points_dtype": check_points_dtype(dtype),
        "image_codec": str(ImageCodecSpec.parse(cfg.image_codec)),
        "shard_format_version": str(SHARD_FORMAT_VERSION),
    }


def _fingerprint(source: Source, plans: list[ShardPlan]) -> str:
    h = hashlib.sha256()
    h.update(f"{source.name}:{source.version}:".encode())
    h.update(json.dumps(source.options_dict(), sort_keys=True, default=str).encode())
    for p in plans:
        h.update(f"{p.name}:{p.points_dtype}:{p.image_codec}".encode())
        for r in p.refs:
            h.update(r.id.encode())
    return h.hexdigest()


def convert_shard(source: Source, plan: ShardPlan, out: str | Path) -> dict:
    """Load, validate and write one shard; publish its part file; return rows, failures and counters."""
    out = out_location(out)  # a directory or an object-store URL (datakit.convert.publish)
    started, cpu0 = time.time(), time.process_time()
    samples: list[Sample] = []
    failures: list[dict] = []
    counters: Counter = Counter()
    for ref in plan.refs:
        try:
            sample = source.load(ref)
            sample.meta.setdefault("dataset", source.name)
            sample.validate()
            counters.update(sample.meta.pop("counters", {}) or {})
            samples.append(sample.cleaned())
        except Exception as exc:  # noqa: BLE001 - every failure is recorded, none crashes the conversion
            failures.append({"id": f"{source.name}/{ref.id}", "source": ref.source, "reason": _reason(exc)})
    rows: list[dict] = []
    try:
        if samples:
            writer = write_shard_at if is_url(out) else write_shard  # an object store: local temp + upload
            stored = writer(
                out, plan.name, samples, points_dtype=plan.points_dtype, image_codec=plan.image_codec
            )
            rows = [mf.manifest_row(s, st) for s, st in zip(samples, stored, strict=True)]
        part = {"shard": plan.name, "rows": rows, "failures": failures, "counters": dict(counters)}
        # where and when it ran (provenance: a cluster test checks every node took work; the bench's timeline)
        part.update(node=_node_id(), pid=os.getpid(), started=started, seconds=time.time() - started)
        part["cpu_seconds"] = time.process_time() - cpu0
        mf.write_json_at(loc(out, PARTS_DIR, f"{plan.name}.json"), part)  # the shard's commit object
    except OSError as exc:  # a full disk stops the run with one line (a sample's own fault is recorded above)
        if exc.errno == errno.ENOSPC:
            raise DiskFull(f"no space left on device while writing shard {plan.name} under {out}") from None
        raise
    return part


# A shard task whose worker process dies (killed, out of memory, a crashed native library) is run again this
# many times by Ray before the conversion stops with one line; published shards are kept for the rerun.
RAY_TASK_RETRIES = 3


class WorkerLost(RuntimeError):
    """A shard's Ray worker died on every try: the conversion stops with one line saying why."""


def worker_lost_message(exc: BaseException, plan: ShardPlan | None, out) -> str:
    """One line from Ray's error: which shard, how the worker ended (Ray's own words), and what to do."""
    text = " ".join(str(exc).split())
    kind = type(exc).__name__
    if kind == "OutOfMemoryError":
        why = "killed by Ray's memory monitor (the node ran short of memory; fewer --workers use less)"
    else:
        detail = re.search(r"Worker exit detail: (.*?)(?: The worker may have| Worker exit type|$)", text)
        exit_type = re.search(r"Worker exit type: (\w+)", text)
        why = (detail.group(1).strip().rstrip(".") if detail else text[:200]) + (
            f" ({exit_type.group(1)})" if exit_type else ""
        )
    shard = plan.name if plan is not None else "a shard"
    return (
        f"the Ray worker converting {shard} was lost {RAY_TASK_RETRIES + 1} times: {kind}: {why}; "
        f"shards already published under {out} are kept: rerun the same command to resume"
    )


class DiskFull(RuntimeError):
    """The output's device is full: the conversion stops (a rerun resumes once there is space)."""


def _node_id() -> str:
    """The Ray node this process runs on, or "local" outside Ray."""
    ray = sys.modules.get("ray")
    if ray is None or not ray.is_initialized():
        return "local"
    return ray.get_runtime_context().get_node_id()


def _reason(exc: BaseException) -> str:
    msg = f"{type(exc).__name__}: {exc}"
    tb = traceback.extract_tb(exc.__traceback__)
    if tb:
        last = tb[-1]
        msg += f" [at {Path(last.filename).name}:{last.lineno}]"
    return msg


def _load_part(out: Path | str, name: str) -> dict | None:
    """A shard's part record, or None when it is missing or unreadable (the shard is then redone)."""
    try:
        return mf.read_json_at(loc(out, PARTS_DIR, f"{name}.json"))
    except json.JSONDecodeError:
        return None


def _run_ray(
    source: Source, todo: list[ShardPlan], out: Path, cfg: ConvertConfig, on_done, on_started=lambda: None
) -> None:
    """Convert the shards of ``todo`` as Ray tasks; ``on_started()`` once Ray is up, ``on_done(part)`` per shard."""
    import ray

    from datakit.convert.ray_local import init_cluster, init_local, shutdown_local

    started_here = not ray.is_initialized()
    if started_here:
        if cfg.address:  # a cluster is used exactly as its operator configured it
            init_cluster(cfg.address, timeout=cfg.connect_timeout)
        else:  # a private session: loopback only, reaped with this driver (datakit.convert.ray_local)
            init_local(num_cpus=cfg.workers or os.cpu_count())
    on_started()
    remote = ray.remote(num_cpus=1, max_retries=RAY_TASK_RETRIES)(convert_shard)
    source_ref = ray.put(source)
    # At most `workers` shards in flight (all cores of the cluster when None): --workers also caps a
    # conversion that joins a shared cluster, and tests can compare 1 and 2 workers in one Ray session.
    limit = cfg.workers or len(todo)
    if started_here and not cfg.address:
        # Our own session has exactly `workers` CPUs, so Ray already caps the running shards; one more
        # queued per worker means a worker never idles for the driver's get -> submit round trip.
        limit *= 2
    # Largest shards first (a group's last shard is short): the tail, where one worker is left alone with
    # the final shard, is then as short as it can be. The manifest is written in plan order regardless.
    queue = sorted(todo, key=lambda plan: -len(plan.refs))
    pending: dict = {}
    plan_of: dict = {}  # finished task -> its plan, to name the shard when its worker was lost
    try:
        while queue or pending:
            while queue and len(pending) < limit:
                plan = queue.pop(0)
                pending[remote.remote(source_ref, plan, str(out))] = plan
            done, _ = ray.wait(list(pending), num_returns=1)
            for obj in done:
                plan_of[obj] = pending.pop(obj)
                try:
                    part = ray.get(obj)
                except ray.exceptions.RayTaskError as exc:
                    if isinstance(exc.cause, DiskFull):  # one line, not the remote traceback
                        raise DiskFull(str(exc.cause)) from None
                    raise
                except ray.exceptions.RayError as exc:  # the worker itself was lost, RAY_TASK_RETRIES times
                    raise WorkerLost(worker_lost_message(exc, plan_of.get(obj), out)) from None
                on_done(part)
    except BaseException:
        for obj in pending:
            ray.cancel(obj, force=True)
        raise
    finally:
        if started_here:  # a session we started must not keep its workers (and cores) after the conversion
            shutdown_local()  # ray.shutdown(), then the watchdog reaps what is left of a local session


def check_config(cfg: ConvertConfig) -> None:
    """Refuse a bad configuration before anything is read or written; each error names field and value."""
    for name, typ in (("shard_size", int), ("limit", int | None), ("workers", int | None)):  # None: all
        check_value(getattr(cfg, name), typ, Rule(ge=1), name)  # "limit=0: expected an integer >= 1 or null"
    check_value(cfg.connect_timeout, float | None, Rule(gt=0), "connect_timeout")
    if not is_url(cfg.out) and Path(cfg.out).exists() and not Path(cfg.out).is_dir():
        raise ValueError(
            f"out={str(cfg.out)!r} is an existing file; --out must be a directory (new or a "
            "previous conversion's)"
        )


def convert(cfg: ConvertConfig) -> ConversionReport:
    """Convert one dataset; see the module docstring. Holds the output's writer lock for the whole run."""
    t0 = time.time()
    check_config(cfg)
    source_cls = get_source(cfg.source)
    source = source_cls(cfg.src, build_options(source_cls, cfg.options))  # options are validated here
    source.check_root()
    created = not is_url(cfg.out) and not os.path.lexists(cfg.out)  # this run makes the folder
    with writer_lock(cfg.out, remove_empty=True):
        out = out_location(cfg.out)
        if not is_url(out):  # an object store has no temporaries: shards are uploaded from a local temp dir
            remove_stale_temps(out)
        done = False
        try:
            report = _convert_locked(cfg, source, out, t0)
            done = True
            return report
        except OSError as exc:
            if exc.errno == errno.ENOSPC and not isinstance(exc, DiskFull):
                what = Path(exc.filename).name if exc.filename else "the manifest"
                raise DiskFull(f"no space left on device while writing {what} under {out}") from exc
            raise
        finally:
            if created and not done:  # failed: leave no empty folder behind
                remove_unpublished(Path(out))  # (the writer lock goes with the folder, datakit.store.lock)


def remove_unpublished(out: Path) -> bool:
    """Empty ``out`` (bar its writer lock, which the lock removes with the folder) when it holds nothing but
    what a run writes before its first shard is published: ``plan.json``, empty ``parts/`` and ``shards/``,
    this engine's temporaries. True if it did; anything else there keeps the folder as it is."""
    from datakit.store.lock import LOCK_NAME

    ours = {LOCK_NAME, PLAN_FILE}
    for p in out.rglob("*"):
        rel = p.relative_to(out)
        temp = any(parse_temp_name(part) is not None for part in rel.parts)
        if p.is_symlink() or (p.is_file() and rel.as_posix() not in ours and not temp):
            return False
    (out / PLAN_FILE).unlink(missing_ok=True)
    for sub in (PARTS_DIR, SHARDS_DIR):
        if (out / sub).is_dir():
            shutil.rmtree(out / sub)
    return True


def remove_stale_temps(out: Path) -> list[Path]:
    """Remove the temporary shards and part files an earlier (crashed) run left under ``out``.

    Only called with the writer lock held, so no other conversion is writing here; only this engine's own
    temporary names are touched (``datakit.store.core``'s ``.tmp-<pid>-<uuid>-<name>`` in ``shards/`` and
    ``parts/``, and ``shards/.tmp-shard_*`` of earlier versions), never anything else.
    """
    removed: list[Path] = []
    for sub in (SHARDS_DIR, PARTS_DIR):
        for p in sorted(out.glob(f"{sub}/.tmp-*")):
            ours = parse_temp_name(p.name) is not None or (
                sub == SHARDS_DIR and p.name.startswith(".tmp-shard_")
            )
            if not ours:
                continue
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
            removed.append(p)
    return removed


def _convert_locked(cfg: ConvertConfig, source: Source, out: Path, t0: float) -> ConversionReport:
    discovery = source.discover()
    refs = list(discovery.refs)
    if cfg.limit is not None:
        refs = refs[: cfg.limit]
    if not cfg.follow_external_symlinks:
        check_links(source.root, refs)  # before anything is read (one line naming the link and its target)
    ids = [r.id for r in refs]
    if len(set(ids)) != len(ids):
        dup = [i for i, c in Counter(ids).items() if c > 1][:5]
        raise RuntimeError(f"{source.name}: discovery returned duplicate sample ids, e.g. {dup}")
    plans = plan_shards(refs, cfg.shard_size)
    storage = shard_storage(cfg, source)
    plans = [
        replace(p, points_dtype=storage["points_dtype"], image_codec=storage["image_codec"]) for p in plans
    ]
    fingerprint = _fingerprint(source, plans)

    plan_path = loc(out, PLAN_FILE)
    previous_plan = mf.read_json_at(plan_path)
    if previous_plan is not None:
        previous = previous_plan.get("fingerprint")
        if previous != fingerprint:
            raise RuntimeError(
                f"{out} holds a different conversion (other dataset, options, shard size, limit or raw files); "
                "use a new --out directory or delete this one"
            )
    mf.write_json_at(plan_path, {"fingerprint": fingerprint, "shards": [p.name for p in plans]})

    parts: dict[str, dict] = {}
    for plan in plans:
        part = _load_part(out, plan.name)
        if part is not None:
            parts[plan.name] = part
    reused = len(parts)
    todo = [p for p in plans if p.name not in parts]

    failed_so_far = sum(len(p["failures"]) for p in parts.values())
    bars: list = []  # opened once the work can start: a cluster that cannot be reached prints only its one line

    def open_bar() -> None:
        if not bars:
            bars.append(_progress(len(refs), cfg.progress, source.name))
            bars[0].update(sum(len(p["rows"]) + len(p["failures"]) for p in parts.values()))

    def on_done(part: dict) -> None:
        nonlocal failed_so_far
        open_bar()
        parts[part["shard"]] = part
        failed_so_far += len(part["failures"])
        bars[0].update(len(part["rows"]) + len(part["failures"]))
        bars[0].set_postfix(shards=f"{len(parts)}/{len(plans)}", failed=failed_so_far)

    try:
        if cfg.use_ray and todo:
            _run_ray(source, todo, out, cfg, on_done, on_started=open_bar)
        else:
            open_bar()
            for plan in todo:
                on_done(convert_shard(source, plan, out))
    finally:
        for bar in bars:
            bar.close()

    rows = [r for p in plans for r in parts[p.name]["rows"]]
    failures = [f for p in plans for f in parts[p.name]["failures"]]
    counters: Counter = Counter()
    for p in plans:
        counters.update(parts[p.name].get("counters", {}))
    excluded = [{"path": e.path, "reason": e.reason} for e in discovery.excluded]
    mf.write_manifest(out, rows, source.name, source.version, storage=storage)
    mf.write_failures(out, failures)
    mf.write_excluded(out, excluded)

    report = ConversionReport(
        dataset=source.name,
        out=str(out),
        discovered=len(refs),
        converted=len(rows),
        failed=len(failures),
        excluded=len(excluded),
        shards_total=len(plans),
        shards_reused=reused,
        counters=dict(counters),
        seconds=time.time() - t0,
    )
    if report.discovered != report.converted + report.failed:
        raise RuntimeError(f"internal error: {report.discovered} != {report.converted} + {report.failed}")
    mf.write_provenance(
        out,
        {
            "dataset": source.name,
            "converter": f"{type(source).__module__}.{type(source).__name__}",
            "converter_version": source.version,
            "options": source.options_dict(),
            "source_root": str(Path(cfg.src).resolve()),
            "shard_size": cfg.shard_size,
            "limit": cfg.limit,
            "counts": {
                "discovered": report.discovered,
                "converted": report.converted,
                "failed": report.failed,
                "excluded": report.excluded,
            },
            "counters": report.counters,
            "shards": len(plans),
            "storage": storage,
            "points_dtype_note": "float16: rel. error <= 2^-11 (float32 where a coordinate exceeds 65000 m)",
            "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "seconds": round(report.seconds, 3),
            "python": sys.version.split()[0],
            "fingerprint": fingerprint,
            "ray": {
                "used": bool(cfg.use_ray),
                "workers": cfg.workers,
                "address": cfg.address,
                "shards_per_node": dict(Counter(parts[p.name].get("node", "local") for p in plans)),
            },
        },
    )
    return report


def _progress(total: int, enabled: bool, name: str):
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=f"convert {name}", unit="sample", disable=not enabled, dynamic_ncols=True)
