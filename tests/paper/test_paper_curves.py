"""Morton and Hilbert codes on small grids: hand cases, bijectivity, Hilbert adjacency, aligned blocks."""

import itertools

import numpy as np
import pytest
from soar_paper.geometry import hilbert_encode, morton_encode, order_code, sort_order


def full_grid(bits: int) -> np.ndarray:
    return np.array(list(itertools.product(range(1 << bits), repeat=3)), dtype=np.int64)


def test_morton_hand_cases() -> None:
    grid = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1], [2, 0, 0], [3, 3, 3]])
    assert morton_encode(grid, 2).tolist() == [0, 1, 2, 4, 7, 8, 63]


@pytest.mark.parametrize("encode", [morton_encode, hilbert_encode])
@pytest.mark.parametrize("bits", [1, 2, 3])
def test_codes_are_a_bijection_onto_the_code_range(encode, bits: int) -> None:
    codes = encode(full_grid(bits), bits)
    assert sorted(codes.tolist()) == list(range(8**bits))


@pytest.mark.parametrize("bits", [2, 3, 4])
def test_hilbert_steps_are_face_adjacent(bits: int) -> None:
    grid = full_grid(bits)
    walk = grid[np.argsort(hilbert_encode(grid, bits))]
    steps = np.abs(np.diff(walk, axis=0)).sum(axis=1)
    assert (steps == 1).all()
    assert walk[0].tolist() == [0, 0, 0]


def test_morton_jumps_where_hilbert_steps_to_a_neighbour() -> None:
    grid = full_grid(3)
    zsteps = np.abs(np.diff(grid[np.argsort(morton_encode(grid, 3))], axis=0)).sum(axis=1)
    hsteps = np.abs(np.diff(grid[np.argsort(hilbert_encode(grid, 3))], axis=0)).sum(axis=1)
    assert zsteps.max() > 1 and hsteps.max() == 1
    assert hsteps.mean() < zsteps.mean()


@pytest.mark.parametrize("encode", [morton_encode, hilbert_encode])
def test_code_blocks_are_aligned_cubes(encode) -> None:
    """Codes sharing ``code >> 3k`` fill one aligned cube of side 2**k (pooling by ``code >> 3``)."""
    bits = 3
    grid = full_grid(bits)
    codes = encode(grid, bits)
    for k in range(1, bits + 1):
        cube = grid >> k
        for block in np.unique(codes >> (3 * k)):
            members = cube[(codes >> (3 * k)) == block]
            assert len(members) == 8**k and (members == members[0]).all()


def test_trans_orders_swap_x_and_y() -> None:
    grid = full_grid(2)
    assert np.array_equal(order_code(grid, 2, "z-trans"), morton_encode(grid[:, [1, 0, 2]], 2))
    assert np.array_equal(order_code(grid, 2, "hilbert-trans"), hilbert_encode(grid[:, [1, 0, 2]], 2))


def test_sort_order_and_inverse() -> None:
    codes = np.array([5, 1, 9, 3])
    perm, inv = sort_order(codes)
    assert codes[perm].tolist() == [1, 3, 5, 9]
    assert np.array_equal(codes[perm][inv], codes)


def test_bad_grid_is_rejected() -> None:
    with pytest.raises(ValueError, match="lie in"):
        morton_encode(np.array([[4, 0, 0]]), 2)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        hilbert_encode(np.zeros((3, 2), dtype=np.int64), 2)
    with pytest.raises(ValueError, match="unknown order"):
        order_code(np.zeros((1, 3), dtype=np.int64), 2, "peano")
