"""Settings that make a whole two-stage run take about a second on one CPU core."""

TINY = [
    "model.backbone=tiny", "model.hidden_dim=16", "model.rff_dim=32", "model.num_factors=2",
    "model.train_mc_samples=4", "model.test_mc_samples=8", "data.batch_size=8",
    "data.eval_batch_size=16", "stage1.epochs=1", "stage2.epochs=2", "run.progress=false",
    "eval.n_qualitative=1", "run.threads=1",
]


def train_tiny_shift(artifacts, run_dir, *extra: str, preset: str = "cpu-small"):
    """A tiny SHIFT run (HetSNGP head, one stage-2 epoch, no figures) trained into ``run_dir``
    with the post-hoc temperature unless ``extra`` overrides it; returns ``run_dir``."""
    from model.config import load_config
    from model.train import run_full

    cfg = load_config(preset, [*TINY, f"data.artifacts={artifacts}", "model.name=shift", "stage2.epochs=1",
                               "eval.n_qualitative=0", "eval.calibrate=temperature", *extra])
    run_full(cfg, run_dir)
    return run_dir
