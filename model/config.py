"""Typed training configuration: TOML presets + `section.key=value` overrides.

A config is one `Config` dataclass with a section per concern (run, data, model, stage1, stage2,
eval). Presets live in `model/presets/<name>.toml` and list only what differs from the defaults
below; `load_config(preset, overrides)` applies the preset, then each override in order, checks the
types, and returns the resolved config, which every run saves as `config.json` + `config.toml`.

Models (`model.name`) and what they mean:

| name          | head     | stage-1 prior                          |
|---------------|----------|----------------------------------------|
| covernet      | softmax  | none                                   |
| sngp          | sngp     | none (SNGP_U)                          |
| sngp-rules    | sngp     | rule prior (stage1.mode, unified)      |
| shift         | hetsngp  | rule prior (stage1.mode: unified/chained) |
| shift-norules | hetsngp  | none                                   |
"""

from __future__ import annotations

import hashlib
import json
import tomllib
import typing
from dataclasses import asdict, dataclass, field, fields
from importlib import resources
from pathlib import Path
from typing import Any

__all__ = [
    "MODELS",
    "Config",
    "ConfigError",
    "available_presets",
    "config_hash",
    "dump_toml",
    "load_config",
]


#: The largest seed (run.seed, --seed, --eval-seed, --seeds): numpy's seed range.
MAX_SEED = 2**32 - 1


class ConfigError(ValueError):
    """A preset, an override or a value is wrong; the message names it and the fix."""


@dataclass(frozen=True)
class ModelSpec:
    head: str
    uses_prior: bool
    label: str  # row label in the paper's tables


MODELS: dict[str, ModelSpec] = {
    "covernet": ModelSpec("softmax", False, "CoverNet"),
    "sngp": ModelSpec("sngp", False, "SNGP_U (without rules)"),
    "sngp-rules": ModelSpec("sngp", True, "SNGP (with rules)"),
    "shift": ModelSpec("hetsngp", True, "SHIFT"),
    "shift-norules": ModelSpec("hetsngp", False, "SHIFT (without traffic rules)"),
}


@dataclass
class RunConfig:
    seed: int = 0
    device: str = "auto"  # auto | cpu | cuda | cuda:N
    amp: bool = True  # autocast (bf16/fp16) on CUDA only; ignored on CPU
    deterministic: bool = True  # torch.use_deterministic_algorithms on CPU; cudnn.deterministic on GPU
    threads: int = 0  # torch intra-op threads; 0 = torch default
    progress: bool = True  # rich progress bars
    tensorboard: bool = False  # also write the training curves to <stage dir>/tensorboard (model.curves)


@dataclass
class DataConfig:
    artifacts: str = ""  # a `shift-label build` dataset dir (with manifest.json)
    train_city: str = ""  # "" = both cities; boston | singapore restricts train and val
    test_city: str = ""  # "" = both; restricts the test role (geo experiments)
    fraction: float = 1.0  # fraction of the training samples (seeded subset)
    batch_size: int = 16
    eval_batch_size: int = 64
    num_workers: int = 0
    raster_px: int = 0  # expected raster size; 0 = accept what the artifacts hold


@dataclass
class ModelConfig:
    name: str = "shift"  # see MODELS
    backbone: str = "resnet50"
    hidden_dim: int = 4096
    rff_dim: int = 1024  # random Fourier features D
    num_factors: int = 15  # rank R of the heteroscedastic factor covariance
    spec_norm_bound: float = 2.65
    train_mc_samples: int = 800
    test_mc_samples: int = 1000
    w_sngp: float = 0.1  # test-time weight of the GP variance in the logit noise
    w_het: float = 0.2  # test-time weight of the heteroscedastic variance
    gp_ridge: float = 1.0  # initial precision ridge·I of the uninformed GP prior
    gp_amplitude: float = 1.0  # GP output scale a: kernel a²·k (model.heads.gp; reference ≈ √(D/2))
    state_norm: bool = False  # standardise the agent state before the trunk's hidden layer

    @property
    def head(self) -> str:
        return MODELS[self.name].head

    @property
    def uses_prior(self) -> bool:
        return MODELS[self.name].uses_prior


@dataclass
class StageConfig:
    epochs: int = 10
    lr: float = 1e-3
    momentum: float = 0.9
    batch_size: int = 0  # 0 = data.batch_size
    patience: int = 15  # early stopping on the validation NLL (stage 1: rule BCE)
    temperature: float = 1.0  # softmax temperature τ of the (het)SNGP head


