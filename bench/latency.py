"""Batch-1 prediction latency: SHIFT (HetSNGP head) vs CoverNet (softmax head), same backbone.

Both models are the same ``AnchorClassifier`` trunk (backbone -> GAP ⊕ state -> 4096 SN hidden
layer) and differ only in the head, so the ratio isolates the head's cost. SHIFT predicts with
its evaluation path: GP variance from the cached Laplace covariance, edward2 variance mixing,
``test_mc_samples`` (1000) fresh MC samples of the K = 415 utilities. Measurements are
interleaved (A, B, A, B, ...) so that load on a shared machine hits both alike; the median is
reported. Also: the parameter count of the het head at the paper preset (target <= 30 M) next
to the reference's full-rank head (R = K = 415).

    python bench/latency.py                      # cpu preset + paper preset (few runs), CPU
    python bench/latency.py --presets cpu --repeats 50

Writes bench/results/latency.md (assembled into bench/RESULTS.md by bench/run_all.py).
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from model.heads import build_head  # noqa: E402
from model.network import AnchorClassifier  # noqa: E402

K, D, HIDDEN, R = 415, 1024, 4096, 10
PRESETS = {
    # name: (backbone, raster px, default timed repeats)
    "cpu": ("resnet18", 96, 30),
    "paper": ("resnet50", 480, 5),
}


def build(head: str, backbone: str, device: torch.device) -> AnchorClassifier:
    torch.manual_seed(0)
    kw = {"num_features": D, "num_factors": R, "test_mc_samples": 1000, "temperature": 1.25} if head == "hetsngp" else {}
    model = AnchorClassifier(backbone, hidden_dim=HIDDEN, head=head, num_classes=K, sn_bound=2.65, head_kwargs=kw)
    model.to(device)
    if head == "hetsngp":  # a realistic precision (one pass of features), so the covariance is not I
        model.train()
        with torch.no_grad():
            model.head.update_precision(torch.relu(torch.randn(64, HIDDEN, device=device)))
    return model.eval()


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_pair(models: dict[str, torch.nn.Module], inputs, repeats: int, warmup: int, device) -> dict[str, list[float]]:
    times: dict[str, list[float]] = {k: [] for k in models}
    with torch.inference_mode():
        for i in range(warmup + repeats):
            for name, m in models.items():  # interleaved
                sync(device)
                t0 = time.perf_counter()
                m(*inputs)
                sync(device)
                if i >= warmup:
                    times[name].append(time.perf_counter() - t0)
    return times


def head_only(device, repeats: int) -> dict[str, float]:
    """Latency of the heads alone on one h [1, 4096]: the absolute overhead of SHIFT."""
    torch.manual_seed(0)
    heads = {
        "softmax": build_head("softmax", HIDDEN, K),
        "hetsngp": build_head("hetsngp", HIDDEN, K, num_features=D, num_factors=R, test_mc_samples=1000),
    }
    for h in heads.values():
        h.to(device).eval()
    h = torch.relu(torch.randn(1, HIDDEN, device=device))
    t = time_pair(heads, (h,), repeats, 5, device)
    return {k: statistics.median(v) * 1e3 for k, v in t.items()}


def count(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presets", default="cpu,paper", help="comma list of: " + ", ".join(PRESETS))
    ap.add_argument("--repeats", type=int, default=0, help="timed runs per model (0: the preset's default)")
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: leave torch's default)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results" / "latency.md")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)

    heads_ms = head_only(device, 50)
    overhead = heads_ms["hetsngp"] - heads_ms["softmax"]
    rows = []
    for name in args.presets.split(","):
        backbone, px, default_reps = PRESETS[name]
        reps = args.repeats or default_reps
        models = {h: build(h, backbone, device) for h in ("softmax", "hetsngp")}
        image = torch.rand(1, 3, px, px, device=device)
        state = torch.randn(1, 3, device=device)
        t = time_pair(models, (image, state), reps, args.warmup, device)
        cov = statistics.median(t["softmax"]) * 1e3
        shift = statistics.median(t["hetsngp"]) * 1e3
        rows.append((name, backbone, px, reps, cov, shift, shift / cov))
        print(f"{name}: CoverNet {cov:.1f} ms, SHIFT {shift:.1f} ms, ratio {shift / cov:.3f}", flush=True)
        del models

    het = build_head("hetsngp", HIDDEN, K, num_features=D, num_factors=R)
    n_het = count(het)
    n_factor = count(het.factor)
    n_ref_factor = HIDDEN * K * K + K * K  # the reference's R = K = 415 factor layer
    n_soft = count(build_head("softmax", HIDDEN, K))

    lines = [
        "## Prediction latency: SHIFT (HetSNGP) vs CoverNet (softmax), batch 1",
        "",
        f"`bench/latency.py`, {datetime.now(UTC):%Y-%m-%d %H:%M} UTC, device `{device}` "
        f"({platform.processor() or platform.machine()}, torch {torch.__version__}, {torch.get_num_threads()} threads), "
        "inference mode, interleaved runs, median. Same trunk (backbone -> GAP ⊕ state -> 4096 SN layer), "
        f"K = {K}; SHIFT = HetSNGP head, D = {D} RFF, R = {R} factors, 1000 test MC samples, GP variance from the "
        "cached Laplace covariance; CoverNet = one linear layer.",
        "",
        "| preset | backbone | raster | timed runs | CoverNet ms | SHIFT ms | ratio (target <= 1.10) "
        "| ratio implied by the head-only overhead |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, backbone, px, reps, cov, shift, ratio in rows:
        lines.append(f"| {name} | {backbone} | {px} px | {reps} | {cov:.1f} | {shift:.1f} | {ratio:.3f} "
                     f"| {(cov + overhead) / cov:.3f} |")
    lines += [
        "",
        f"Heads alone on one h (50 runs, median): softmax {heads_ms['softmax']:.2f} ms, "
        f"HetSNGP {heads_ms['hetsngp']:.2f} ms (absolute overhead of SHIFT "
        f"{heads_ms['hetsngp'] - heads_ms['softmax']:.2f} ms per prediction on this device).",
        "Paper (RTX A5000 GPU): 7.4 ms vs 5.6 ms, ratio 1.32. On a shared machine the end-to-end ratio of a "
        "few runs carries the load noise (it can even fall below 1); the last column adds the separately "
        "measured head overhead to CoverNet's time and is the steadier estimate.",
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
