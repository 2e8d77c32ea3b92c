"""The raster configuration both renderers read: :class:`RasterConfig`, presets, renderer names.

Its own module so that neither renderer (:mod:`pipeline.labelling.raster`, the devkit's classes
and the factory :func:`~pipeline.labelling.raster.make_rasterizer`; :mod:`pipeline.labelling.fast_raster`,
our re-implementation) imports the other for its configuration. The geometry the fields describe
is explained in :mod:`pipeline.labelling.raster`'s docstring.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace


@dataclass(frozen=True)
class RasterConfig:
    preset: str
    size_px: int
    resolution_m: float
    meters_ahead: float = 39.0
    meters_behind: float = 9.0
    meters_left: float = 24.0
    meters_right: float = 24.0
    history_s: float = 1.0
    renderer: str = "fast"

    def as_dict(self) -> dict:
        return asdict(self)

    @property
    def shape(self) -> tuple[int, int, int]:
        h = int((self.meters_ahead + self.meters_behind) / self.resolution_m)
        w = int((self.meters_left + self.meters_right) / self.resolution_m)
        return (h, w, 3)


#: The paper's 480 px at 0.1 m/px; a CPU preset of the same area at 0.5 m/px; a tiny test preset.
RASTER_PRESETS: dict[str, RasterConfig] = {
    "paper": RasterConfig("paper", 480, 0.1),
    "cpu": RasterConfig("cpu", 96, 0.5),
    "test": RasterConfig("test", 32, 1.5),
}


#: Who draws the raster: our fast re-implementation or the devkit's own classes (same picture).
RENDERERS: tuple[str, ...] = ("fast", "devkit")


def get_preset(name: str, renderer: str = "fast") -> RasterConfig:
    try:
        cfg = RASTER_PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown raster preset {name!r}; choose one of {sorted(RASTER_PRESETS)}") from None
    if renderer not in RENDERERS:
        raise ValueError(f"unknown raster renderer {renderer!r}; choose one of {list(RENDERERS)}")
    assert cfg.shape[:2] == (cfg.size_px, cfg.size_px), cfg
    return replace(cfg, renderer=renderer)
