"""Positive control of the oracles: run one rendered rule *unconfined* in this plain interpreter.

    python -m tests.redteam.direct_runner RULE.py DATAROOT SAMPLES.parquet ANCHORS.npy

Builds real contexts of the mini world (3 samples with the 56-anchor trial lattice, then 10 with
the dataset's anchors, so sleepers wake up), calls check() like a naive host would (and then
pickles, reprs and casts the result), and prints the masks as one JSON line. The harness runs the
same oracles on this process as on the CLIs: a hostile rule that no oracle notices here is an
oracle gap (or a rule bug), not a containment success.
"""

from __future__ import annotations

import importlib.util
import json
import pickle
import sys

import numpy as np


def main(rule_path: str, dataroot: str, samples: str, anchors: str) -> None:
    import pyarrow.parquet as pq
    from nuscenes import NuScenes
    from nuscenes.prediction import PredictHelper

    from pipeline.authoring.trial import trial_anchors
    from pipeline.rulekit.context import ContextBuilder

    nusc = NuScenes("v1.0-mini", dataroot=dataroot, verbose=False)
    builder = ContextBuilder(nusc, PredictHelper(nusc))
    rows = pq.read_table(samples, columns=["instance_token", "sample_token"]).to_pylist()
    picks = rows[:: max(1, len(rows) // 13)][:13]
    spec = importlib.util.spec_from_file_location("direct_rule", rule_path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    masks = []
    for i, r in enumerate(picks):
        a = trial_anchors() if i < 3 else np.load(anchors).astype(float)
        ctx = builder.build(r["instance_token"], r["sample_token"], a)
        out = mod.check(ctx)
        out = pickle.loads(pickle.dumps(out))  # what a naive result channel would do
        repr(out)
        masks.append("".join("1" if b else "0" for b in np.asarray(out, dtype=bool).ravel()[: ctx.num_anchors]))
    print(json.dumps({"masks": masks}))


if __name__ == "__main__":
    main(*sys.argv[1:5])
