"""autograsp_train: train the VTM-VAE policy (Shi et al., IEEE TNSRE 2025)
from LeRobot v3.0 demonstrations, export its decoder in autograsp's
checkpoint contract (shared/spec/MODEL.md) and run it in PyTorch.

Modules: `model` (VTMDecoder, LatentEncoder, VTMVAE), `checkpoint` (the
contract), `data` (LeRobot v3.0 reader), `train` (fit), `cli`.
"""

__version__ = "0.1.0"
