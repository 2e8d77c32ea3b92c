"""Each metric on cases small enough to compute by hand (values derived in the comments)."""

import math

import pytest
import torch

from model.metrics import (
    ECE,
    NLL,
    MetricSuite,
    MinADE,
    MinFDE,
    MissRate,
    Rank,
    RuleViolation,
    UncertaintyStats,
)

# K = 3 anchors with T = 2 steps; ground truth (0,1),(0,3).
ANCHORS = torch.tensor([
    [[0.0, 1.0], [0.0, 2.0]],  # a0: dists 0, 1        -> ADE 0.5, FDE 1, max 1
    [[1.0, 1.0], [2.0, 2.0]],  # a1: dists 1, sqrt(5)  -> ADE (1+sqrt5)/2, FDE sqrt5, max sqrt5
    [[0.0, 0.0], [0.0, 0.0]],  # a2: dists 1, 3        -> ADE 2, FDE 3, max 3
])
FUTURE = torch.tensor([[[0.0, 1.0], [0.0, 3.0]]])
PROBS = torch.tensor([[0.2, 0.5, 0.3]])  # order by probability: a1, a2, a0
S5 = math.sqrt(5.0)


def value(metric):
    (v,) = metric.compute().values()
    return v


def test_min_ade_uses_the_most_probable_anchors():
    m1, m2, m5 = MinADE(1), MinADE(2), MinADE(5)
    for m in (m1, m2, m5):
        m.update(PROBS, ANCHORS, FUTURE)
    assert value(m1) == pytest.approx((1 + S5) / 2)
    assert value(m2) == pytest.approx((1 + S5) / 2)  # a2 (ADE 2) does not beat a1
    assert value(m5) == pytest.approx(0.5)  # k > K: all anchors, a0 wins


def test_min_fde():
    m1, m5 = MinFDE(1), MinFDE(5)
    m1.update(PROBS, ANCHORS, FUTURE)
    m5.update(PROBS, ANCHORS, FUTURE)
    assert value(m1) == pytest.approx(S5)
    assert value(m5) == pytest.approx(1.0)


def test_miss_rate_is_max_pointwise_with_devkit_boundary():
    m1, m3 = MissRate(1, 2.0), MissRate(3, 2.0)
    m1.update(PROBS, ANCHORS, FUTURE)
    m3.update(PROBS, ANCHORS, FUTURE)
    assert value(m1) == 1.0  # a1: max sqrt5 >= 2
    assert value(m3) == 0.0  # a0: max 1 < 2
    edge = MissRate(3, 1.0)  # a0's max distance equals the tolerance: the devkit counts a miss
    edge.update(PROBS, ANCHORS, FUTURE)
    assert value(edge) == 1.0


def test_per_sample_trajectories_match_shared_anchors():
    m_shared, m_per = MinADE(1), MinADE(1)
    m_shared.update(PROBS, ANCHORS, FUTURE)
    m_per.update(PROBS, ANCHORS[None], FUTURE)
    assert value(m_shared) == value(m_per)


def test_nll_and_rank():
    nll, rnk = NLL(), Rank()
    probs = torch.tensor([[0.2, 0.5, 0.3], [0.2, 0.5, 0.3], [0.0, 1.0, 0.0]])
    gt = torch.tensor([0, 1, 0])
    nll.update(probs, gt)
    rnk.update(probs, gt)
    # -log .2, -log .5, -log(1e-7 floor)
    assert value(nll) == pytest.approx((-math.log(0.2) - math.log(0.5) - math.log(1e-7)) / 3)
    # ranks 3, 1, 2 (tie between classes 0 and 2 at p = 0: lower index first)
    assert value(rnk) == pytest.approx(2.0)


def test_rank_ties_break_by_lower_index():
    rnk = Rank()
    rnk.update(torch.tensor([[0.4, 0.4, 0.2], [0.4, 0.4, 0.2]]), torch.tensor([1, 0]))
    assert value(rnk) == pytest.approx(1.5)  # ranks 2 and 1


