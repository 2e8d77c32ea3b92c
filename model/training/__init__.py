"""Two-stage training of the anchor classifiers (paper Sec. III-C/D, implementation appendix).

Stage 1 (:mod:`model.training.stage1`) learns the rule prior: which anchors comply with the
traffic rules, a multi-label task (unified: one task on the AND of the rule sets; chained: one
task per set, each regularised by the previous one's posterior). Its final posterior
(β̃, Σ̃⁻¹, θ̃_NN) is the ``model.priors.Prior``. Stage 2 (:mod:`model.training.stage2`) learns the
posterior on the ground-truth anchors, regularised by (and by default initialised from) that
prior; models without a prior skip stage 1 (:mod:`model.training.full`).

The modules, in the order a run uses them:

- :mod:`~model.training.checks`: the input checks (ranges, training-set size, --out);
- :mod:`~model.training.context`: device, process group, AMP, artifacts, datasets, loaders;
- ``model.builders``: the network, optimiser and prior penalty of a config;
- :mod:`~model.training.identity`: run identity (what a run's outputs depend on) and run.json;
- :mod:`~model.training.tasks`: what a stage optimises and monitors (``StageTask``);
- :mod:`~model.training.loop`: one stage's epochs (``fit``): checkpoints, early stopping,
  resume, DDP, progress, TensorBoard curves; ``model.checkpoint`` reads checkpoints back;
- :mod:`~model.training.stage1`, :mod:`~model.training.stage2`, :mod:`~model.training.full`.

``model.train`` (the older import path) re-exports the names it had before the split (its
``__all__``), not every public name of these modules.
"""
