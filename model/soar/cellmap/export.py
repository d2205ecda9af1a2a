"""Export a cell head to ONNX: descriptors (M, D) -> xyz (M, K, 3), prob (M, K).

Dense tensor maths only (MLP, softmax, TopK, Gather); the discrete work (levelling,
voxels, neighbour binning) stays in ``soar.geometry``. The point count is dynamic.

Weights are stored as float16 and computed in float32: the weight matrices (which grow with
the number of cells and make most of a package) are rounded to float16 in torch before the
export, so the graph holds them exactly at half the bytes, each behind a Cast that
onnxruntime folds once at load (the compute and the speed stay float32). Parity is then
checked against the rounded torch head; what the rounding costs is measured by the build's
evaluation like any other map change. Buffers (feature statistics, cell centres in metres)
stay float32: only tensors that float16 holds exactly are converted.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import torch
from onnx import TensorProto, helper, numpy_helper

from soar.cellmap.head import CellHead
from soar.pipeline import INPUT, OUTPUTS

OPSET = 17
# Tensors smaller than this stay float32: the saving is nil and a Cast node each is not.
HALF_MIN_ELEMENTS = 1024


def round_weights_half(head: CellHead) -> None:
    """Round the head's weight matrices (2-D parameters) to float16 precision, in place."""
    with torch.no_grad():
        for param in head.parameters():
            if param.dim() == 2:
                param.copy_(param.to(torch.float16).to(torch.float32))


def store_half(path: Path) -> int:
    """Store each large float32 initializer that float16 holds exactly as float16 behind a Cast.

    Content-based and lossless: a tensor that is not exactly representable (cell centres, feature
    statistics) is left as it is. Returns the number of tensors converted.
    """
    model = onnx.load(str(path))
    graph = model.graph
    converted = 0
    for init in list(graph.initializer):
        if init.data_type != TensorProto.FLOAT or int(np.prod(init.dims)) < HALF_MIN_ELEMENTS:
            continue
        arr = numpy_helper.to_array(init)
        half = arr.astype(np.float16)
        if not np.array_equal(half.astype(np.float32), arr):
            continue
        stored = numpy_helper.from_array(half, f"{init.name}.float16")
        graph.initializer.remove(init)
        graph.initializer.append(stored)
        cast = helper.make_node("Cast", [stored.name], [init.name], to=TensorProto.FLOAT)
        graph.node.insert(0, cast)
        converted += 1
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return converted


def export_head(head: CellHead, path: Path, *, half_weights: bool = True) -> Path:
    """The head as an ONNX graph at ``path``; ``half_weights``: weights stored as float16."""
    head = head.eval()
    if half_weights:
        round_weights_half(head)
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
    if half_weights:
        store_half(Path(path))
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
