"""Preprocessing shared by training, evaluation and serving: numpy only, never torch."""

from soar.geometry.config import ORDER_NAMES, GeometryConfig
from soar.geometry.correspondences import Correspondences
from soar.geometry.curves import hilbert_encode, morton_encode, order_code, sort_order
from soar.geometry.preprocess import FrameGeometry, input_names, load_cached, preprocess
from soar.geometry.windows import window_mask, window_tokens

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
