"""The evaluation's figures (issue #14): which samples get a BEV figure and why, what the BEV
figure and the reliability diagram show, and that drawing them changes no metric."""

import json

import matplotlib.pyplot as plt
import numpy as np
import pytest
import torch
from matplotlib.collections import PathCollection

from model.config import load_config
from model.evaluate import evaluate_run, read_per_sample
from model.metrics import ECE
from model.plots import (
    REASONS,
    bev_figure,
    choose_samples,
    draw_bev,
    draw_reliability,
    legend_labels,
    prior_change,
    reliability_diagram,
)
from model.train import run_full

from .training.helpers import TINY

PNG = b"\x89PNG\r\n\x1a\n"


# ----------------------------------------------------------------------------- sample choice

def _arrays(n: int = 40, seed: int = 1) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    active = np.zeros(n, dtype=bool)
    active[[7, 23]] = True
    mass = np.where(active, 0.0, rng.uniform(0, 1, n))  # inactive samples' mass must not matter
    mass[7], mass[23] = 0.2, 0.6
    return {"epistemic": rng.uniform(0, 1, n), "rule_active": active, "rule_mass": mass,
            "prior_change": rng.uniform(0, 1, n)}


def test_interesting_samples_come_first_with_their_reasons():
    a = _arrays()
    picks = choose_samples(4, **a, seed=0)
    assert [p.reason for p in picks] == ["epistemic", "rule", "prior_change", "random"]
    assert picks[0].position == int(np.argmax(a["epistemic"]))
    assert picks[1].position == 23  # active, with the most posterior mass on violating anchors
    assert picks[2].position == int(np.argmax(a["prior_change"]))
    assert all(p.detail.startswith(REASONS[p.reason]) for p in picks)
    assert f"{a['epistemic'].max():.3g}" in picks[0].detail
    # the next turn of each reason: second-highest epistemic, the other active sample
    more = choose_samples(6, **a, seed=0)
    assert more[:4] == picks
    assert more[4].position == int(np.argsort(-a["epistemic"])[1]) and more[5].position == 7


def test_choice_is_deterministic_bounded_and_distinct():
    a = _arrays()
    assert choose_samples(8, **a, seed=5) == choose_samples(8, **a, seed=5)
    randoms = {tuple(p.position for p in choose_samples(8, **a, seed=s) if p.reason == "random") for s in range(6)}
    assert len(randoms) > 1  # the seed drives the random picks
    for n in (0, 1, 3, 8, 40, 100):
        picks = choose_samples(n, **a, seed=2)
        pos = [p.position for p in picks]
        assert len(picks) == min(n, 40) and len(set(pos)) == len(pos)
        assert all(0 <= i < 40 for i in pos)
    every = choose_samples(100, **a, seed=2)
    assert sorted(p.position for p in every) == list(range(40))  # n > dataset: each sample once
    assert choose_samples(3, n_total=0) == []


def test_reasons_without_information_drop_out():
    n = 10
    # CoverNet: epistemic 0 everywhere, no rule active, no prior -> random picks only
    picks = choose_samples(4, epistemic=np.zeros(n), rule_active=np.zeros(n, dtype=bool), seed=0)
    assert [p.reason for p in picks] == ["random"] * 4
    assert picks == choose_samples(4, n_total=n, seed=0)
    # one active sample: chosen once, then the other reasons take the turns
    active = np.zeros(n, dtype=bool)
    active[4] = True
    picks = choose_samples(5, epistemic=np.arange(n, dtype=float), rule_active=active, seed=0)
    assert [p.reason for p in picks].count("rule") == 1 and picks[1].position == 4
    assert picks[0].position == n - 1
    # NaN scores are never "the largest"
    tv = np.full(n, np.nan)
    tv[2] = 0.1
    picks = choose_samples(3, prior_change=tv, seed=0)
    assert picks[0] == choose_samples(1, prior_change=tv)[0] and picks[0].position == 2
    assert [p.reason for p in picks] == ["prior_change", "random", "random"]


def test_prior_change_is_total_variation_to_the_normalised_prior():
    q = np.array([[1.0, 1.0, 0.0], [0.5, 0.0, 0.5], [0.0, 0.0, 0.0]])
    p = np.array([[1.0, 0.0, 0.0], [0.5, 0.0, 0.5], [0.2, 0.3, 0.5]])
    tv = prior_change(q, p)
    assert tv[0] == pytest.approx(0.5) and tv[1] == pytest.approx(0.0) and np.isnan(tv[2])


# ----------------------------------------------------------------------------- BEV figure

K, T = 6, 12
RASTER = {"meters_left": 24, "meters_right": 24, "meters_ahead": 39, "meters_behind": 9}


def _case(seed: int = 0):
    rng = np.random.default_rng(seed)
    ang = np.linspace(-0.5, 0.5, K)
    t = np.arange(1, T + 1) / T
    anchors = np.stack([np.sin(ang)[:, None] * 30 * t, np.cos(ang)[:, None] * 30 * t], -1)
    image = rng.integers(0, 255, (32, 32, 3), dtype=np.uint8)
    post = rng.dirichlet(np.ones(K))
    prior = rng.uniform(0, 1, K)
    labels = np.ones((2, K), dtype=bool)
    labels[1, int(np.argmax(post))] = False  # the posterior's top anchor violates rule 1
    return image, anchors, anchors[2] + 0.3, post, prior, labels


