"""Trial runs of a candidate rule on a few real scenes of the workspace's world.

The contexts are built in the parent with the rule kit's ``ContextBuilder`` (trusted code) and
sent to the confined rule process as plain data (:mod:`pipeline.confine`). The report gives, per scene, the fraction of compliant anchors, and
for every approved rule in ``rules/`` the agreement with the candidate on the samples where
either of them is *active* (not all-compliant): that is where the two overlap in meaning.

Trial anchors: a fixed lattice of constant-speed, constant-yaw-rate trajectories (speeds 0-14 m/s
x yaw rates -0.4..0.4 rad/s), so trials need no dataset build. The labeller uses the real
CoverNet anchor set.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.authoring.sandbox import SandboxLimits, SandboxResult, run_in_sandbox

TRIAL_SPEEDS = (0.0, 2.0, 4.0, 6.0, 8.0, 10.0, 12.0, 14.0)
TRIAL_YAW_RATES = (-0.4, -0.2, -0.1, 0.0, 0.1, 0.2, 0.4)


def trial_anchors(speeds=TRIAL_SPEEDS, yaw_rates=TRIAL_YAW_RATES, steps: int = 12,
                  dt: float = 0.5) -> np.ndarray:
    """[K, 12, 2] agent-frame anchors (x right, y forward), K = len(speeds) * len(yaw_rates).
    A positive yaw rate turns left (towards -x). Integrated exactly for a unicycle."""
    t = np.arange(1, steps + 1) * dt
    v = np.repeat(np.asarray(speeds, float), len(yaw_rates))[:, None]
    w = np.tile(np.asarray(yaw_rates, float), len(speeds))[:, None]
    small = np.abs(w) < 1e-9
    ws = np.where(small, 1.0, w)
    fwd = np.where(small, v * t, v * np.sin(ws * t) / ws)
    side = np.where(small, 0.0, -v * (1 - np.cos(ws * t)) / ws)
    return np.stack([side, fwd], axis=-1)


_CONTEXT_CACHE: dict[tuple, tuple[list, list]] = {}


class TrialWorldError(RuntimeError):
    """The trial world cannot be loaded (message names the dataroot and the fix)."""


#: Candidate samples per scene (evenly spaced in time) from which the most eventful are tried.
POOL_PER_SCENE = 12
EVENT_RADIUS_M = 40.0
EVENT_LAYERS = ("stop_line", "ped_crossing", "road_segment")


@dataclass(frozen=True)
class TrialSample:
    scene: str
    instance_token: str
    sample_token: str
    location: str


class TrialWorld:
    """A handful of prediction samples of a dataroot, spread over scenes and locations.

    Args:
        dataroot, version: the nuScenes dataroot and table version.
        n_scenes: scenes to draw from; per_scene: samples per scene (the most eventful of
            ``POOL_PER_SCENE`` evenly spaced ones).
        split: devkit prediction split (default ``mini_train`` for v1.0-mini, else ``train_val``).
    """

    def __init__(self, dataroot: Path, version: str, n_scenes: int = 3, per_scene: int = 3,
                 split: str | None = None) -> None:
        self.dataroot = Path(dataroot)
        self.version = version
        self.n_scenes = n_scenes
        self.per_scene = per_scene
        self.split = split or ("mini_train" if version.endswith("mini") else "train_val")
        self.anchors = trial_anchors()
        self._built: tuple[list[TrialSample], list] | None = None

    def _load(self):
        from pipeline.devkit import load_devkit, prediction_split
        from pipeline.rulekit.context import ContextBuilder

        nusc, helper = load_devkit(self.dataroot, self.version)
        tokens = prediction_split(self.split, self.dataroot)
        by_scene: dict[str, list[tuple[int, str, str]]] = defaultdict(list)
        for tok in tokens:
            inst, samp = tok.split("_")
            s = nusc.get("sample", samp)
            by_scene[s["scene_token"]].append((s["timestamp"], inst, samp))
        scenes = sorted(by_scene, key=lambda st: nusc.get("scene", st)["name"])
        # Round-robin over locations so a trial sees more than one map when it can.
        loc = {st: nusc.get("log", nusc.get("scene", st)["log_token"])["location"] for st in scenes}
        order: list[str] = []
        pools = defaultdict(list)
        for st in scenes:
            pools[loc[st]].append(st)
        while len(order) < min(self.n_scenes, len(scenes)):
            for lo in sorted(pools):
                if pools[lo] and len(order) < self.n_scenes:
                    order.append(pools[lo].pop(0))
        builder = ContextBuilder(nusc, helper)
        samples, contexts = [], []
        for st in order:
            rows = sorted(by_scene[st])
            pool = np.unique(np.linspace(0, len(rows) - 1, POOL_PER_SCENE).round().astype(int))
            pick = self._most_eventful([rows[i] for i in pool], builder, loc[st], nusc)
            for _, inst, samp in pick:
                samples.append(TrialSample(nusc.get("scene", st)["name"], inst, samp, loc[st]))
                contexts.append(builder.build(inst, samp, self.anchors))
        return samples, contexts

    def _most_eventful(self, rows, builder, location: str, nusc) -> list[tuple[int, str, str]]:
        """``per_scene`` of ``rows`` with the most rule-relevant map features (stop lines, ped
        crossings, intersections) and agents within ``EVENT_RADIUS_M`` of the agent, so a trial
        exercises the rule rather than an empty road; time order kept, ties by time."""
        import shapely

        index = builder.map_index(location)
        scores = []
        for j, (_, inst, samp) in enumerate(rows):
            xy = builder.helper.get_sample_annotation(inst, samp)["translation"][:2]
            reach = shapely.Point(xy).buffer(EVENT_RADIUS_M)
            n_map = sum(len(index.query(layer, reach)) for layer in EVENT_LAYERS if layer in index.layers)
            n_agents = len(nusc.get("sample", samp)["anns"])
            scores.append((-(n_map * 3 + n_agents), j))
        keep = sorted(j for _, j in sorted(scores)[: self.per_scene])
        return [rows[j] for j in keep]

    def _key(self) -> tuple:
        tables = self.dataroot / self.version / "sample_annotation.json"
        st = tables.stat() if tables.is_file() else None
        return (str(self.dataroot.resolve()), self.version, self.n_scenes, self.per_scene,
                self.split, st and (st.st_mtime_ns, st.st_size))

    def contexts(self) -> tuple[list[TrialSample], list]:
        """The trial samples and their RuleContexts (cached per process: an interactive review
        re-checks several edits against the same world)."""
        if self._built is None:
            key = self._key()
            if key not in _CONTEXT_CACHE:
                _CONTEXT_CACHE.clear()  # one world at a time is plenty
                try:
                    loaded = self._load()
                except (OSError, ValueError, KeyError, AssertionError) as e:
                    raise TrialWorldError(
                        f"cannot load the trial world {self.dataroot} ({self.version}): "
                        f"{type(e).__name__}: {e}; regenerate it (`shift-label world --preset mini "
                        f"--out {self.dataroot} --force`) or pass another --dataroot/--version"
                    ) from e
                if not loaded[1]:
                    raise TrialWorldError(
                        f"the trial world {self.dataroot} has no prediction samples in split "
                        f"{self.split!r}; pass a dataroot with maps/prediction/prediction_scenes.json")
                _CONTEXT_CACHE[key] = loaded
            self._built = _CONTEXT_CACHE[key]
        return self._built


def existing_rule_labels(rules_dir: Path, contexts: list) -> tuple[dict[str, list[np.ndarray]], list[str]]:
    """Labels of the approved rules on the trial contexts. Approved rules are untrusted code
    too: they run in their own confined processes (:mod:`pipeline.confine`), like the candidate."""
    from pipeline.confine import ConfinementError, RuleLoadError
    from pipeline.rulekit.execute import label_batch
    from pipeline.rulekit.loader import RuleIntegrityError, load_rules

    notes: list[str] = []
    try:
        rules = load_rules(rules_dir) if Path(rules_dir).is_dir() else []
    except (RuleIntegrityError, FileNotFoundError) as e:
        return {}, [f"existing rules not compared: {e}"]
    if not rules or not contexts:
        return {}, notes
    try:
        results = label_batch(rules, contexts)
    except (ConfinementError, RuleLoadError) as e:
        return {}, [f"existing rules not compared: {e}"]
    out: dict[str, list[np.ndarray]] = {}
    for rid, res in results.items():
        if res.ok.all():
            out[rid] = list(res.masks)
        else:  # an approved rule failing here is reported, not fatal to a trial
            bad = int((~res.ok).sum())
            first = next(e for e in res.errors if e)
            notes.append(f"rule {rid} failed on {bad} trial sample(s): {first}")
    return out, notes


def summarize(samples: list[TrialSample], result: SandboxResult,
              existing: dict[str, list[np.ndarray]]) -> dict:
    """The trial report stored with the candidate (JSON-serialisable)."""
    per_sample = []
    labels: list[np.ndarray | None] = [None] * len(samples)
    for o in result.outcomes:
        labels[o.index] = o.compliant
    for i, s in enumerate(samples):
        lab = labels[i]
        per_sample.append({
            "scene": s.scene, "location": s.location, "instance_token": s.instance_token,
            "sample_token": s.sample_token,
            "fraction_compliant": None if lab is None else float(lab.mean()),
            "active": None if lab is None else bool(not lab.all()),
            "compliant": None if lab is None else "".join("1" if b else "0" for b in lab),
        })
    per_scene: dict[str, dict] = {}
    for s, row in zip(samples, per_sample, strict=True):
        d = per_scene.setdefault(s.scene, {"location": s.location, "samples": 0, "fractions": []})
        d["samples"] += 1
        if row["fraction_compliant"] is not None:
            d["fractions"].append(row["fraction_compliant"])
    for d in per_scene.values():
        fr = d.pop("fractions")
        d["fraction_compliant"] = float(np.mean(fr)) if fr else None
    agreement = {}
    if all(lab is not None for lab in labels):
        for rid, theirs in existing.items():
            overlap = [i for i, (a, b) in enumerate(zip(labels, theirs, strict=True))
                       if not a.all() or not b.all()]
            agree = (float(np.mean(np.concatenate([labels[i] == theirs[i] for i in overlap])))
                     if overlap else None)
            agreement[rid] = {"overlap_samples": len(overlap), "agreement": agree}
    return {
        "ok": result.ok, "n_samples": len(samples), "n_anchors": int(len(labels[0])) if labels and
        labels[0] is not None else None, "per_scene": per_scene, "per_sample": per_sample,
        "agreement": agreement, "findings": [f.to_dict() for f in result.findings()],
        # blocked / returncode / stdout: keys of the candidate.json format from an earlier
        # sandbox, kept for readers of it; always [], None and "" (a refused operation is a
        # finding, the rule process's exit is in "crash", its output goes to /dev/null)
        "sandbox": {"wall_s": round(result.wall_s, 3), "isolation": result.isolation,
                    "blocked": [], "crash": result.crash, "returncode": None, "stdout": ""},
    }


def run_trial(code: str, world: TrialWorld, rules_dir: Path,
              limits: SandboxLimits | None = None) -> tuple[dict, list]:
    """Sandbox the candidate on the trial world; returns (report, contexts)."""
    samples, contexts = world.contexts()
    result = run_in_sandbox(code, contexts, limits)
    existing, notes = existing_rule_labels(rules_dir, contexts) if result.ok else ({}, [])
    report = summarize(samples, result, existing)
    report["notes"] = notes
    return report, contexts
