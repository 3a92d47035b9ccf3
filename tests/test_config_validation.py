"""The training config is checked as a whole before any work: each bad value is one line naming the field, the
value and what is allowed; malformed or non-mapping YAML is named too."""

from __future__ import annotations

from pathlib import Path

import pytest

from pointdit.train.config import TrainConfig, load_config

TINY = Path(__file__).resolve().parent.parent / "configs" / "tiny.yaml"

# (override, text the one-line error must contain: the field and what is allowed)
BAD_OVERRIDES = [
    ("run.checkpoint_every=0", "run.checkpoint_every=0: expected an integer >= 1"),
    ("run.checkpoint_every=-5", "run.checkpoint_every=-5: expected an integer >= 1"),
    ("run.checkpoint_every=1.5", "run.checkpoint_every=1.5: expected an integer"),
    ("run.checkpoint_every=true", "run.checkpoint_every=True: expected an integer"),
    ("run.checkpoint_every=", "run.checkpoint_every=None: expected an integer"),
    ("log.every=0", "log.every=0: expected an integer >= 1"),
    ("log.image_every=-1", "log.image_every=-1: expected an integer >= 0"),
    ("log.tensorboard=maybe", "log.tensorboard='maybe': expected true or false"),
    ("optim.blr=[1,2]", "optim.blr=[1, 2]: expected a number > 0"),
    ("optim.blr=-1e-4", "optim.blr='-1e-4': expected a number > 0"),
    ("optim.blr=.nan", "optim.blr=nan: expected a number > 0"),
    ("optim.blr=abc", "optim.blr='abc': expected a number > 0"),
    ("optim.betas=foo", "optim.betas='foo': expected a list of 2 numbers, each >= 0 and < 1"),
    ("optim.betas=[0.9]", "optim.betas=[0.9]: expected a list of 2 numbers"),
    ("optim.betas=[0.9,1.5]", "optim.betas=[0.9, 1.5]: expected a list of 2 numbers, each >= 0 and < 1"),
    ("optim.ema_decays=[2,0.5]", "optim.ema_decays=[2, 0.5]: expected a list of 2 numbers"),
    ("optim.epochs=0", "optim.epochs=0: expected a number > 0"),
    ("optim.grad_clip=0", "optim.grad_clip=0: expected a number > 0 or null"),
    ("data.global_batch=0", "data.global_batch=0: expected an integer >= 1"),
    ("data.num_workers=-1", "data.num_workers=-1: expected an integer >= 0"),
    ("data.augment=stage3", "data.augment='stage3': expected one of 'stage1', 'stage2', 'none'"),
    ("data.epoch_size=0", "data.epoch_size=0: expected an integer >= 1 or null"),
    ("run.max_steps=0", "run.max_steps=0: expected an integer >= 1 or null"),  # 0 used to mean "all epochs"
    ("run.keep_checkpoints=-1", "run.keep_checkpoints=-1: expected an integer >= 0"),
    ("run.seed=abc", "run.seed='abc': expected an integer >= 0"),
    ("run.device=gpu", "run.device='gpu': expected one of 'auto', 'cpu', 'cuda'"),
    ("run.precision=fp8", "run.precision='fp8': expected one of 'bf16', 'fp32'"),
    ("run.parallel=zero", "run.parallel='zero': expected one of 'ddp', 'fsdp'"),
    ("flow.p_std=0", "flow.p_std=0: expected a number > 0"),
    ("flow.t_eps=1", "flow.t_eps=1: expected a number > 0 and < 1"),
    ("flow.prediction=y", "flow.prediction='y': expected one of 'x', 'v'"),
    ("model.resolution=0", "model.resolution=0: expected an integer >= 1"),
    ("model.name=XL", "model.name='XL': expected one of"),
    ("model.resolution=30", "resolution 30 is not a multiple of patch"),
    ("model.overrides.nosuch=1", "unexpected keyword argument 'nosuch'"),
    ("model.overrides=3", "model.overrides=3: expected a mapping"),
    ("run.foo=1", "unknown config field 'run.foo'"),
    ("run.chekpoint_every=3", "did you mean 'checkpoint_every'?"),
    ("foo.bar=1", "unknown config field 'foo'"),
    ("run=5", "run: expected a mapping of fields, got 5"),
    ("optim.blr=[1", "override 'optim.blr=[1': the value is not valid YAML"),
    ("run.seed", "is not section.field=value"),
    ("run..seed=1", "is not a section.field name"),
]


