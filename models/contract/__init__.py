"""The contract every side shares, torch-free: the model config, the feature spec, the conflict
geometry and the export manifest. It imports nothing else of ours, so the service, the exporter,
the PyTorch model and evaluation can all depend on it without depending on each other."""
