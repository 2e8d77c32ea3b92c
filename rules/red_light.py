"""Stop at red signals: do not cross a TRAFFIC_LIGHT stop line in the next ``RED_TRUST_S`` seconds
while its light is inferred red.

Semantics: anchor k violates iff, for some TRAFFIC_LIGHT stop line inferred red at this sample,
the front of the target's box (centre + L/2 along the path heading) crosses, forwards (in the
line's travel direction), the line ``CROSS_TOLERANCE_M`` beyond the stop line's far edge, within
the line's lateral extent (+0.5 m), at a pose no later than ``RED_TRUST_S`` = 3 s from now.
Crossing later is not judged: the rule says nothing about the light's phase beyond 3 s.

Signal inference (``pipeline.rulekit.signals.infer_red_lights``; nuScenes has no light
states): red for an approach when a vehicle has stood queued at its line for the last 1 s (the
target itself counts: its own standing at the line is observable), or when vehicles move
straight through the junction from a crossing approach; vetoed when a vehicle of the approach is
driving across the line or pulling away from standstill (the light has just turned green). No
evidence → not red (the rule stays inactive). Measured against a world's hidden phases by
``bench/red_light_inference.py``.

Why 3 s and not the whole 6 s anchor (the reference code's "permanent red"): an inferred red
ends, on average, well inside 6 s. On the ``small`` world, of the approach-samples inferred red,
~40 % leave red within 6 s but only ~25 % within 3 s (``bench/results/rule_quality.md``,
"Remaining red"); queues pull away on green inside the horizon, so a 6 s red makes the GT
anchors of queued vehicles that leave on green violations (25 % of all samples' GT anchors
violated the 6 s rule; 0.5 % violate this one). A second cause is the anchor set: with no
standstill anchor among the K = 415, the GT anchor of a standing vehicle creeps 2 m by 5 s and
4.5 m by 6 s, across the line it waits at; 3 s is well clear of that.

Choices and known limits:
* Only the first 3 s are judged: an anchor that runs the red line at 4-6 s complies (the rule is
  soft by design; active on ~43 % of samples of the small world).
* Front-of-box crossing with a 1 m tolerance: stopping with the bumper on the line complies, so
  do trucks whose centre is far before it; a crossing between two 0.5 s poses is found by a
  segment test, not by sampling.
* Inference errors remain (a vehicle waiting at the line on green to turn reads as red; an
  empty approach reads as not red; turn-arrow phases are not distinguished).
* The travel direction of a line comes from the map's lanes (devkit maps), or the way to the
  nearest junction (hand-built maps); a line whose direction is unknown is skipped.

Measured on the ``small`` world (100 scenes, full build): GT-violation rate 25.0 % → 1.5 % (train 1.4, val 1.8; the rest are GT anchors
crossing on green where a vehicle waiting at the line read as a queue),
active 50.3 % → 42.5 %.
"""

import numpy as np

from pipeline.rulekit import geometry as geo
from pipeline.rulekit import signals
from pipeline.rulekit.api import RuleContext

RED_TRUST_S = 3.0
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
        ok &= ~((i >= 1) & (t[np.maximum(i, 0)] <= RED_TRUST_S))
    return ok
