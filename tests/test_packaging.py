"""What the wheel carries, as pyproject.toml declares it: every package, and the shipped data.

scripts/wheel_smoke.sh (run by CI) builds and installs the wheel itself; these checks are the fast
part: a new subpackage missing from the explicit list, or a data folder that an editable install
cannot find, fails here.
"""

from __future__ import annotations

from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

REPO = Path(__file__).resolve().parents[1]


def setuptools_config() -> dict:
    return tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))["tool"]["setuptools"]


def test_every_package_of_the_source_tree_is_listed():
    config = setuptools_config()
    found = {".".join(p.relative_to(REPO).parent.parts) for p in (REPO / "rhalc_viz").rglob("__init__.py")}
    assert set(config["packages"]) == found | set(config["package-dir"]), (
        "tool.setuptools.packages in pyproject.toml must list every folder of rhalc_viz/ with an "
        "__init__.py, plus the data packages of tool.setuptools.package-dir")


def test_the_data_folders_are_regular_packages_and_carry_their_files():
    config = setuptools_config()
    assert set(config["package-dir"]) == {"rhalc_viz.tracks", "rhalc_viz.assets"}
    for package, folder in config["package-dir"].items():
        # the editable install's finder only maps folders with an __init__.py
        assert (REPO / folder / "__init__.py").is_file(), f"{folder}/__init__.py is missing"
        for pattern in config["package-data"][package]:
            assert list((REPO / folder).glob(pattern)), f"{folder}/{pattern} matches no file"
    tracks = {p.name for p in (REPO / "tracks").iterdir() if p.suffix in (".csv", ".toml")}
    assert {"ucb.toml", "upenn.csv"} <= tracks


def test_the_installed_package_finds_its_data():
    from rhalc_viz.track import available_tracks
    from rhalc_viz.viewer._scene import CAR_GLB

    assert {"ucb", "upenn"} <= set(available_tracks())
    assert CAR_GLB.is_file() and CAR_GLB.read_bytes()[:4] == b"glTF"
