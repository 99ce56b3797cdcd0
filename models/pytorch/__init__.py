"""VADv2 in PyTorch: vocabulary, planning tokens, scene encoder, cascaded decoder, losses, training
and the simulator data. Imports only the contract (`vadv2.contract`) of ours."""
