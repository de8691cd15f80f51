"""Optional dependencies (:mod:`mvg.extras`): a missing one is one line, exit status 2, nothing written.

pycolmap is made unimportable with ``sys.modules["pycolmap"] = None`` (what the import system
treats as "not installed"), whether or not it is installed here. The last test checks, from the
sources, that every import of a package outside ``[project] dependencies`` goes through
:func:`mvg.extras.require`.
"""

from __future__ import annotations

import ast
import json
import re
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from mvg.cli import main
from mvg.data.io import write_image
from mvg.errors import MissingDependencyError, MvgError
from mvg.extras import install_command, require
from mvg.sfm import sfm_scene_from_colmap, sfm_scene_from_images

ROOT = Path(__file__).resolve().parents[1]
INSTALL_SFM = "pip install 'mvg[sfm]'"


@pytest.fixture
def no_pycolmap(monkeypatch):
    """pycolmap cannot be imported for the duration of the test."""
    monkeypatch.setitem(sys.modules, "pycolmap", None)


@pytest.fixture
def photos(tmp_path) -> Path:
    """Two small photos: enough input for ``mvg sfm`` to start writing a scene."""
    folder = tmp_path / "photos"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for index in range(2):
        write_image(folder / f"frame_{index}.png", rng.integers(0, 256, (24, 32, 3), dtype=np.uint8))
    return folder


def _assert_one_line_error(captured, command: str) -> str:
    assert captured.out == ""
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    line = lines[0]
    assert line.startswith(f"{command}: error: ")
    assert "Traceback" not in captured.err
    return line


def test_install_command_names_the_extra():
    assert install_command("sfm") == INSTALL_SFM


def test_cli_sfm_without_pycolmap_is_one_line_exit_2_and_writes_nothing(tmp_path, photos, capsys, no_pycolmap):
    out = tmp_path / "scene"
    assert main(["sfm", "--images", str(photos), "--out", str(out)]) == 2
    line = _assert_one_line_error(capsys.readouterr(), "mvg sfm")
    assert line == (
        "mvg sfm: error: mvg sfm needs the optional package pycolmap, which is not installed; "
        f"install it with: {INSTALL_SFM}"
    )
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["photos"]


def test_cli_sfm_from_colmap_model_without_pycolmap(tmp_path, photos, capsys, no_pycolmap):
    model = tmp_path / "model"
    model.mkdir()
    for part in ("cameras", "images", "points3D"):
        (model / f"{part}.txt").write_text("# empty\n")
    out = tmp_path / "scene"
    assert main(["sfm", "--colmap", str(model), "--images", str(photos), "--out", str(out)]) == 2
    line = _assert_one_line_error(capsys.readouterr(), "mvg sfm")
    assert "pycolmap" in line and INSTALL_SFM in line
    assert not out.exists()


def test_library_without_pycolmap_leaves_an_existing_scene_untouched(tmp_path, photos, no_pycolmap):
    """With ``overwrite=True`` the old scene's files would be deleted first: they must survive."""
    scene = tmp_path / "scene"
    (scene / "cams").mkdir(parents=True)
    old_cam = scene / "cams" / "00000000_cam.txt"
    old_cam.write_text("old\n")
    (scene / "pair.txt").write_text("1\n")
    before = {p.relative_to(scene): p.read_bytes() for p in scene.rglob("*") if p.is_file()}
    with pytest.raises(MissingDependencyError, match=re.escape(INSTALL_SFM)) as raised:
        sfm_scene_from_images(photos, scene, overwrite=True)
    assert raised.value.name == "pycolmap"
    with pytest.raises(MissingDependencyError, match="pycolmap"):
        sfm_scene_from_colmap(tmp_path / "model", photos, scene, overwrite=True)
    after = {p.relative_to(scene): p.read_bytes() for p in scene.rglob("*") if p.is_file()}
    assert after == before


