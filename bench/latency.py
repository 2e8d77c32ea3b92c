"""Prediction latency: SHIFT (HetSNGP head) vs CoverNet (softmax head), same backbone, CPU.

Both models are the same ``AnchorClassifier`` trunk (backbone -> GAP ⊕ state -> 4096 SN hidden
layer) and differ only in the head, so the ratio isolates the head's cost. SHIFT predicts with
its evaluation path (``HetSNGPHead.predict``, the evaluation-mode forward): GP variance from the
cached Laplace covariance, edward2 variance mixing, S = 1000 MC samples of the K = 415 utilities
for ``p_bar`` and the S_f = 64 x S grid of the uncertainty decomposition (factorised estimator,
seeded noise shared by the batch; ``model/heads/predictive.py``).

Everything is measured in one run, interleaved (A, B, A, B, ...) so that load on a shared
machine hits both alike; medians are reported:

1. end to end, ResNet-18 at 96 px, batch 1, one torch thread (>= 40 timed runs);
2. the heads alone on the trunk's h [1, 4096], with a breakdown of the HetSNGP head (RFF
   features + GP mean, GP variance, factor loadings and diagonal, MC joint samples -> p_bar,
   decomposition grid -> entropies) and, for reference, the paper's plain joint-sample
   estimator of p_bar alone (the pre-issue-#13 path's MC cost);
3. batch-256 throughput (samples/s), same models;
4. the paper preset (ResNet-50, 480 px), batch 1 (a few runs; ``--skip-paper`` to leave it out).

    python bench/latency.py                      # all of it, 1 thread
    python bench/latency.py --repeats 60 --skip-paper

Writes bench/results/latency.md (assembled into bench/RESULTS.md by bench/run_all.py).
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from model.heads import mc_noise  # noqa: E402
from model.heads.predictive import block_rows, het_softmax_fast, het_softmax_plain  # noqa: E402
from model.network import AnchorClassifier  # noqa: E402

K, D, HIDDEN, R, S, SF = 415, 1024, 4096, 10, 1000, 64
HEAD_KW = {"num_features": D, "num_factors": R, "test_mc_samples": S, "temperature": 1.25}


def build(head: str, backbone: str) -> AnchorClassifier:
    torch.manual_seed(0)
    model = AnchorClassifier(backbone, hidden_dim=HIDDEN, head=head, num_classes=K, sn_bound=2.65,
                             head_kwargs=HEAD_KW if head == "hetsngp" else {})
    if head == "hetsngp":  # a realistic precision (one pass of features), so the covariance is not I
        with torch.no_grad():
            model.head.update_precision(torch.relu(torch.randn(64, HIDDEN)))
    return model.eval()


def interleaved(fns: dict, repeats: int, warmup: int) -> dict[str, list[float]]:
    """Wall seconds per call, the callables run in turn (A, B, C, A, B, C, ...)."""
    times: dict[str, list[float]] = {k: [] for k in fns}
    with torch.inference_mode():
        for i in range(warmup + repeats):
            for name, f in fns.items():
                t0 = time.perf_counter()
                f()
                dt = time.perf_counter() - t0
                if i >= warmup:
                    times[name].append(dt)
    return times


def med_ms(t: list[float]) -> float:
    return statistics.median(t) * 1e3


def head_breakdown(het, soft, h: torch.Tensor, repeats: int) -> dict[str, float]:
    """Median ms of the heads and of each stage of HetSNGPHead.predict on h [1, m]."""
    gp = het.gp_layer
    with torch.inference_mode():
        phi = gp.features(h)
        q = het.predictive_inputs(h)
    noise = mc_noise(0, S, K, R)
    args = (q["mu"], q["gp_scale"], q["v"], q["diag_scale"])
    m, g, vt, dsc = q["mu"], q["gp_scale"][:, None, None], q["v"].transpose(1, 2), q["diag_scale"]
    sb = block_rows(S, K)

    def sampling():  # the utilities alone, as het_softmax_fast builds them (no exp / softmax)
        for j in range(0, S, sb):
            y = torch.addcmul(m[:, None, :], dsc[:, None, :], noise.diag[j:j + sb])
            y = y.baddbmm_(noise.factor[j:j + sb].expand(1, -1, -1), vt)
            torch.addcmul(y, noise.gp[j:j + sb], g)

    def old_eval_forward():  # the pre-issue-#13 evaluation forward, for comparison
        _, mu_, v_, diag_, _ = het.noise_parameters(h)
        u = het.sample_utilities(mu_, v_, diag_, S) / het.temperature  # fresh [S, B, K] noise
        log_ps = torch.log_softmax(u, -1)
        log_p = torch.logsumexp(log_ps, 0) - math.log(S)
        return log_p, -(log_ps.exp() * log_ps).sum(-1).mean(0), -(log_p.exp() * log_p).sum(-1)

    fns = {
        "softmax head": lambda: soft(h),
        "HetSNGP head (predict)": lambda: het.predict(h),
        "  RFF features + GP mean": lambda: gp(h),
        "  GP variance": lambda: gp.variance(phi),
        "  factor loadings V + diagonal d": lambda: (het.factor(h), het.diag(h)),
        "  MC sampling only: u_s = mu + V eps_R,s + ... (S = 1000)": sampling,
        "  MC joint samples -> softmax -> p_bar (S = 1000)": lambda: het_softmax_fast(*args, noise, 2),
        "  MC p_bar + decomposition grid -> entropies (S_f = 64 x S)": lambda: het_softmax_fast(*args, noise, SF),
        "ref: paper's plain joint estimator, p_bar only": lambda: het_softmax_plain(*args, noise, 2, probs_only=True),
        "ref: the pre-#13 HetSNGP evaluation forward, whole head (same layers; fresh [S, B, K] noise, log-softmax, joint-sample entropies)": old_eval_forward,
    }
    t = interleaved(fns, repeats, 5)
    out = {k: med_ms(v) for k, v in t.items()}
    t0 = time.perf_counter()
    mc_noise(12345, S, K, R)  # a new seed: drawn once, then cached
    out["noise draw for a new seed (once; cached)"] = (time.perf_counter() - t0) * 1e3
    return out


def count(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=60, help="timed batch-1 runs per model (>= 40)")
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    ap.add_argument("--batch", type=int, default=256, help="throughput batch size")
    ap.add_argument("--batch-repeats", type=int, default=5)
    ap.add_argument("--paper-repeats", type=int, default=5)
    ap.add_argument("--skip-paper", action="store_true")
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results" / "latency.md")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    load0 = os.getloadavg()[0]

    # 1. end to end, batch 1
    models = {h: build(h, "resnet18") for h in ("softmax", "hetsngp")}
    het, soft = models["hetsngp"].head, models["softmax"].head  # the heads at the paper's m, K, D, R
    n_het, n_factor, n_soft = count(het), count(het.factor), count(soft)
    weight_mb = 4 * (n_het - count(het.gp_layer.norm) + het.gp_layer.rff_weight.numel() + D * D) / 1e6
    image, state = torch.rand(1, 3, 96, 96), torch.randn(1, 3)
    t = interleaved({k: (lambda m=m: m(image, state)) for k, m in models.items()}, args.repeats, args.warmup)
    cov, shift = med_ms(t["softmax"]), med_ms(t["hetsngp"])
    print(f"batch 1: CoverNet {cov:.2f} ms, SHIFT {shift:.2f} ms, ratio {shift / cov:.3f}", flush=True)

    # 2. heads alone, on the trunk's features
    with torch.inference_mode():
        h = models["hetsngp"].features(image, state)
    heads = head_breakdown(het, soft, h, args.repeats)
    for k, v in heads.items():
        print(f"  {k}: {v:.3f} ms", flush=True)

    # 3. throughput
    xb, sb = torch.rand(args.batch, 3, 96, 96), torch.randn(args.batch, 3)
    tb = interleaved({k: (lambda m=m: m(xb, sb)) for k, m in models.items()}, args.batch_repeats, 1)
    thr = {k: args.batch / statistics.median(v) for k, v in tb.items()}
    print(f"batch {args.batch}: CoverNet {thr['softmax']:.1f}/s, SHIFT {thr['hetsngp']:.1f}/s", flush=True)
    del models, het, soft

    # 4. paper preset
    paper = None
    if not args.skip_paper:
        pm = {h: build(h, "resnet50") for h in ("softmax", "hetsngp")}
        xi, si = torch.rand(1, 3, 480, 480), torch.randn(1, 3)
        tp = interleaved({k: (lambda m=m: m(xi, si)) for k, m in pm.items()}, args.paper_repeats, 1)
        paper = (med_ms(tp["softmax"]), med_ms(tp["hetsngp"]))
        print(f"paper preset: CoverNet {paper[0]:.0f} ms, SHIFT {paper[1]:.0f} ms", flush=True)
        del pm
    load1 = os.getloadavg()[0]

    n_ref_factor = HIDDEN * K * K + K * K  # the reference's R = K = 415 factor layer
    overhead = heads["HetSNGP head (predict)"] - heads["softmax head"]
    lines = [
        "## Prediction latency: SHIFT (HetSNGP) vs CoverNet (softmax), CPU",
        "",
        f"`bench/latency.py`, {datetime.now(UTC):%Y-%m-%d %H:%M} UTC, {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} vCPUs shared with other jobs (load average {load0:.1f} before, {load1:.1f} after), "
        f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), inference mode, interleaved runs, medians. "
        f"Same trunk (backbone -> GAP ⊕ state -> 4096 SN layer), K = {K}. SHIFT = HetSNGP head, D = {D} RFF, "
        f"R = {R} factors, evaluation path `predict`: S = {S} MC samples for p_bar plus the S_f = {SF} x S "
        "decomposition grid, seeded noise shared by the batch; CoverNet = one linear layer.",
        "",
        "| measurement | CoverNet | SHIFT | ratio (target <= 1.10 at batch 1) |",
        "| --- | --- | --- | --- |",
        f"| ResNet-18, 96 px, batch 1 ({args.repeats} runs) | {cov:.2f} ms | {shift:.2f} ms | {shift / cov:.3f} |",
        f"| ResNet-18, 96 px, batch {args.batch} ({args.batch_repeats} runs) | {thr['softmax']:.1f} samples/s "
        f"| {thr['hetsngp']:.1f} samples/s | {thr['softmax'] / thr['hetsngp']:.3f} (time) |",
    ]
    if paper is not None:
        lines.append(f"| ResNet-50, 480 px, batch 1 ({args.paper_repeats} runs) | {paper[0]:.0f} ms | {paper[1]:.0f} ms "
                     f"| {paper[1] / paper[0]:.3f} |")
    lines += [
        "",
        f"Heads alone on the trunk's h [1, {HIDDEN}] ({args.repeats} runs, median ms; the indented rows are the "
        "stages of `HetSNGPHead.predict`, timed separately):",
        "",
        "| head / stage | ms |",
        "| --- | --- |",
        *[f"| {k.strip() if not k.startswith('  ') else '&nbsp;&nbsp;' + k.strip()} | {v:.3f} |" for k, v in heads.items()],
        "",
        f"Head overhead of SHIFT: {overhead:.2f} ms per prediction ({overhead / cov * 100:.0f} % of CoverNet's "
        f"end-to-end time). The GEMVs of the het head read {weight_mb:.0f} MB of float32 weights per batch-1 "
        f"prediction (factor loadings {4 * n_factor / 1e6:.0f} MB) against the softmax head's {4 * n_soft / 1e6:.1f} MB; "
        "at batch 1 they are memory-bound and are most of the overhead, the MC part is the rest.",
        "",
        f"Parameters at the paper preset (m = {HIDDEN}, K = {K}, D = {D}): HetSNGP head {n_het / 1e6:.2f} M "
        f"(target <= 30 M; factor loadings {n_factor / 1e6:.2f} M at R = {R}), softmax head {n_soft / 1e6:.2f} M; "
        f"the reference's full-rank factor layer (R = K = {K}) alone has {n_ref_factor / 1e6:.1f} M.",
        "",
    ]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines))
    print(args.out)


if __name__ == "__main__":
    main()
