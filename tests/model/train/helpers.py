"""Settings that make a whole two-stage run take about a second on one CPU core."""

TINY = [
    "model.backbone=tiny", "model.hidden_dim=16", "model.rff_dim=32", "model.num_factors=2",
    "model.train_mc_samples=4", "model.test_mc_samples=8", "data.batch_size=8",
    "data.eval_batch_size=16", "stage1.epochs=1", "stage2.epochs=2", "run.progress=false",
    "eval.n_qualitative=1", "run.threads=1",
]
