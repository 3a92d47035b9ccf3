"""The trainer's configuration: one dataclass tree, loaded from YAML with ``section.field=value`` overrides.

Every knob is a plain field (nanoGPT style). The learning rate is derived, never typed in: lr = blr x global
batch / 256 (JiT / the paper's appendix A.3), with a per-iteration linear warm-up over ``warmup_epochs``.
One epoch is ``data.epoch_size`` samples when set, else the number of samples in the training source; in
steps it is the stream's ``PointMapStream.steps_per_epoch`` (epoch size // global batch), the one definition.

Every field states its type and allowed values once (``datakit.fields``, the one field coercer); ``load_config`` and
``TrainConfig.validate`` check the whole tree, and the model it describes, before any work starts, so a bad
value is one line naming the field, the value and what is allowed, never a traceback after the first step.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from datakit import (
    DEFAULT_TRAIN_PRESET,
    PRESETS,
    Rule,
    build_dataclass,
    check_dataclass,
    checked,
    parse_byte_size,
)
from pointdit.model.flow import FlowConfig

# FlowConfig lives with the flow; its allowed values are stated here, where configs are read.
FLOW_RULES: dict[type, dict[str, Rule]] = {
    FlowConfig: {
        "p_std": Rule(gt=0),
        "p_zero": Rule(ge=0, le=1),
        "t_eps": Rule(gt=0, lt=1),
        "rel_weight": Rule(ge=0),
        "rel_xi": Rule(gt=0),
        "prediction": Rule(choices=("x", "v")),
        "loss_space": Rule(choices=("x", "v")),
        "noise_scale": Rule(gt=0),
    }
}
AUGMENT_PRESETS = PRESETS  # the names are defined once, beside the presets (datakit.load.augment)

# The fields a resumed run may change (``pointdit train --resume``): they bound, place or report the run and
# never change what a step computes (the stream's batches do not depend on the loader's worker count; DDP and
# FSDP compute the same step and read each other's checkpoints). Any other difference between
# ``RUN/config.yaml`` and the resuming command is refused (``resume_changes``).
RESUME_SAFE: frozenset[str] = frozenset(
    {
        "run.max_steps",
        "run.checkpoint_every",
        "run.keep_checkpoints",
        "run.out",
        "run.parallel",
        "run.checkpoint_format",  # a resume reads either format (pointdit.train.saving)
        "run.async_checkpoint",
        "log.every",
        "log.image_every",
        "log.tensorboard",
        "log.progress",
        "data.num_workers",
        "data.cache_dir",  # node-local: another node of a resumed job has its own disk
        "data.cache_limit",
    }
)


@dataclass
class ModelSection:
    name: str = "tiny"  # B | L | H | tiny (pointdit.model.configs; checked in TrainConfig.validate)
    resolution: int = checked(64, ge=1)
    encoder_weights: str | None = None  # local DINOv3 directory (save_pretrained layout); never downloaded
    overrides: dict[str, Any] = field(default_factory=dict)  # any ModelConfig field


@dataclass
class DataSection:
    source: str = ""  # mixture parquet (datakit mix) or one dataset's manifest.parquet / output dir
    global_batch: int = checked(16, ge=1)  # summed over ranks; per-rank batch = global_batch / world_size
    num_workers: int = checked(0, ge=0)
    augment: str = checked(DEFAULT_TRAIN_PRESET, choices=AUGMENT_PRESETS)
    epoch_size: int | None = checked(None, ge=1)  # samples per epoch; None = samples in the source
    cache_dir: str | None = None  # node-local cache of shards read from an object store (datakit.store.cache)
    cache_limit: str | None = None  # its size: bytes or "50GB" / "512MiB" (None: unbounded); rule in validate
    photometric_on_device: bool = False  # colour jitter etc. after to_device (pointdit.train.device_augment)


@dataclass
class OptimSection:
    blr: float = checked(5e-5, gt=0)  # base lr per 256 samples
    warmup_epochs: float = checked(5.0, ge=0)
    epochs: float = checked(30.0, gt=0)
    betas: tuple[float, float] = checked((0.9, 0.95), ge=0, lt=1)
    weight_decay: float = checked(0.0, ge=0)
    grad_clip: float | None = checked(None, gt=0)  # JiT uses none
    ema_decays: tuple[float, float] = checked((0.9999, 0.9996), ge=0, lt=1)


@dataclass
class LogSection:
    every: int = checked(10, ge=1)  # steps between JSONL / TensorBoard scalars
    image_every: int = checked(200, ge=0)  # steps between prediction pictures (0 = never)
    tensorboard: bool = True
    progress: bool = True


@dataclass
class RunSection:
    out: str = "runs/tiny"
    seed: int = checked(0, ge=0)
    max_steps: int | None = checked(None, ge=1)  # bound the run (default: epochs x steps per epoch)
    checkpoint_every: int = checked(500, ge=1)
    keep_checkpoints: int = checked(3, ge=0)  # step_*.pt files kept besides last.pt (0 = keep all)
    init_from: str | None = None  # stage-1 checkpoint to start stage 2 from (weights only, pos-embed adapted)
    device: str = checked("auto", choices=("auto", "cpu", "cuda"))
    precision: str = checked("bf16", choices=("bf16", "fp32"))  # bf16 autocast on CUDA; CPU always fp32
    compile: bool = False
    parallel: str = checked("ddp", choices=("ddp", "fsdp"))  # pointdit.train.distributed: when FSDP is needed
    # file: one gathered .pt per step; dcp: sharded step directories (pointdit.train.dcp). None: dcp under FSDP
    # or with a checkpoint_dir, else file
    checkpoint_format: str | None = checked(None, choices=("file", "dcp"))
    async_checkpoint: bool = False  # dcp only: write in a background thread while training goes on
    checkpoint_dir: str | None = None  # dcp only: local or s3:// (None: RUN/checkpoints)

    def resolved_checkpoint_format(self) -> str:
        """The format this run writes (``pointdit.train.saving``); a combination that cannot work is refused."""
        fmt = self.checkpoint_format or ("dcp" if self.parallel == "fsdp" or self.checkpoint_dir else "file")
        if fmt == "file" and (self.checkpoint_dir or self.async_checkpoint):
            field = "checkpoint_dir" if self.checkpoint_dir else "async_checkpoint"
            value = self.checkpoint_dir or True
            raise ValueError(f"run.{field}={value!r}: expected only with run.checkpoint_format=dcp")
        return fmt


@dataclass
class TrainConfig:
    model: ModelSection = field(default_factory=ModelSection)
    data: DataSection = field(default_factory=DataSection)
    optim: OptimSection = field(default_factory=OptimSection)
    flow: FlowConfig = field(default_factory=FlowConfig)
    log: LogSection = field(default_factory=LogSection)
    run: RunSection = field(default_factory=RunSection)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        cfg = build_dataclass(cls, d, "", FLOW_RULES)
        cfg.validate()
        return cfg

    def validate(self) -> TrainConfig:
        """Every field against its type and rule, then the model the config describes (a preset name, the
        overrides, a resolution its patch size divides): all before anything is built or written."""
        check_dataclass(self, "", FLOW_RULES)
        parse_byte_size(self.data.cache_limit, "data.cache_limit")  # a byte count or a size with a unit
        if self.data.cache_limit is not None and self.data.cache_dir is None:
            raise ValueError(
                f"data.cache_limit={self.data.cache_limit!r}: expected null unless data.cache_dir is set"
            )
        self.model_config()
        self.run.resolved_checkpoint_format()
        return self

    def model_config(self):
        """The ModelConfig this config trains (``allow_random_encoder`` is the trainer's, not the model's)."""
        from pointdit.model.configs import config_names, get_config

        m = self.model
        if m.name not in config_names():
            raise ValueError(f"model.name={m.name!r}: expected one of {', '.join(map(repr, config_names()))}")
        overrides = {k: v for k, v in m.overrides.items() if k != "allow_random_encoder"}
        try:
            return get_config(m.name, resolution=m.resolution, **overrides)
        except (TypeError, ValueError, KeyError) as exc:
            raise ValueError(
                f"model (name={m.name!r}, resolution={m.resolution}, overrides={overrides}): {exc}"
            ) from None

    def save(self, path: str | Path) -> None:
        Path(path).write_text(yaml.safe_dump(_plain(self.to_dict()), sort_keys=False))


@dataclass(frozen=True)
class FieldChange:
    name: str  # dotted: section.field (model.overrides.key for an override)
    saved: Any  # the run's value (RUN/config.yaml); MISSING_FIELD where it had none
    now: Any  # the resuming command's value

    def __str__(self) -> str:
        return f"{self.name}: run {_shown(self.saved)}, now {_shown(self.now)}"


MISSING_FIELD = "<unset>"


def _shown(v: Any) -> str:
    return v if v is MISSING_FIELD else repr(_plain(v))


def _flat(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):  # an empty mapping (no overrides) adds no field
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = _plain(v)
    return out


def resume_changes(saved: TrainConfig, now: TrainConfig) -> tuple[list[FieldChange], list[FieldChange]]:
    """The fields in which ``now`` (a resuming command's config) differs from ``saved`` (the run's): those
    ``RESUME_SAFE`` allows, then those it does not, each in field order."""
    a, b = _flat(saved.to_dict()), _flat(now.to_dict())
    changes = [
        FieldChange(k, a.get(k, MISSING_FIELD), b.get(k, MISSING_FIELD))
        for k in dict.fromkeys([*a, *b])
        if a.get(k, MISSING_FIELD) != b.get(k, MISSING_FIELD)
    ]
    safe = [c for c in changes if c.name in RESUME_SAFE]
    return safe, [c for c in changes if c.name not in RESUME_SAFE]


def check_resume(saved: TrainConfig, now: TrainConfig, where: str | Path) -> list[FieldChange]:
    """Refuse (one line) a resume whose config differs from the run's in a field outside ``RESUME_SAFE``;
    return the safe changes, which the resumed run applies."""
    safe, refused = resume_changes(saved, now)
    if refused:
        raise ValueError(
            f"--resume: this command's config differs from the run's ({where}) in "
            + "; ".join(map(str, refused))
            + ": a resumed run keeps its config (only "
            + ", ".join(sorted(RESUME_SAFE))
            + " may change); drop the differing --config/--set values, or train into a new --out"
        )
    return safe


def _plain(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    return obj


def _read_yaml(p: Path) -> dict[str, Any]:
    """A config file as a mapping; one-line errors for a missing, unreadable, malformed or non-mapping file."""
    if not p.is_file():
        raise FileNotFoundError(f"no config file {p}" + (" (it is a directory)" if p.is_dir() else ""))
    try:
        data = yaml.safe_load(p.read_text())
    except UnicodeDecodeError:
        raise ValueError(f"config {p}: not a text file (expected a YAML mapping of sections)") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ValueError(f"config {p}: not valid YAML: {problem}{where}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ValueError(
            f"config {p}: expected a mapping of sections ({', '.join(_sections())}), got a {type(data).__name__}"
        )
    return data


def _sections() -> list[str]:
    return [f.name for f in dataclasses.fields(TrainConfig)]


def _load_tree(p: Path, seen: tuple[Path, ...] = ()) -> dict[str, Any]:
    data = _read_yaml(p)
    if "base" in data:  # recipes may inherit from another file in the same folder
        base = data.pop("base")
        if not isinstance(base, str) or not base:
            raise ValueError(f"config {p}: base={base!r}: expected the file name of another recipe")
        bp = (p.parent / base).resolve()
        if bp in seen or bp == p.resolve():
            raise ValueError(
                f"config {p}: base={base!r} makes a cycle ({' -> '.join(map(str, (*seen, bp)))})"
            )
        data = _merge(_load_tree(bp, (*seen, p.resolve())), data)
    return data


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> TrainConfig:
    """YAML file (optional) then ``section.field=value`` overrides (values parsed as YAML scalars); the
    result is checked as a whole (``TrainConfig.validate``)."""
    data: dict[str, Any] = _load_tree(Path(path)) if path else {}
    for item in overrides or []:
        if "=" not in item:
            raise ValueError(f"override {item!r} is not section.field=value")
        dotted, raw = item.split("=", 1)
        keys = dotted.strip().split(".")
        if not all(keys):
            raise ValueError(f"override {item!r}: {dotted.strip()!r} is not a section.field name")
        try:
            value = yaml.safe_load(raw)
        except yaml.YAMLError as exc:
            problem = getattr(exc, "problem", None) or "malformed"
            raise ValueError(f"override {item!r}: the value is not valid YAML ({problem})") from None
        node = data
        for i, k in enumerate(keys[:-1]):
            node = node.setdefault(k, {})
            if node is None:
                node = data[k] = {}
            if not isinstance(node, dict):
                name = ".".join(keys[: i + 1])
                raise ValueError(f"override {item!r}: {name} is a value ({node!r}), not a section")
        node[keys[-1]] = value
    return TrainConfig.from_dict(data)


def _merge(base: dict, top: dict) -> dict:
    out = dict(base)
    for k, v in top.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out
