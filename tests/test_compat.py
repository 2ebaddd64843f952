"""robot_bus.compat, the one place that reaches into libraries' private parts: it
works with the installed versions, names the library when one changed, and its
version bounds are pyproject.toml's."""
import re
import tomllib
from pathlib import Path

import pytest

from robot_bus import compat

ROOT = Path(__file__).resolve().parents[1]


def test_every_private_part_is_there_in_the_installed_libraries():
    lines = compat.check()
    assert [line.split()[0] for line in lines] == list(compat.SUPPORTED)
    assert all(line.endswith(": ok") for line in lines)


def test_pyproject_bounds_the_versions_compat_knows():
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    for name, (lo, hi) in compat.SUPPORTED.items():
        spec = next(d for d in deps if re.match(rf"{re.escape(name)}\b", d))
        assert f">={lo[0]}.{lo[1]}" in spec and f"<{hi[0]}" in spec, spec
        assert hi[1] == 0, "pyproject bounds by major version"


@pytest.mark.parametrize("reach, library", [
    (compat.udp_multicast_socket, "python-can"),
    (compat.udp_multicast_destination, "python-can"),
    (compat.sqlite_writer_busy, "python-can"),
    (lambda w: compat.mcap_install_chunk_builder(w, None), "mcap"),
])
def test_a_library_that_changed_inside_is_named_with_its_version(reach, library):
    with pytest.raises(compat.CompatError, match=rf"^{library} [0-9][^ ]* has no .*compat\.py"):
        reach(object())


def test_a_version_outside_the_known_range_fails_the_self_check(monkeypatch):
    monkeypatch.setitem(compat.SUPPORTED, "mcap", ((0, 1), (0, 2)))
    with pytest.raises(compat.CompatError, match="mcap .* is outside 0.1 to <0.2"):
        compat.check()
