"""World cells, the cell head's training and its ONNX export (parity with torch)."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from soar.cellmap.cells import CellGrid  # noqa: E402
from soar.cellmap.head import CellHead, HeadConfig, HeadTraining, topk_hit_rate, train_head  # noqa: E402

# --- cells ------------------------------------------------------------------------------------


def test_cell_grid_fit_classify_offsets_round_trip() -> None:
    rng = np.random.default_rng(0)
    xyz = np.column_stack([rng.uniform(-60, 60, 3000), rng.uniform(-30, 90, 3000), rng.uniform(-5, 25, 3000)])
    grid = CellGrid.fit(xyz, 12.0)
    classes = grid.classify(xyz)
    assert (classes >= 0).all() and classes.max() == grid.num_classes - 1
    assert grid.num_classes == len(np.unique(classes)) == (grid.lookup >= 0).sum()
    off = grid.offsets(xyz, classes)
    np.testing.assert_allclose(grid.ref[classes] + off * grid.size, xyz, atol=1e-9)
    # The reference is the cell's centre in the plane: offsets stay within half a cell.
    assert np.abs(off[:, :2]).max() <= 0.5 + 1e-9
    # ... and its anchors' mean height.
    for c in (0, grid.num_classes // 2):
        np.testing.assert_allclose(grid.ref[c, 2], xyz[classes == c, 2].mean())


def test_cell_grid_leaves_empty_cells_and_the_outside_unclassified() -> None:
    xyz = np.array([[0.0, 0.0, 1.0], [1.0, 1.0, 3.0], [25.0, 0.0, 0.0], [0.0, 37.0, 2.0]])
    grid = CellGrid.fit(xyz, 10.0)
    assert grid.num_classes == 3  # (0, 0) twice, (2, 0) and (0, 3); the cells between are no classes
    classes = grid.classify(xyz)
    assert classes[0] == classes[1] and len(set(classes.tolist())) == 3
    np.testing.assert_allclose(grid.ref[classes[0], 2], 2.0)
    outside = np.array([[12.0, 12.0, 0.0], [-50.0, 0.0, 0.0], [0.0, 500.0, 0.0]])
    assert (grid.classify(outside) == -1).all()
    sparse = CellGrid.fit(xyz, 10.0, min_count=2)
    assert sparse.num_classes == 1


# --- training -------------------------------------------------------------------------------------


def _separable_rows(cells: int = 16, per_cell: int = 60, dim: int = 40, seed: int = 0):
    """Descriptors that tell their cell apart (a prototype per cell + noise), with world positions."""
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(cells)))
    centres = np.array([[12.0 * (c % side) + 6, 12.0 * (c // side) + 6] for c in range(cells)])
    proto = rng.normal(0, 1, (cells, dim))
    label = np.repeat(np.arange(cells), per_cell)
    feats = (proto[label] + rng.normal(0, 0.6, (len(label), dim))).astype(np.float32)
    xy = centres[label] + rng.uniform(-5.5, 5.5, (len(label), 2))
    xyz = np.column_stack([xy, rng.normal(0, 2, len(label))])
    return feats, xyz


def _trained_head(feats: np.ndarray, xyz: np.ndarray, top_k: int = 3):
    grid = CellGrid.fit(xyz, 12.0)
    classes = grid.classify(xyz)
    offsets = grid.offsets(xyz, classes)
    mean, std = feats.mean(axis=0), feats.std(axis=0) + 1e-3
    cfg = HeadConfig(width=32, layers=2, top_k=top_k)
    torch.manual_seed(0)
    head = CellHead(feats.shape[1], grid.num_classes, grid.ref, grid.size, mean, std, cfg)
    opts = HeadTraining(steps=70, batch=128, warmup=10, threads=2)
    log = train_head(feats, classes, offsets, head, opts, progress=False)
    return head, grid, classes, log


@pytest.fixture(scope="module")
def trained():
    feats, xyz = _separable_rows()
    head, grid, classes, log = _trained_head(feats, xyz)
    return feats, xyz, head, grid, classes, log


def test_train_head_beats_chance_clearly(trained) -> None:
    feats, _, head, grid, classes, log = trained
    assert log["steps"] >= 50 and log["rows"] == len(feats)
    assert np.isfinite(log["final_ce"]) and np.isfinite(log["final_offset_l1"])
    # Rows it has not seen: the same places under another noise draw.
    noisy = feats + np.random.default_rng(1).normal(0, 0.3, feats.shape).astype(np.float32)
    hit = topk_hit_rate(head, noisy, classes)
    chance = head.cfg.top_k / grid.num_classes  # 3 / 16
    assert set(hit) == {"top1", "top3"}
    # Measured: top-1 0.98, top-3 0.99.
    assert hit["top3"] > 0.9 > 4 * chance, hit
    assert hit["top1"] > 0.7, hit


def test_trained_head_offsets_land_inside_the_right_cell(trained) -> None:
    feats, xyz, head, grid, classes, _ = trained
    with torch.no_grad():
        got, prob = (t.numpy() for t in head(torch.from_numpy(feats[:500])))
    assert got.shape == (500, 3, 3) and prob.shape == (500, 3)
    assert (np.diff(prob, axis=1) <= 1e-7).all()  # top-k in order
    right = grid.classify(got[:, 0].astype(np.float64)) == classes[:500]
    assert right.mean() > 0.8
    # Where the top cell is right, the offset brings the hypothesis within a few metres.
    err = np.linalg.norm(got[right, 0, :2] - xyz[:500][right, :2], axis=1)
    assert np.median(err) < 5.0


def _fresh_head(feats, xyz, cfg: HeadConfig, seed: int = 0):
    grid = CellGrid.fit(xyz, 12.0)
    classes = grid.classify(xyz)
    torch.manual_seed(seed)
    head = CellHead(
        feats.shape[1], grid.num_classes, grid.ref, grid.size, feats.mean(0), feats.std(0) + 1e-3, cfg
    )
    return head, classes, grid.offsets(xyz, classes)


@pytest.mark.parametrize("cfg", [HeadConfig(width=32, layers=2), HeadConfig(width=32, layers=2, cell_dim=8)])
def test_training_by_steps_is_reproducible_and_seeded(cfg: HeadConfig) -> None:
    feats, xyz = _separable_rows(seed=3)
    opts = HeadTraining(steps=30, batch=64, warmup=5, threads=2, seed=7, sampled_cells=5)
    weights = []
    for seed in (7, 7, 8):
        head, classes, offsets = _fresh_head(feats, xyz, cfg, seed=seed)
        log = train_head(
            feats, classes, offsets, head, HeadTraining(**{**opts.to_dict(), "seed": seed}), progress=False
        )
        assert log["steps"] == 30 and not log["cut_short"] and log["seed"] == seed
        weights.append({k: v.detach().clone() for k, v in head.state_dict().items()})
    for key, value in weights[0].items():
        torch.testing.assert_close(
            weights[1][key], value, rtol=1e-6, atol=1e-7
        )  # the same seed: the same head
    moved = [
        key for key, value in weights[0].items() if not torch.allclose(weights[2][key], value, atol=1e-4)
    ]
    assert moved  # another seed: another head


def test_the_thread_count_is_restored_after_training() -> None:
    feats, xyz = _separable_rows(cells=4, per_cell=20)
    head, classes, offsets = _fresh_head(feats, xyz, HeadConfig(width=16, layers=1))
    before = torch.get_num_threads()
    train_head(
        feats, classes, offsets, head, HeadTraining(steps=3, batch=16, warmup=1, threads=1), progress=False
    )
    assert torch.get_num_threads() == before and not torch.are_deterministic_algorithms_enabled()


def test_the_time_cap_cuts_training_short_and_says_so() -> None:
    feats, xyz = _separable_rows(cells=4, per_cell=20)
    head, classes, offsets = _fresh_head(feats, xyz, HeadConfig(width=16, layers=1))
    # 0.12 s of a day's steps. How many steps fit in it depends on the machine's load (under a
    # loaded run none may): only the cut and its record are asserted.
    opts = HeadTraining(steps=10**7, max_minutes=2e-3, batch=16, warmup=1)
    with pytest.warns(RuntimeWarning, match="cap"):
        log = train_head(feats, classes, offsets, head, opts, progress=False)
    assert log["cut_short"] and 0 <= log["steps"] < log["steps_planned"] == 10**7
    assert log["seconds"] >= 0.12
    with pytest.raises(ValueError, match="steps"):
        train_head(feats, classes, offsets, head, HeadTraining(steps=-1), progress=False)


def test_sampled_softmax_on_cell_codes_learns_like_the_full_one() -> None:
    feats, xyz = _separable_rows(cells=36, per_cell=40, seed=4)
    cfg = HeadConfig(width=32, layers=2, cell_dim=16)
    head, classes, offsets = _fresh_head(feats, xyz, cfg)
    # 8 of 36 cells drawn per step besides the batch's own. Measured: top-1 0.94, top-3 0.99
    # (every cell each step: 0.99 / 1.00 with width-wide rows).
    log = train_head(
        feats,
        classes,
        offsets,
        head,
        HeadTraining(steps=150, batch=128, warmup=10, sampled_cells=8),
        progress=False,
    )
    assert log["sampled_cells"] == 8
    noisy = feats + np.random.default_rng(1).normal(0, 0.3, feats.shape).astype(np.float32)
    hit = topk_hit_rate(head, noisy, classes)
    assert hit["top3"] > 0.95 and hit["top1"] > 0.85, hit
    # Per cell: one code of 16 and a bias, not a classifier row and an embedding of the width.
    per_cell = (
        sum(p.numel() for n, p in head.named_parameters() if n in ("codes", "code_bias")) / head.num_cells
    )
    assert per_cell == 17


def test_untrained_head_is_near_chance() -> None:
    feats, xyz = _separable_rows(seed=2)
    grid = CellGrid.fit(xyz, 12.0)
    classes = grid.classify(xyz)
    torch.manual_seed(0)
    head = CellHead(
        feats.shape[1], grid.num_classes, grid.ref, grid.size, 0.0, 1.0, HeadConfig(width=64, layers=2)
    )
    assert topk_hit_rate(head, feats, classes)["top3"] < 0.4


# --- export ---------------------------------------------------------------------------------------


def test_export_matches_torch_in_onnxruntime(trained, tmp_path) -> None:
    pytest.importorskip("onnxruntime")
    import onnxruntime as ort

    from soar.cellmap.export import export_head, parity
    from soar.pipeline import INPUT, OUTPUTS

    feats, _, head, _, _, _ = trained
    path = export_head(head, tmp_path / "model.onnx")
    par = parity(head, path, feats)
    assert par["rows_equal"] >= 0.99, par
    assert par["xyz_max_abs_m"] <= 1e-4 and par["prob_max_abs"] <= 1e-4, par
    # The anchor count is dynamic: one row, an odd count, many.
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_inputs()] == [INPUT]
    for m in (1, 37, 2000):
        x = np.ascontiguousarray(np.resize(feats, (m, feats.shape[1])))
        xyz, prob = sess.run(list(OUTPUTS), {INPUT: x})
        assert xyz.shape == (m, 3, 3) and prob.shape == (m, 3)
        assert xyz.dtype == np.float32 and np.isfinite(xyz).all()


def test_export_stores_weights_as_float16_losslessly(trained, tmp_path) -> None:
    pytest.importorskip("onnxruntime")
    import copy

    import onnx
    from onnx import TensorProto

    from soar.cellmap.export import export_head, parity

    feats, _, head, _, _, _ = trained
    full = export_head(copy.deepcopy(head), tmp_path / "full.onnx", half_weights=False)
    rounded = copy.deepcopy(head)
    half = export_head(rounded, tmp_path / "half.onnx")
    types = {i.name: i.data_type for i in onnx.load(str(half)).graph.initializer}
    assert types["feat_mean"] == TensorProto.FLOAT  # not exactly representable: kept
    assert any(t == TensorProto.FLOAT16 for t in types.values()), types
    assert half.stat().st_size < 0.8 * full.stat().st_size  # a tiny head: biases and buffers weigh more
    # The graph computes exactly what the rounded torch head computes ...
    par = parity(rounded, half, feats)
    assert par["rows_equal"] >= 0.99 and par["xyz_max_abs_m"] <= 1e-4, par
    # ... and the rounding moves the unrounded head's answers by far less than a centimetre.
    off = parity(head, half, feats)
    assert off["rows_equal"] >= 0.95 and off["xyz_max_abs_m"] <= 5e-3, off


def test_a_cell_code_head_exports_its_code_table_once(tmp_path) -> None:
    pytest.importorskip("onnxruntime")
    import onnx
    from onnx import numpy_helper

    from soar.cellmap.export import export_head, parity

    cells, dim = 1500, 32
    torch.manual_seed(0)
    ref = np.random.default_rng(0).random((cells, 3)).astype(np.float32)
    mean, std = np.zeros(20, np.float32), np.ones(20, np.float32)
    head = CellHead(20, cells, ref, 12.0, mean, std, HeadConfig(width=64, layers=2, cell_dim=dim)).eval()
    path = export_head(head, tmp_path / "codes.onnx")
    shapes = [numpy_helper.to_array(t).shape for t in onnx.load(str(path)).graph.initializer]
    assert sum(1 for s in shapes if sorted(s) == sorted((cells, dim))) == 1, (
        shapes
    )  # not a transposed copy too
    feats = np.random.default_rng(1).normal(size=(200, 20)).astype(np.float32)
    par = parity(head, path, feats)
    assert par["rows_equal"] >= 0.99 and par["xyz_max_abs_m"] <= 1e-3, par


def test_a_default_build_trains_steps_that_follow_its_rows() -> None:
    from soar.cellmap.head import DEFAULT_STEPS, MIN_STEPS, steps_for

    assert HeadTraining().steps == 0  # resolved by train_head from the rows
    assert steps_for(552_960, 1024) == DEFAULT_STEPS  # a 320 m scene's 360 frames: as before
    assert abs(steps_for(276_480, 1024) - 3000) <= 5  # the demo map's 180 frames
    assert 1600 <= steps_for(100 * 1536, 1024) <= 1700  # ~100 frames of a small recording
    assert steps_for(5_000, 1024) == MIN_STEPS and steps_for(10_000_000, 1024) == DEFAULT_STEPS