def test_ece_fifteen_bins():
    probs = torch.tensor([[0.9, 0.1], [0.9, 0.1], [0.5, 0.5], [0.35, 0.65]])
    gt = torch.tensor([0, 1, 0, 1])
    # bin 13 (0.867, 0.933]: conf .9, acc .5 -> |.5-.9| = .4, weight 2/4
    # bin 7 (0.467, 0.533]: conf .5, acc 1 (tie -> class 0)  -> .5, weight 1/4
    # bin 9 (0.6, 0.667]: conf .65, acc 1 -> .35, weight 1/4
    ece = ECE(15)
    ece.update(probs, gt)
    assert value(ece) == pytest.approx(0.5 * 0.4 + 0.25 * 0.5 + 0.25 * 0.35)
    rel = ece.reliability()
    assert rel["count"].tolist() == [0] * 7 + [1, 0, 1, 0, 0, 0, 2, 0]
    # streaming: two updates give the same value as one
    ece2 = ECE(15)
    ece2.update(probs[:1], gt[:1])
    ece2.update(probs[1:], gt[1:])
    assert value(ece2) == pytest.approx(value(ece))


def test_ece_bin_edges_are_right_closed():
    conf = torch.tensor([0.0, 1 / 15, 0.0667, 1.0], dtype=torch.float64)
    assert ECE.bin_index(conf, 15).tolist() == [0, 0, 1, 14]


E15 = torch.tensor([m / 15 for m in range(16)])  # float32 edges nearest to m/15


def _reference_ece(conf, correct, n_bins=15):
    """Guo et al.'s binning written out as their code's loop (conf > lower & conf <= upper) with
    the edges m/M rounded to conf's dtype; conf = 0 added to the first bin (their code drops it)."""
    edges = torch.tensor([m / n_bins for m in range(n_bins + 1)], dtype=torch.float64).to(conf.dtype)
    ece = 0.0
    for i, (lo, hi) in enumerate(zip(edges[:-1], edges[1:], strict=True)):
        inb = (conf > lo) & (conf <= hi)
        if i == 0:
            inb |= conf <= 0
        if i == n_bins - 1:
            inb |= conf > 1
        if inb.any():
            ece += float(inb.double().mean()) * abs(float(correct[inb].double().mean()) - float(conf[inb].double().mean()))
    return ece


def test_ece_confidences_on_edges_go_to_the_lower_bin():
    up = lambda x: torch.nextafter(x, torch.tensor(2.0, dtype=x.dtype))  # noqa: E731
    for edges in (E15, E15.double().new_tensor([m / 15 for m in range(16)])):  # float32, float64
        # an edge itself -> the bin below it; the next float above -> the bin above
        assert ECE.bin_index(edges[1:], 15).tolist() == list(range(15))
        assert ECE.bin_index(up(edges[1:-1]), 15).tolist() == list(range(1, 15))
    # 0 -> first bin, 1.0 (and rounding above 1) -> last, just above 0 -> first
    assert ECE.bin_index(torch.tensor([0.0, 1.0, 1.0000001, 1e-9]), 15).tolist() == [0, 14, 14, 0]
    # decimal edges as written go to the lower bin in either dtype (the old ceil(conf * 15) - 1
    # in float64 put 0.2 in bin 3: ceil(3.0000000000000004) - 1)
    for dt in (torch.float32, torch.float64):
        assert ECE.bin_index(torch.tensor([0.2, 0.4, 0.6, 0.8, 1 / 3, 2 / 3], dtype=dt), 15).tolist() == [2, 5, 8, 11, 4, 9]
    # the authors' float32 torch.linspace edges are one ulp off at m = 3, 6..10: e.g. 0.6
    lin = torch.linspace(0, 1, 16)
    assert lin[9] < torch.tensor(0.6) and int(torch.bucketize(torch.tensor(0.6), lin) - 1) == 9


def test_ece_hand_computed_with_edge_confidences():
    """K = 2 rows; top-1 confidences on edges and at 1.0 (values derived in the comments)."""
    probs = torch.tensor([
        [1.0, 0.0],  # conf 1.0, correct            -> bin 14
        [1.0, 0.0],  # conf 1.0, wrong              -> bin 14
        [0.6, 0.4],  # conf 0.6 = e_9               -> bin 8 (0.5333, 0.6], correct
        [0.4, 0.6],  # conf 0.6, wrong              -> bin 8
        [0.8, 0.2],  # conf 0.8 = e_12              -> bin 11 (0.7333, 0.8], correct
    ])
    gt = torch.tensor([0, 1, 0, 0, 0])
    ece = ECE(15)
    ece.update(probs, gt)
    # bin 14: acc 1/2, conf 1 -> .5 x 2/5; bin 8: acc 1/2, conf .6 -> .1 x 2/5; bin 11: acc 1, conf .8 -> .2 x 1/5
    c6, c8 = float(torch.tensor(0.6)), float(torch.tensor(0.8))  # float32 confidences, as binned
    expected = 0.4 * 0.5 + 0.4 * abs(0.5 - c6) + 0.2 * abs(1 - c8)
    assert value(ece) == pytest.approx(expected, abs=1e-12)
    assert ece.reliability()["count"].tolist() == [0] * 8 + [2, 0, 0, 1, 0, 0, 2]
    conf, pred = probs.max(1)
    assert value(ece) == pytest.approx(_reference_ece(conf, (pred == gt).float()), abs=1e-7)


