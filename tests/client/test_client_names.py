"""One rule for map ids and versions (soar_client.names), the same in the map packages,
the service's registry and the client."""

from __future__ import annotations

import pytest

from soar.mappkg import list_map_ids, list_versions, validate_map_id
from soar_client.names import check_map_id, check_version, is_map_id, is_version
from soar_service.errors import ServiceError
from soar_service.registry import check_map_id as registry_map_id
from soar_service.registry import check_version as registry_version

BAD_IDS = ["", "../etc", "a/b", "UPPER", ".hidden", "-x", "x" * 65, "a..b", "a b", "a\\b", None, 3]
GOOD_IDS = ["demo", "town-2", "a.b_c", "0", "x" * 64]
BAD_VERSIONS = ["", ".tmp-build", "a..b", "v" * 65, "a/b", "-1"]
GOOD_VERSIONS = ["20260101T000000123456Z", "v1", "V1.2_rc-3", "v" * 64]


@pytest.mark.parametrize("bad", BAD_IDS)
def test_bad_map_ids_are_refused_everywhere(bad: object) -> None:
    assert not is_map_id(bad)
    with pytest.raises(ValueError):
        check_map_id(bad)
    with pytest.raises(ValueError):
        validate_map_id(bad)  # type: ignore[arg-type]
    with pytest.raises(ServiceError) as info:
        registry_map_id(bad)  # type: ignore[arg-type]
    assert info.value.code == "INVALID_ARGUMENT"


@pytest.mark.parametrize("good", GOOD_IDS)
def test_good_map_ids_pass_everywhere(good: str) -> None:
    assert is_map_id(good) and check_map_id(good) == validate_map_id(good) == registry_map_id(good) == good


@pytest.mark.parametrize("bad", BAD_VERSIONS)
def test_bad_versions_are_refused_everywhere(bad: str) -> None:
    assert not is_version(bad)
    with pytest.raises(ValueError):
        check_version(bad)
    with pytest.raises(ServiceError):
        registry_version(bad)


@pytest.mark.parametrize("good", GOOD_VERSIONS)
def test_good_versions_pass_everywhere(good: str) -> None:
    assert is_version(good) and check_version(good) == registry_version(good) == good


def test_store_listing_applies_the_same_rule(tmp_path) -> None:
    for name in ["good", "a..b", "UPPER", ".hidden"]:
        (tmp_path / name).mkdir()
    for version in [*GOOD_VERSIONS, *BAD_VERSIONS[1:-2]]:
        (tmp_path / "good" / version).mkdir()
    assert list_map_ids(tmp_path) == ["good"]
    assert list_versions(tmp_path, "good") == sorted(GOOD_VERSIONS)


def test_the_names_module_is_light() -> None:
    import subprocess
    import sys

    code = "import sys, soar_client.names; print(sorted(m for m in ('grpc', 'numpy') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
