"""The embedded synthetic world: a nuScenes-format dataset read by the real nuscenes-devkit.

``shift-label world --preset mini|small|full --out DIR [--seed N] [--force]`` (or
``python -m pipeline.world ...``, or :func:`generate_world`) writes::

    DIR/v1.0-mini/ or DIR/v1.0-trainval/   the 13 mandatory tables (JSON lists of records)
    DIR/maps/<hash>.png                    semantic-prior masks of the 4 maps (10 px/m)
    DIR/maps/expansion/<location>.json     map expansion "1.3" of all 4 locations
    DIR/maps/prediction/prediction_scenes.json   {scene_name: ["<instance>_<sample>", ...]}
    DIR/shift_world/                       side files, never read by the devkit (below)

Side files (``DIR/shift_world/``), the evaluation ground truth that nuScenes itself lacks:

* ``world.json``: ``{"preset", "seed", "generator_version", "version", "config_hash",
  "pred_stride", "annot_radius_m", "scenes": [{"name", "location", "city": "boston"|"singapore",
  "split", "token"}], "counts": {...}, "drive_side": {location: "right"|"left"},
  "generation_seconds", "workers"}``. Written last: a world without it is incomplete.
* ``violations.json``: a list of ``{"scene": scene_name, "instance_token": str,
  "sample_tokens": [str, ...], "kind": one of VIOLATION_KINDS, "t0_s": float, "t1_s": float}``,
  one record per violating act and observed instance (the samples in the act's time window at
  which that instance is annotated; ``t0_s``/``t1_s`` are seconds from the scene start).
  Kinds: ``red_light`` (entered on a fresh red), ``amber_late`` (entered on amber although it
  could have stopped), ``rolling_stop`` (passed a STOP_SIGN line without stopping),
  ``no_yield`` (took a gap shorter than the yield gap in front of a priority vehicle),
  ``ped_not_yielded`` (passed a crossing while a pedestrian waited to cross).
* ``signal_phases.json``: ``{sample_token: {traffic_light_token: "green"|"amber"|"red"}}``
  for every sample of a map with signals; the traffic-light tokens are the map expansion's
  ``traffic_light`` records (one per signalised approach; the approach's TRAFFIC_LIGHT stop line
  lists it in ``traffic_light_tokens``). Phases are hidden from the tables, as in nuScenes.

Conventions: 2 Hz key frames, 40 samples (20 s) per scene; real scene and location names;
map geometry in [60, 340] m; ``boston-seaport`` drives on the right, ``singapore-*`` on the
left; vehicles stop with the box front just before a stop-line polygon.
"""

GENERATOR_VERSION = "1.0.0"
SIDE_DIR = "shift_world"

from pipeline.world.traffic import VIOLATION_KINDS  # noqa: E402

__all__ = ["GENERATOR_VERSION", "SIDE_DIR", "VIOLATION_KINDS", "generate_world"]


def generate_world(*args, **kwargs):
    """See :func:`pipeline.world.generate.generate_world`."""
    from pipeline.world.generate import generate_world as _gen

    return _gen(*args, **kwargs)
