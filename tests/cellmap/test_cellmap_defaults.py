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
