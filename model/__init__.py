"""SHIFT's model package: HetSNGP training and evaluation on `shift-label build` artifacts.

The Python entry point is :func:`load_predictor` (model/predictor.py); it is imported on first use,
so ``import model`` and ``import model.config`` do not import torch (the heads, and with them
torch, are imported on the first config made or model looked up; ``shift-train`` imports them
at start-up, with Ctrl-C held).
"""

__all__ = ["load_predictor"]


def __getattr__(name: str):
    if name == "load_predictor":
        from model.predictor import load_predictor

        return load_predictor
    raise AttributeError(f"module 'model' has no attribute {name!r}")
