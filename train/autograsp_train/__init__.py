"""autograsp_train: train the VTM-VAE policy (Shi et al., IEEE TNSRE 2025)
from LeRobot v3.0 demonstrations, export its decoder in autograsp's
checkpoint contract (shared/spec/MODEL.md) and run it in PyTorch."""

from .config import EncoderConfig, ModelConfig, TrainConfig, load_train_config
from .errors import UserError
from .model import VTMVAE, LatentEncoder, VTMDecoder, central_aware_scan

__all__ = [
    "EncoderConfig",
    "LatentEncoder",
    "ModelConfig",
    "TrainConfig",
    "UserError",
    "VTMDecoder",
    "VTMVAE",
    "central_aware_scan",
    "load_train_config",
]
__version__ = "0.1.0"
