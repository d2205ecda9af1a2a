"""SOAR: regression-based LiDAR relocalization for UAVs.

Subpackages: ``geometry`` (numpy preprocessing), ``pose`` (RANSAC and confidence),
``data`` (simulator and readers), ``nn`` (the torch network). Only ``nn`` and the training
modules import torch.
"""

__version__ = "0.1.0"
