"""One set of defaults: what `soar map build` passes is what the build options and manifests say."""

from __future__ import annotations

import inspect

from soar.cellmap.build import CellBuildOptions
from soar.geometry.descriptors import DescriptorConfig
from soar.mapbuild import build_cmd


def _cli_default(name: str):
    return inspect.signature(build_cmd).parameters[name].default.default


def test_cli_defaults_are_the_build_options_defaults() -> None:
    opts = CellBuildOptions()
    assert _cli_default("copies") == opts.copies
    assert _cli_default("cell_size") == opts.cell_size
    assert _cli_default("holdout_every") == opts.holdout_every


def test_the_descriptor_caps_are_those_of_the_bundled_map() -> None:
    import json

    from soar.assets import demo_map_dir
    from soar.mappkg import list_versions

    version = list_versions(demo_map_dir().parent, "demo")[-1]
    manifest = json.loads((demo_map_dir() / version / "manifest.json").read_text())
    assert DescriptorConfig.from_dict(manifest["descriptors"]) == CellBuildOptions().descriptors


def test_the_head_layout_follows_the_cell_count_unless_given() -> None:
    import pytest
    import typer

    from soar.cellmap.build import LARGE_CELL_DIM, LARGE_MAP_CELLS, LARGE_SAMPLED_CELLS, large_head
    from soar.mapbuild import _head_layout

    opts = CellBuildOptions()
    assert _cli_default("cell_dim") is None and _cli_default("sampled_cells") is None
    assert large_head(opts, LARGE_MAP_CELLS) == (opts.head, opts.training)
    head, training = large_head(opts, LARGE_MAP_CELLS + 1)
    assert (head.cell_dim, training.sampled_cells) == (LARGE_CELL_DIM, LARGE_SAMPLED_CELLS)
    assert (opts.head.cell_dim, opts.training.sampled_cells) == (0, 0)  # the options are not changed
    assert head.width == opts.head.width and training.steps == opts.training.steps

    _head_layout(opts, None, None)  # neither option: chosen by size
    assert opts.large_map_cells == LARGE_MAP_CELLS
    _head_layout(opts, 0, None)  # rows, whatever the size
    assert large_head(opts, 10 * LARGE_MAP_CELLS) == (opts.head, opts.training)
    assert opts.head.cell_dim == 0 and opts.training.sampled_cells == 0
    given = CellBuildOptions()
    given.head.cell_dim = 32  # codes chosen in Python: kept at any size
    assert large_head(given, 10 * LARGE_MAP_CELLS)[0].cell_dim == 32
    explicit = CellBuildOptions()
    _head_layout(explicit, 64, 100)
    assert large_head(explicit, 10)[0].cell_dim == 64 and explicit.training.sampled_cells == 100
    with pytest.raises(typer.BadParameter):
        _head_layout(CellBuildOptions(), -1, None)
