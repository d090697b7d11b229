"""Training: CQL policies and ensembles (``cql``), the latent flow (``flow``) and the LDM (``ldm``).

Entry points, each writing a checkpoint, ``metrics.parquet`` and ``train.rrd`` into its run
directory and returning a summary with ``summary()``:

- ``crowdlens.train.cql.train_policy`` / ``train_ensemble`` → ``policy.safetensors`` / ``ensemble.safetensors``
- ``crowdlens.train.flow.train_flow`` (on a policy checkpoint) → ``flow.safetensors``
- ``crowdlens.train.ldm.train_ldm`` (on a policy and its flow) → ``ldm.safetensors``

Loaders: ``cql.load_policy``, ``cql.load_ensemble``, ``flow.load_flow``, ``ldm.load_ldm``. Configs live
in ``crowdlens.train.config``. The package import is kept light: submodules import torch.
"""