@dataclass
class Stage1Config(StageConfig):
    mode: str = "unified"  # unified: one task on the AND of all rule_sets; chained: one task each
    rule_sets: list[str] = field(default_factory=lambda: ["drivability", "stop"])
    lambda_gp: float = 35.0  # chained tasks: weight of the previous task's posterior
    lambda_nn: float = 2.8
    gamma_gp: float = 1.0  # decay of the previous precision, P_t = γ P_{t-1} + Σ φφᵀ


@dataclass
class Stage2Config(StageConfig):
    temperature: float = 1.25
    lr: float = 0.0  # 0 = pick from lr_by_fraction by data.fraction
    lr_by_fraction: dict[str, float] = field(
        default_factory=lambda: {"1.0": 0.02, "0.5": 0.0005, "0.1": 0.0001}
    )
    lambda_gp: float = 35.0  # λ_GP: temper of the GP prior (paper Eq. 3)
    lambda_nn: float = 2.8  # λ_NN: feature-extractor L2 to the prior weights (Eq. 5)
    gamma_gp: float = 1.0  # γ_GP: posterior precision starts at γ Σ̃⁻¹ (Eq. 4)
    init_from_prior: bool = True  # False = random init (the reference's behaviour; ablation)

    def resolved_lr(self, fraction: float) -> float:
        if self.lr > 0:
            return self.lr
        if not self.lr_by_fraction:
            raise ConfigError("stage2.lr is 0 and stage2.lr_by_fraction is empty; set stage2.lr")
        key = min(self.lr_by_fraction, key=lambda k: abs(float(k) - fraction))
        return float(self.lr_by_fraction[key])


@dataclass
class EvalConfig:
    role: str = "test"
    n_qualitative: int = 4  # BEV figures written per evaluation
    top_anchors: int = 5  # anchors drawn per model in the BEV figure
    # post-hoc calibration fitted on the validation role and applied to every model alike:
    # "none" | "temperature" (model.calibration; rankings unchanged, NLL/ECE recalibrated)
    calibrate: str = "none"


@dataclass
class Config:
    run: RunConfig = field(default_factory=RunConfig)
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    stage1: Stage1Config = field(default_factory=Stage1Config)
    stage2: Stage2Config = field(default_factory=Stage2Config)
    eval: EvalConfig = field(default_factory=EvalConfig)
    preset: str = "cpu-small"

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def validate(self) -> Config:
        if self.model.name not in MODELS:
            raise ConfigError(
                f"unknown model {self.model.name!r}; choose one of {', '.join(MODELS)}"
            )
        if self.stage1.mode not in ("unified", "chained"):
            raise ConfigError(f"stage1.mode must be 'unified' or 'chained', got {self.stage1.mode!r}")
        if self.eval.calibrate not in ("none", "temperature"):
            raise ConfigError(f"eval.calibrate must be 'none' or 'temperature', got {self.eval.calibrate!r}")
        if not self.stage1.rule_sets and self.model.uses_prior:
            raise ConfigError(f"model {self.model.name} needs a rule prior but stage1.rule_sets is empty")
        for key in ("train_city", "test_city"):
            v = getattr(self.data, key)
            if v not in ("", "boston", "singapore"):
                raise ConfigError(f"data.{key} must be '', 'boston' or 'singapore', got {v!r}")
        if not 0.0 < self.data.fraction <= 1.0:
            raise ConfigError(f"data.fraction must be in (0, 1], got {self.data.fraction}")
        for name in ("stage1", "stage2"):
            st: StageConfig = getattr(self, name)
            if st.epochs < 1:
                raise ConfigError(f"{name}.epochs must be >= 1, got {st.epochs}")
        return self

    def batch_size(self, stage: str) -> int:
        bs = getattr(self, stage).batch_size
        return bs if bs > 0 else self.data.batch_size


# --------------------------------------------------------------------------- presets, overrides

_SECTIONS = ("run", "data", "model", "stage1", "stage2", "eval")

def available_presets() -> list[str]:
    root = resources.files("model") / "presets"
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml"))