def test_missing_dependency_error_is_an_mvg_error_and_an_import_error(no_pycolmap):
    with pytest.raises(MissingDependencyError) as raised:
        require("pycolmap", extra="sfm", command="mvg sfm")
    assert isinstance(raised.value, MvgError) and isinstance(raised.value, ImportError)
    assert isinstance(raised.value.__cause__, ModuleNotFoundError)


def test_require_returns_an_installed_module():
    assert require("json", extra="sfm", command="mvg sfm") is json


def test_require_tells_installed_but_broken_from_missing(tmp_path, monkeypatch):
    """A package whose own import fails is "installed but cannot be imported", with the reason."""
    package = tmp_path / "mvg_test_broken_extra"
    package.mkdir()
    (package / "__init__.py").write_text("import mvg_test_absent_inner_module\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "mvg_test_broken_extra", raising=False)
    with pytest.raises(MissingDependencyError) as raised:
        require("mvg_test_broken_extra", extra="viz", command="mvg demo", package="broken-extra")
    message = str(raised.value)
    assert message.startswith("mvg demo needs the optional package broken-extra, which is installed but cannot be imported (")
    assert "mvg_test_absent_inner_module" in message
    assert message.endswith("reinstall it with: pip install 'mvg[viz]'")
    with pytest.raises(MissingDependencyError, match="which is not installed; install it with: pip install 'mvg\\[viz\\]'$"):
        require("mvg_test_no_such_module", extra="viz", command="mvg demo")


@pytest.mark.parametrize("argument", ["module", "extra", "command"])
def test_require_checks_its_arguments(argument):
    kwargs = {"module": "json", "extra": "sfm", "command": "mvg sfm", argument: ""}
    with pytest.raises(ValueError, match=f"^{argument}: expected a non-empty string"):
        require(kwargs.pop("module"), **kwargs)


# ------------------------------------------------------------------- every optional import


def _pyproject() -> dict:
    with open(ROOT / "pyproject.toml", "rb") as file:
        return tomllib.load(file)["project"]


#: Import names of distributions whose import name differs from the distribution name.
_IMPORT_NAMES = {"opencv-python-headless": "cv2", "pyyaml": "yaml"}


def _distribution(requirement: str) -> str:
    return re.split(r"[<>=!~;\[ ]", requirement, maxsplit=1)[0].strip().lower()


def _required_imports() -> set[str]:
    """Top-level import names of ``[project] dependencies``."""
    return {_IMPORT_NAMES.get(name, name) for name in map(_distribution, _pyproject()["dependencies"])}


def _module_imports(tree: ast.Module) -> set[str]:
    """Top-level names imported by ``import``/``from`` statements, outside ``if TYPE_CHECKING:``."""
    found: set[str] = set()

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING":
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.Import):
            found.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add(node.module.split(".")[0])
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(tree)
    return found


def test_the_sfm_extra_provides_pycolmap():
    assert "pycolmap" in {_distribution(r) for r in _pyproject()["optional-dependencies"]["sfm"]}
    assert "pycolmap" not in _required_imports()


def test_every_optional_dependency_is_imported_through_require():
    """No module of the package imports a non-dependency directly (only via ``require``)."""
    allowed = _required_imports() | set(sys.stdlib_module_names) | {"mvg", "__future__"}
    direct = {}
    for path in sorted((ROOT / "mvg").rglob("*.py")):
        names = _module_imports(ast.parse(path.read_text(), filename=str(path))) - allowed
        if names:
            direct[str(path.relative_to(ROOT))] = sorted(names)
    assert direct == {}, f"import these through mvg.extras.require: {direct}"
    # The scan sees a lazy import inside a function, and skips the type-checking-only one.
    assert _module_imports(ast.parse("def f():\n    import pycolmap.x\n    from cv2 import imread\n")) == {"pycolmap", "cv2"}
    assert _module_imports(ast.parse("if TYPE_CHECKING:\n    import pycolmap\nelse:\n    import yaml\n")) == {"yaml"}
