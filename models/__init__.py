"""VADv2 in PyTorch: vocabulary, planning tokens, scene encoder, cascaded decoder, losses.

Deliberately re-exports nothing: `vadv2.models.features` is numpy-only and is imported by the
torch-free service, so importing this package must not import torch.
"""
