"""Throughput and latency of the `paper` preset (ResNet-50, 480 px, HetSNGP, K = 415) on a GPU.

Runs `--steps` stage-2 training steps (forward, anchor NLL + prior penalty, backward, SGD with the
spectral-bound projection, AMP as the trainer uses it) on synthetic 480 px batches, then measures
the per-sample prediction latency of SHIFT (hetsngp, 1000 test MC samples) against CoverNet
(softmax head) as in the paper's runtime section (7.4 ms vs 5.6 ms on an RTX A5000), and appends
the numbers to `--out` (bench/results/gpu.md). Synthetic inputs are enough here: the cost does not
depend on the pixel values. `--dry-run` runs the same code on CPU with a tiny backbone and raster
(to check the script, not to time anything).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from model.api import Batch  # noqa: E402
from model.builders import build_model  # noqa: E402
from model.config import load_config  # noqa: E402
from model.losses import anchor_nll  # noqa: E402
from model.training.context import Context  # noqa: E402

K, T = 415, 12


def synthetic_batch(n: int, px: int, device: torch.device) -> Batch:
    g = torch.Generator().manual_seed(0)
    return Batch(image=torch.rand(n, 3, px, px, generator=g), state=torch.randn(n, 3, generator=g),
                 future=torch.randn(n, T, 2, generator=g), gt_class=torch.randint(0, K, (n,), generator=g),
                 rule_labels=torch.ones(n, 0, K, dtype=torch.bool), sample_idx=torch.arange(n),
                 city_is_boston=torch.ones(n, dtype=torch.bool)).to(device)


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def train_throughput(cfg, ctx: Context, steps: int, px: int) -> dict[str, float]:
    from model.priors import Prior, PriorPenalty

    model = build_model(cfg, K).to(ctx.device).train()
    bs = cfg.batch_size("stage2")
    batch = synthetic_batch(bs, px, ctx.device)
    with torch.no_grad(), ctx.autocast():
        model(batch, task="multiclass")  # one pass fills the GP precision the prior needs
    prior = Prior.from_model(model, tasks=["bench"])
    penalty = PriorPenalty(prior, n_train=32186, lambda_gp=cfg.stage2.lambda_gp,
                           lambda_nn=cfg.stage2.lambda_nn).to(ctx.device)
    opt = torch.optim.SGD(model.parameters(), lr=1e-4, momentum=cfg.stage2.momentum)
    model.attach_optimizer(opt)
    scaler = torch.amp.GradScaler(enabled=ctx.amp_dtype == torch.float16)
    warm = min(5, max(1, steps // 10))
    if ctx.device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(ctx.device)
    t0 = None
    for i in range(steps + warm):
        if i == warm:
            sync(ctx.device)
            t0 = time.perf_counter()
        with ctx.autocast():
            out = model(batch, task="multiclass")
            loss = anchor_nll(out.logits.float(), batch.gt_class) + penalty(model)
        opt.zero_grad(set_to_none=True)
        scaler.scale(loss).backward()
        scaler.step(opt)
        scaler.update()
    sync(ctx.device)
    dt = time.perf_counter() - t0
    peak = torch.cuda.max_memory_allocated(ctx.device) / 2**30 if ctx.device.type == "cuda" else float("nan")
    return {"batch_size": bs, "steps": steps, "steps_per_s": steps / dt, "samples_per_s": steps * bs / dt,
            "peak_mem_gib": peak, "final_loss": float(loss.detach())}


@torch.no_grad()
def latency(cfg, ctx: Context, model_name: str, px: int, repeats: int) -> float:
    cfg.model.name = model_name
    model = build_model(cfg, K).to(ctx.device).eval()
    if model.head.gp is not None:
        model.head.gp.reset_precision()  # a valid (ridge) precision for the covariance
    one = synthetic_batch(1, px, ctx.device)
    times = []
    for i in range(repeats + 10):
        sync(ctx.device)
        t0 = time.perf_counter()
        with ctx.autocast():
            model(one, task="multiclass")
        sync(ctx.device)
        if i >= 10:
            times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--latency-repeats", type=int, default=100)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "gpu.md")
    ap.add_argument("--dry-run", action="store_true", help="CPU, tiny backbone and raster")
    args = ap.parse_args()

    sets = ["model.name=shift"]
    px = 480
    if args.dry_run:
        sets += ["run.device=cpu", "model.backbone=tiny", "model.hidden_dim=32", "model.rff_dim=64",
                 "model.train_mc_samples=8", "model.test_mc_samples=16", "stage2.batch_size=4"]
        px = 64
    cfg = load_config("paper", sets)
    ctx = Context.create(cfg)
    if not args.dry_run and ctx.device.type != "cuda":
        raise SystemExit("no CUDA device visible; use --dry-run to check the script on CPU")
    torch.manual_seed(0)
    tr = train_throughput(cfg, ctx, args.steps, px)
    lat_shift = latency(cfg, ctx, "shift", px, args.latency_repeats)
    lat_cover = latency(cfg, ctx, "covernet", px, args.latency_repeats)
    dev = torch.cuda.get_device_name(ctx.device) if ctx.device.type == "cuda" else "CPU (dry run)"
    amp = str(ctx.amp_dtype).replace("torch.", "") if ctx.amp_dtype else "off"
    lines = [
        f"## paper preset on {dev} — {datetime.now(UTC):%Y-%m-%d %H:%M UTC}",
        "",
        f"backbone `{cfg.model.backbone}`, {px} px, hidden {cfg.model.hidden_dim}, RFF {cfg.model.rff_dim}, "
        f"R = {cfg.model.num_factors}, K = {K}, train MC {cfg.model.train_mc_samples}, test MC "
        f"{cfg.model.test_mc_samples}, AMP {amp}, torch {torch.__version__}.",
        "",
        "| measure | value |",
        "|---|---|",
        f"| stage-2 training, batch {tr['batch_size']} | {tr['steps_per_s']:.2f} steps/s = "
        f"{tr['samples_per_s']:.1f} samples/s over {tr['steps']} steps |",
        f"| peak GPU memory (training) | {tr['peak_mem_gib']:.2f} GiB |",
        f"| latency SHIFT (hetsngp), 1 sample | {lat_shift:.2f} ms |",
        f"| latency CoverNet (softmax), 1 sample | {lat_cover:.2f} ms |",
        f"| ratio SHIFT / CoverNet (same run) | {lat_shift / lat_cover:.2f} (paper: 7.4/5.6 = 1.32) |",
        "",
    ]
    text = "\n".join(lines)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with args.out.open("a") as f:
        f.write(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