def _read_preset(preset: str) -> dict[str, Any]:
    path = Path(preset)
    if path.suffix == ".toml" and path.exists():
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError as e:
            raise ConfigError(f"preset {preset!r} is not UTF-8 text (byte {e.start}: {e.reason}): "
                              "save it as UTF-8 TOML, or pass a preset name") from None
        except OSError as e:
            raise ConfigError(f"preset {preset!r} cannot be read ({e.strerror or e}): check the path "
                              "and its permissions") from None
    else:
        res = resources.files("model") / "presets" / f"{preset}.toml"
        if not res.is_file():
            raise ConfigError(
                f"unknown preset {preset!r}; choose one of {', '.join(available_presets())} "
                "or pass a path to a .toml file"
            )
        text = res.read_text()
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"preset {preset!r} is not valid TOML: {e}") from e


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """Check/convert a TOML or CLI value to the annotated field type."""
    origin = typing.get_origin(tp)
    if tp is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no"):
            return value.lower() in ("true", "1", "yes")
    elif tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif tp is float:
        if isinstance(value, int | float) and not isinstance(value, bool):
            return float(value)
    elif tp is str:
        if isinstance(value, str):
            return value
        if isinstance(value, int | float) and not isinstance(value, bool):
            return str(value)
    elif origin is list:
        (item,) = typing.get_args(tp)
        if isinstance(value, str):  # CLI: comma-separated
            value = [v.strip() for v in value.split(",") if v.strip()]
        if isinstance(value, list):
            return [_coerce(v, item, where) for v in value]
    elif origin is dict:
        _, vt = typing.get_args(tp)
        if isinstance(value, dict):
            return {str(k): _coerce(v, vt, f"{where}.{k}") for k, v in value.items()}
    raise ConfigError(f"{where}: expected {getattr(tp, '__name__', tp)}, got {value!r}")


def _field_types(cls: type) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in fields(cls)}


def _apply(cfg: Config, section: str, key: str, value: Any) -> None:
    sections = _SECTIONS
    if section not in sections:
        raise ConfigError(f"unknown config section {section!r}; sections: {', '.join(sorted(sections))}")
    obj = getattr(cfg, section)
    types_ = _field_types(type(obj))
    if key not in types_:
        raise ConfigError(
            f"unknown config key {section}.{key}; keys of [{section}]: {', '.join(types_)}"
        )
    setattr(obj, key, _coerce(value, types_[key], f"{section}.{key}"))


def parse_override(text: str) -> tuple[str, str, Any]:
    """'stage2.lr=0.01' -> ('stage2', 'lr', 0.01). Values are parsed as TOML, else kept as strings."""
    if "=" not in text or "." not in text.split("=", 1)[0]:
        raise ConfigError(f"override {text!r} must look like section.key=value (e.g. stage2.lr=0.01)")
    lhs, raw = text.split("=", 1)
    section, key = lhs.strip().split(".", 1)
    raw = raw.strip()
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return section, key, value


def load_config(preset: str = "cpu-small", overrides: typing.Iterable[str] = (),
                values: dict[str, Any] | None = None) -> Config:
    """Defaults <- preset <- `values` ({'section.key': value}) <- `overrides` ('section.key=value')."""
    cfg = Config(preset=preset)
    for section, table in _read_preset(preset).items():
        if not isinstance(table, dict):
            raise ConfigError(f"preset {preset!r}: top-level key {section!r} must be a [section]")
        for key, value in table.items():
            _apply(cfg, section, key, value)
    for dotted, value in (values or {}).items():
        section, key = dotted.split(".", 1)
        _apply(cfg, section, key, value)
    for text in overrides:
        _apply(cfg, *parse_override(text))
    return cfg.validate()


def config_from_dict(d: dict[str, Any]) -> Config:
    cfg = Config(preset=d.get("preset", "custom"))
    for section, table in d.items():
        if isinstance(table, dict):
            for key, value in table.items():
                _apply(cfg, section, key, value)
    return cfg.validate()


def config_hash(d: dict[str, Any]) -> str:
    """First 12 hex of sha256 over canonical JSON (cache keys)."""
    blob = json.dumps(d, sort_keys=True, separators=(",", ":"), default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:12]


def dump_toml(cfg: Config) -> str:
    """The resolved config as TOML (loadable again as a preset)."""

    def fmt(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list):
            return "[" + ", ".join(fmt(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{ " + ", ".join(f"{json.dumps(k)} = {fmt(x)}" for k, x in v.items()) + " }"
        return repr(v)

    lines: list[str] = []
    for section, table in cfg.to_dict().items():
        if not isinstance(table, dict):
            continue
        lines.append(f"[{section}]")
        lines += [f"{k} = {fmt(v)}" for k, v in table.items()]
        lines.append("")
    return "\n".join(lines)