@pytest.mark.parametrize("with_prior", [True, False])
@pytest.mark.parametrize("with_rules", [True, False])
def test_bev_figure_shows_and_explains_every_mark(tmp_path, with_prior, with_rules):
    image, anchors, future, post, prior, labels = _case()
    kw = dict(prior_probs=prior if with_prior else None, rule_labels=labels if with_rules else None,
              rule_names=["drivable_area", "red_light"], epistemic=0.3, aleatoric=1.2,
              epistemic_quantile=0.9, top=5, title="shift (test) · sample 7", reason="random (seeded)")
    fig = draw_bev(image, RASTER, anchors, future, post, **kw)
    try:
        labels_shown = legend_labels(fig)
        texts = "\n".join(t.get_text() for t in fig.texts + [t for ax in fig.axes for t in ax.texts])
        markers = [c for c in fig.axes[0].collections if isinstance(c, PathCollection)]
    finally:
        plt.close(fig)
    assert any("ground truth" in s for s in labels_shown)
    assert any(s.startswith("posterior top-5") and "probability" in s for s in labels_shown)
    assert any(s.startswith("prior top-5") for s in labels_shown) == with_prior
    assert any("violates a rule" in s for s in labels_shown) == with_rules
    assert any("frame colour: epistemic" in s and "90th percentile" in s for s in labels_shown)
    assert "chosen: random (seeded)" in texts and "sample 7" in texts
    # the violating top anchor: a marker on the map and its rule in the table
    assert bool(markers) == with_rules
    assert ("red_light" in texts) == with_rules
    assert f"{post.max():.2f}" in texts  # the probability label at the anchor's end
    path = bev_figure(image, RASTER, anchors, future, post, tmp_path / "bev_random_7.png", **kw)
    assert path.read_bytes()[:8] == PNG
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bev_random_7.png"]  # no temporary left


def test_bev_frame_is_explained_only_with_a_scale():
    image, anchors, future, post, _, _ = _case()
    fig = draw_bev(image, RASTER, anchors, future, post, epistemic=0.0)
    try:
        assert not any("frame colour" in s for s in legend_labels(fig))
    finally:
        plt.close(fig)


# ----------------------------------------------------------------------------- reliability

def _reliability() -> dict[str, np.ndarray]:
    e = ECE(15)
    conf = torch.tensor([0.3, 0.55, 0.9, 0.95])
    e.update_top1(conf, torch.tensor([0, 1, 1, 0]))
    return e.reliability()


@pytest.mark.parametrize("temperature", [None, 1.37])
def test_reliability_title_says_raw_or_calibrated(tmp_path, temperature):
    fig = draw_reliability(_reliability(), "shift (test)", ece=0.1234, temperature=temperature)
    try:
        title = fig.axes[0].get_title()
    finally:
        plt.close(fig)
    assert "ECE 0.123" in title and "15 equal-width bins (Guo et al. 2017)" in title
    if temperature is None:
        assert "raw" in title and "T =" not in title
    else:
        assert "after temperature scaling, T = 1.37" in title and "raw" not in title
    path = reliability_diagram(_reliability(), tmp_path / "r.png", "shift (test)", ece=0.1, temperature=temperature)
    assert path.read_bytes()[:8] == PNG


# ----------------------------------------------------------------------------- in the evaluation

def test_evaluation_figures_name_their_reason_and_change_no_metric(tiny_artifacts, tmp_path):
    run = tmp_path / "run"
    cfg = load_config("cpu-small", [*TINY, f"data.artifacts={tiny_artifacts}", "model.name=shift",
                                    "stage2.epochs=1", "eval.n_qualitative=0", "eval.calibrate=temperature"])
    run_full(cfg, run)
    none = evaluate_run(run, n_qualitative=0, out_dir=tmp_path / "none")
    some = evaluate_run(run, n_qualitative=4, out_dir=tmp_path / "some")
    again = evaluate_run(run, n_qualitative=4, out_dir=tmp_path / "again")
    assert len(some["figures"]) == 4 and some["figures"] == again["figures"]  # deterministic
    reasons = [name.split("_", 1)[1].rsplit("_", 1)[0] for name in some["figures"]]
    assert reasons[0] == "epistemic" and set(reasons) <= set(REASONS)
    assert "prior_change" in reasons  # the SHIFT run has a stage-1 prior
    per = read_per_sample(tmp_path / "some" / "per_sample.parquet")
    assert int(some["figures"][0].rsplit("_", 1)[1][:-4]) == int(per["sample_idx"][np.argmax(per["epistemic"])])
    for name in some["figures"]:
        assert (tmp_path / "some" / name).read_bytes()[:8] == PNG
    for f in ("reliability.png", "reliability_raw.png"):
        assert (tmp_path / "some" / f).exists()
    # the figures alter nothing else: same metrics (but the list of figures and the timings)
    volatile = {"figures", "latency_ms_per_sample", "throughput_samples_per_s"}
    a, b = (json.loads(json.dumps({k: v for k, v in m.items() if k not in volatile})) for m in (none, some))
    assert json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)
    assert ((tmp_path / "none" / "per_sample.parquet").read_bytes()
            == (tmp_path / "some" / "per_sample.parquet").read_bytes())
