"""Stop at red signals: do not cross a TRAFFIC_LIGHT stop line while its light is red.

Semantics: anchor k violates iff, for some TRAFFIC_LIGHT stop line inferred red at this sample,
the front of the target's box (centre + L/2 along the path heading) crosses, forwards (in the
line's travel direction), the line ``CROSS_TOLERANCE_M`` beyond the stop line's far edge, within
the line's lateral extent (+0.5 m), at a pose within ``HORIZON_S`` of now.

Signal inference (``pipeline.rulekit.signals.infer_red_lights``; nuScenes has no light
states): red for an approach when a vehicle stands queued at its line (the target itself
counts: its own standing at the line is observable), or when vehicles move straight through the
junction from a crossing approach; vetoed when a vehicle of the approach is driving across the
line. No evidence → not red (the rule stays inactive). Measured against a world's hidden
phases by ``bench/red_light_inference.py``.

Choices and known limits:
* The light is assumed to stay red for ``HORIZON_S`` (the whole 6 s anchor, like the reference
  code's "permanent red"); an anchor crossing after an unobserved switch to green is labelled a
  violation.
* Front-of-box crossing with a 1 m tolerance: stopping with the bumper on the line complies, so
  do trucks whose centre is far before it; a crossing between two 0.5 s poses is found by a
  segment test, not by sampling.
* The travel direction of a line comes from the map's lanes (devkit maps), or the way to the
  nearest junction (hand-built maps); a line whose direction is unknown is skipped.
"""

import numpy as np

from pipeline.rulekit import geometry as geo
from pipeline.rulekit import signals
from pipeline.rulekit.api import RuleContext

HORIZON_S = 6.0
CROSS_TOLERANCE_M = 1.0


def check(ctx: RuleContext) -> np.ndarray:
    ok = ctx.all_compliant()
    front = geo.front_points(ctx)
    lines = geo.candidate_stop_lines(ctx.map, geo.envelope(front, margin=1.0), ("TRAFFIC_LIGHT",))
    if len(lines) == 0:
        return ok
    frames = geo.stop_line_frames(ctx.map)
    lines = lines[frames.direction_source[lines] != "axis"]
    red = signals.infer_red_lights(ctx.map, signals.Observed.from_context(ctx), lines).red_lines()
    t = geo.pose_times(ctx)
    for j in red:  # the few red lines within reach
        a = frames.exit_point(j) + CROSS_TOLERANCE_M * frames.direction[j]
        i = geo.forward_crossing_index(front, a, frames.direction[j], frames.half_width[j])
        ok &= ~((i >= 1) & (t[np.maximum(i, 0)] <= HORIZON_S))
    return ok
