"""Evaluation on top of everything: open-loop metrics and calibration (`vadv2-eval`), the closed
loop, and the recovery data that needs a planner in the loop (`vadv2-data --driver vadv2|dart`).
It may import the contract, the PyTorch model, the service and the SDK; nothing imports it."""
