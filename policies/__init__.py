"""Training side of swarm-bridge: AC-MASAC, its ablations and baselines, evaluation and ONNX export.

The only package that imports torch (install the `train` extra)."""
