"""Typed training configuration: TOML presets + `section.key=value` overrides.

A config is one `Config` dataclass with a section per concern (run, data, model, stage1, stage2,
eval). Presets live in `model/presets/<name>.toml` and list only what differs from the defaults
below; `load_config(preset, overrides)` applies the preset, then each override in order, checks the
types, and returns the resolved config, which every run saves as `config.json` + `config.toml`.

The [model] section is one flat table (as on disk): the trunk's keys (:data:`TRUNK_KEYS`: name,
backbone, hidden width, spectral bound, state normalisation) and the keys each registered head
declares (``config_keys`` of a class registered with ``model.heads.register_head``: a
:class:`ConfigKey` each, with its default, its valid range, the constructor argument it feeds and
whether a prior must match it), e.g. ``model.rff_dim`` of the two GP heads. :class:`ModelConfig`
holds every registered head's keys whichever head the model uses, so a run's config.json has the
same keys whatever its model. Importing this module does not import torch: the heads (and so
their keys and models) are imported on the first :func:`model_keys` / :data:`MODELS` lookup,
e.g. when the first config is made.

Models (`model.name`) are registered with their head (``register_head(name, models=...)``): a
model is a head plus whether stage 1 trains a rule prior for it. The built-in ones:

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
from collections.abc import Callable, Iterator, Mapping
from dataclasses import asdict, dataclass, field, fields
from importlib import resources
from pathlib import Path
from typing import Any

__all__ = [
    "MAX_SEED",
    "MODELS",
    "TRUNK_KEYS",
    "Config",
    "ConfigError",
    "ConfigKey",
    "ModelConfig",
    "ModelSpec",
    "Stage1Config",
    "StageConfig",
    "available_presets",
    "config_from_dict",
    "config_hash",
    "dump_toml",
    "load_config",
    "model_keys",
    "parse_override",
    "register_model",
    "unregister_model",
]


#: The largest seed (run.seed, --seed, --eval-seed, --seeds): numpy's seed range.
MAX_SEED = 2**32 - 1


class ConfigError(ValueError):
    """A preset, an override or a value is wrong; the message names it and the fix."""


# --------------------------------------------------------------------------- models, [model] keys

@dataclass(frozen=True)
class ModelSpec:
    head: str  # a registered head (model.heads.HEADS)
    uses_prior: bool  # stage 1 trains a rule prior for it
    label: str  # row label in the paper's tables


_MODELS: dict[str, ModelSpec] = {}


def _load_heads() -> None:
    import model.heads  # noqa: F401 - registers the built-in heads, their keys and their models


class _Models(Mapping[str, ModelSpec]):
    """:data:`MODELS`: a read-only view of the registered models, in registration order; the
    first lookup imports ``model.heads`` (the built-in heads register their models)."""

    def _all(self) -> dict[str, ModelSpec]:
        _load_heads()
        return _MODELS

    def __getitem__(self, name: str) -> ModelSpec:
        return self._all()[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._all())

    def __len__(self) -> int:
        return len(self._all())

    def __repr__(self) -> str:
        return f"MODELS({self._all()!r})"


#: ``model.name`` -> :class:`ModelSpec`, as the heads registered them (see the module docstring).
MODELS: Mapping[str, ModelSpec] = _Models()


def register_model(name: str, *, head: str, uses_prior: bool, label: str) -> ModelSpec:
    """Add the model ``name`` to :data:`MODELS` (``register_head(..., models=...)`` calls this for
    the models of a head)."""
    if name in _MODELS:
        raise ValueError(f"model {name!r} is already registered (head {_MODELS[name].head!r})")
    _MODELS[name] = spec = ModelSpec(head, bool(uses_prior), label)
    return spec


def unregister_model(name: str | None = None, *, head: str | None = None) -> None:
    """Remove the model ``name``, or every model of ``head`` (``model.heads.unregister_head``)."""
    for key in [k for k, v in _MODELS.items() if k == name or (head is not None and v.head == head)]:
        del _MODELS[key]


@dataclass(frozen=True)
class ConfigKey:
    """One flat ``model.*`` key: its ``default`` (whose type is the key's type), the constructor
    argument it feeds (``arg``; heads only, '' = the key's own name), its valid range (``check``,
    with ``want`` saying what it must be; ``model.training.checks.check_ranges``) and whether a
    stage-1 prior made with another value does not fit the model (``binds_prior``: stage 2 refuses
    such a prior, ``model.builders.prior_mismatch``)."""

    default: Any
    arg: str = ""
    check: Callable[[Any], bool] | None = None
    want: str = ""
    binds_prior: bool = False

    @property
    def type(self) -> type:
        return type(self.default)


#: The trunk's keys (``model.network.AnchorClassifier`` around the head).
TRUNK_KEYS: dict[str, ConfigKey] = {
    "name": ConfigKey("shift"),  # see MODELS
    "backbone": ConfigKey("resnet50", binds_prior=True),  # model.backbones.list_backbones()
    "hidden_dim": ConfigKey(4096, check=lambda v: v >= 1, want=">= 1", binds_prior=True),
    "spec_norm_bound": ConfigKey(2.65, check=lambda v: v > 0, want="> 0"),
    # standardise the agent state before the trunk's hidden layer
    "state_norm": ConfigKey(False, binds_prior=True),
}

#: The order of the [model] keys in config.json / config.toml (and of the range checks) as written
#: before the heads declared their keys, kept so that those files read as before; keys of heads
#: registered since follow, in registration order.
_KEY_ORDER = ("name", "backbone", "hidden_dim", "rff_dim", "num_factors", "spec_norm_bound", "train_mc_samples",
              "test_mc_samples", "w_sngp", "w_het", "gp_ridge", "gp_amplitude", "state_norm")


def model_keys() -> dict[str, ConfigKey]:
    """Every ``model.*`` key: :data:`TRUNK_KEYS` and the registered heads' ``config_keys``."""
    from model.heads.base import declared_keys  # imports model.heads: the built-in heads register

    keys = {**TRUNK_KEYS, **declared_keys()}
    pos = {k: i for i, k in enumerate(_KEY_ORDER)}
    return dict(sorted(keys.items(), key=lambda kv: pos.get(kv[0], len(pos))))


@dataclass
class RunConfig:
    seed: int = 0
    device: str = "auto"  # auto | cpu | cuda | cuda:N
    amp: bool = True  # autocast (bf16/fp16) on CUDA only; ignored on CPU
    deterministic: bool = True  # use_deterministic_algorithms(warn_only=True) on every device + cudnn flags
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


class ModelConfig:
    """The [model] section: one attribute per key of :func:`model_keys` (the trunk's and every
    registered head's), its default unless given. Not a dataclass: the heads declare its keys."""

    def __init__(self, **values: Any):
        keys = model_keys()
        unknown = [k for k in values if k not in keys]
        if unknown:
            raise TypeError(f"unknown [model] keys {unknown}; keys: {', '.join(keys)}")
        for key, spec in keys.items():
            setattr(self, key, values.get(key, spec.default))

    def to_dict(self) -> dict[str, Any]:
        return dict(vars(self))

    def __eq__(self, other: object) -> bool:
        return isinstance(other, ModelConfig) and vars(self) == vars(other)

    __hash__ = None  # mutable, like the other sections

    def __repr__(self) -> str:
        return f"ModelConfig({', '.join(f'{k}={v!r}' for k, v in vars(self).items())})"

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
    # unified: one task on the AND of the named sets' rules; naming both paper sets (the default) is the
    # paper's unified prior, the AND of every rule of the build (model.rule_sets); chained: one task per set
    mode: str = "unified"
    # the sets of the build's manifest.json; the default = model.data.schema.PAPER_RULE_SETS (tested)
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
    lambda_gp: float = 35.0  # λ_GP: temper of the GP prior (paper Eq. 2)
    lambda_nn: float = 2.8  # λ_NN: feature-extractor L2 to the prior weights (Eq. 4)
    gamma_gp: float = 1.0  # γ_GP: posterior precision starts at γ Σ̃⁻¹ (Eq. 3)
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
        d = asdict(self)
        d["model"] = self.model.to_dict()
        return d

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


def _key_types(obj: Any) -> dict[str, Any]:
    if isinstance(obj, ModelConfig):
        return {key: spec.type for key, spec in model_keys().items()}
    return _field_types(type(obj))


def _apply(cfg: Config, section: str, key: str, value: Any) -> None:
    sections = _SECTIONS
    if section not in sections:
        raise ConfigError(f"unknown config section {section!r}; sections: {', '.join(sorted(sections))}")
    obj = getattr(cfg, section)
    types_ = _key_types(obj)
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