def test_ece_matches_reference_loop_on_random_and_edge_confidences():
    g = torch.Generator().manual_seed(0)
    k = 5
    logits = torch.randn(4000, k, generator=g) * 2
    probs = torch.softmax(logits, -1)
    # plant confidences exactly on every edge and at 1: top-1 = e_m, rest spread evenly
    edge = E15[4:].double()  # >= 1/k so it is the top-1
    planted = torch.cat([edge[:, None], ((1 - edge) / (k - 1))[:, None].expand(-1, k - 1)], 1)
    probs = torch.cat([probs.double(), planted]).float()
    gt = torch.randint(0, k, (len(probs),), generator=g)
    ece = ECE(15)
    for chunk in range(0, len(probs), 777):  # streaming
        ece.update(probs[chunk:chunk + 777], gt[chunk:chunk + 777])
    conf, pred = probs.max(1)
    assert value(ece) == pytest.approx(_reference_ece(conf, (pred == gt).float()), abs=1e-6)
    counts = torch.bincount(ECE.bin_index(conf, 15), minlength=15).tolist()
    assert counts == ece.reliability()["count"].tolist()


def test_rule_violation_top1_topk_mass():
    labels = torch.tensor([[[True, False, True], [True, True, False]]])  # [B=1, R=2, K=3]
    rv = RuleViolation(["drivable_area", "red_light"], k=2)
    rv.update(PROBS, labels)
    out = rv.compute()
    # top-1 = a1, top-2 = a1, a2; AND of both rules = [T, F, F]
    assert out["viol_top1/drivable_area"] == 1.0
    assert out["viol_top1/red_light"] == 0.0
    assert out["viol_top1/all"] == 1.0
    assert out["viol_top2/drivable_area"] == 0.5
    assert out["viol_top2/red_light"] == 0.5
    assert out["viol_top2/all"] == 1.0
    assert out["viol_mass/drivable_area"] == pytest.approx(0.5)
    assert out["viol_mass/red_light"] == pytest.approx(0.3)
    assert out["viol_mass/all"] == pytest.approx(0.8)
    assert out["active/red_light"] == 1.0


def test_rule_violation_rejects_wrong_rule_count():
    with pytest.raises(ValueError, match="expected 1"):
        RuleViolation(["a"]).update(PROBS, torch.ones(1, 2, 3, dtype=torch.bool))


def test_uncertainty_auroc_separates_cities():
    u = UncertaintyStats()
    u.update(torch.tensor([0.1, 0.4]), torch.tensor([1.0, 1.0]), torch.tensor([False, False]))
    u.update(torch.tensor([0.35, 0.8]), torch.tensor([1.0, 1.0]), torch.tensor([True, True]))
    out = u.compute()
    # OOD > ID pairs: (.35,.1) (.8,.1) (.8,.4) of 4 -> .75; aleatoric all tied -> .5
    assert out["auroc_epistemic"] == pytest.approx(0.75)
    assert out["auroc_aleatoric"] == pytest.approx(0.5)
    assert out["epistemic"] == pytest.approx(0.4125)
    only_id = UncertaintyStats()
    only_id.update(torch.tensor([0.1]), torch.tensor([0.2]), torch.tensor([False]))
    assert math.isnan(only_id.compute()["auroc_epistemic"])


def test_suite_combines_everything():
    suite = MetricSuite(ANCHORS, rule_names=["drivable_area"])
    suite.update(PROBS, FUTURE, torch.tensor([0]), rule_labels=torch.ones(1, 1, 3, dtype=torch.bool),
                 epistemic=torch.tensor([0.5]), aleatoric=torch.tensor([0.1]))
    out = suite.compute()
    assert out["minADE_1"] == pytest.approx((1 + S5) / 2)
    assert out["minFDE_1"] == pytest.approx(S5)
    assert out["RNK"] == 3.0
    assert out["viol_top1/drivable_area"] == 0.0
    assert out["epistemic"] == pytest.approx(0.5)
    suite.reset()
    assert math.isnan(suite.compute()["NLL"])
