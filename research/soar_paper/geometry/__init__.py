"""The network's token geometry: voxel levels, serialization orders, windows (numpy only)."""

from soar_paper.geometry.config import ORDER_NAMES, GeometryConfig
from soar_paper.geometry.correspondences import Correspondences
from soar_paper.geometry.curves import hilbert_encode, morton_encode, order_code, sort_order
from soar_paper.geometry.preprocess import FrameGeometry, input_names, load_cached, preprocess
from soar_paper.geometry.windows import window_mask, window_tokens

__all__ = [
    "ORDER_NAMES",
    "Correspondences",
    "FrameGeometry",
    "GeometryConfig",
    "hilbert_encode",
    "input_names",
    "load_cached",
    "morton_encode",
    "order_code",
    "preprocess",
    "sort_order",
    "window_mask",
    "window_tokens",
]
