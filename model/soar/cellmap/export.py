"""Export a cell head to ONNX: descriptors (M, D) -> xyz (M, K, 3), prob (M, K).

Dense tensor maths only (MLP, softmax, TopK, Gather); the discrete work (levelling,
voxels, neighbour binning) stays in ``soar.geometry``. The point count is dynamic.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from soar.cellmap.head import CellHead
from soar.pipeline import INPUT, OUTPUTS

OPSET = 17


def export_head(head: CellHead, path: Path) -> Path:
    head = head.eval()
    dim = int(head.feat_mean.shape[0])
    example = torch.rand(64, dim)
    with torch.no_grad():
        torch.onnx.export(
            head,
            (example,),
            str(path),
            input_names=[INPUT],
            output_names=list(OUTPUTS),
            dynamic_axes={INPUT: {0: "anchors"}, OUTPUTS[0]: {0: "anchors"}, OUTPUTS[1]: {0: "anchors"}},
            opset_version=OPSET,
            dynamo=False,
        )
    return Path(path)


def parity(head: CellHead, path: Path, features: np.ndarray) -> dict[str, float]:
    """Differences between torch and onnxruntime on real descriptors.

    ``rows_equal`` is the share of anchors whose candidates agree within 1 mm (a near tie of two
    cells' probabilities may order them differently); ``xyz_max_abs_m`` is over those rows.
    """
    import onnxruntime as ort

    x = np.ascontiguousarray(features, dtype=np.float32)
    with torch.no_grad():
        ref_xyz, ref_p = (t.numpy() for t in head(torch.from_numpy(x)))
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got_xyz, got_p = sess.run(list(OUTPUTS), {INPUT: x})
    diff = np.abs(ref_xyz - got_xyz).max(axis=(1, 2))
    equal = diff < 1e-3
    return {
        "xyz_max_abs_m": float(diff[equal].max()) if equal.any() else float("nan"),
        "prob_max_abs": float(np.abs(ref_p - got_p)[equal].max()) if equal.any() else float("nan"),
        "rows_equal": float(equal.mean()),
    }
