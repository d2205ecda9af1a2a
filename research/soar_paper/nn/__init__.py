"""The SOAR network in torch: LoSWAtt, SoarNet, checkpoints and the torch predictor."""

from soar_paper.nn.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from soar_paper.nn.config import CPU, PAPER, ModelConfig, named_config
from soar_paper.nn.model import SoarNet

__all__ = [
    "CPU",
    "PAPER",
    "Checkpoint",
    "ModelConfig",
    "SoarNet",
    "load_checkpoint",
    "named_config",
    "save_checkpoint",
]