@pytest.mark.parametrize("override, expected", BAD_OVERRIDES, ids=[o for o, _ in BAD_OVERRIDES])
def test_bad_value_is_one_line_naming_field_value_and_allowed(override: str, expected: str) -> None:
    with pytest.raises(ValueError) as info:
        load_config(TINY, [override])
    msg = str(info.value)
    assert expected in msg
    assert "\n" not in msg


def test_override_into_a_value_is_an_error() -> None:
    with pytest.raises(ValueError, match=r"run\.seed is a value \(3\), not a section"):
        load_config(TINY, ["run.seed=3", "run.seed.x=1"])


def test_good_values_are_coerced_to_their_types() -> None:
    cfg = load_config(
        TINY, ["optim.blr=1e-4", "run.checkpoint_every='7'", "optim.betas=[0, 0.5]", "run.out=2024"]
    )
    assert cfg.optim.blr == 1e-4 and isinstance(cfg.optim.blr, float)  # YAML reads 1e-4 as a string
    assert cfg.run.checkpoint_every == 7
    assert cfg.optim.betas == (0.0, 0.5)
    assert cfg.run.out == "2024"
    assert load_config(TINY, ["run.max_steps=null"]).run.max_steps is None


def test_programmatic_config_is_validated_too() -> None:
    cfg = TrainConfig()
    cfg.log.every = 0
    with pytest.raises(ValueError, match=r"log\.every=0"):
        cfg.validate()


def test_every_shipped_recipe_is_valid() -> None:
    for path in sorted(TINY.parent.glob("*.yaml")):
        load_config(path)


@pytest.mark.parametrize(
    "text, expected",
    [
        ("model: {name: tiny\n", "not valid YAML"),
        ("model:\n  name: tiny\n bad indent: 1\n", "not valid YAML"),
        (
            "- model\n- run\n",
            "expected a mapping of sections (model, data, optim, flow, log, run), got a list",
        ),
        ("just a string\n", "expected a mapping of sections"),
        ("run: 5\n", "run: expected a mapping of fields, got 5"),
        ("base: [1]\n", "base=[1]: expected the file name of another recipe"),
        ("base: cfg.yaml\n", "makes a cycle"),
    ],
)
def test_bad_config_file_is_named(tmp_path: Path, text: str, expected: str) -> None:
    path = tmp_path / "cfg.yaml"
    path.write_text(text)
    with pytest.raises(ValueError) as info:
        load_config(path)
    msg = str(info.value)
    assert expected in msg and "\n" not in msg
    if "YAML" in expected or "sections" in expected or "base" in expected:
        assert str(path) in msg


def test_binary_or_missing_config_file(tmp_path: Path) -> None:
    (tmp_path / "bin.yaml").write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ValueError, match="not a text file"):
        load_config(tmp_path / "bin.yaml")
    with pytest.raises(FileNotFoundError, match="no config file"):
        load_config(tmp_path / "missing.yaml")
    with pytest.raises(FileNotFoundError, match="is a directory"):
        load_config(tmp_path)


def test_rule_mechanism_directly() -> None:
    from datakit import Rule, coerce_value

    rule = Rule(gt=0, le=1)
    assert coerce_value("0.5", float, rule, "x") == 0.5
    for bad in (0, 1.5, float("inf"), True, "a", [0.5]):
        with pytest.raises(ValueError, match=r"^x=.*: expected a number > 0 and <= 1$"):
            coerce_value(bad, float, rule, "x")
    assert coerce_value(None, int | None, Rule(ge=1), "y") is None
    assert coerce_value([1, "2"], tuple[int, ...], Rule(ge=1), "z") == (1, 2)
