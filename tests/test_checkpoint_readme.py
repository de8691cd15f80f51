"""checkpoints/README.md against the checkpoint files it describes.

Every shipped checkpoint (``checkpoints/*.pt``, ``mvg/checkpoints/*.pt``) has one row of the table,
which says where it is ("in `mvg/checkpoints/`" for the package's), and the row's claims hold for
the configuration stored in the file: the network (the first network name of its second column),
the hint mode (the first word of the third), every option the README names for the file as
`` `name=value` `` (in its row, or in a section headed by the file's name; ``a.b=value`` is option
``b`` of the inner network ``a`` of a composite), and the files a composite's halves are
("`X.pt` for samples with hints, `Y.pt` for samples without") and the file a wrapper's network is
("the network of `X.pt`"): the same network spec and weights.
One name per file: no two shipped files hold the same bytes. The last tests drift the README and
see the check fail.
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Mapping
from functools import cache
from pathlib import Path
from typing import Any

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "checkpoints" / "README.md"
FOLDERS = {"checkpoints": ROOT / "checkpoints", "mvg/checkpoints": ROOT / "mvg" / "checkpoints"}
#: The README's names of the networks -> the names the files store.
NETWORK_NAMES = {
    "CAS-MVSNet": "cas_mvsnet",
    "D2HC-RMVSNet": "d2hc_rmvsnet",
    "UCSNet": "ucsnet",
    "PatchmatchNet": "patchmatchnet",
    "MVSNet": "mvsnet",
    "GuideNet": "guidenet",
    "fallback": "fallback",
    "hint blend": "hint_blend",
    "hint pipeline": "hint_pipeline",
}
HINT_MODES = ("none", "g", "mvg", "fmvg")


def shipped() -> dict[str, Path]:
    """``{file name: path}`` of every shipped checkpoint (a name in both folders is an error)."""
    files: dict[str, Path] = {}
    for folder in FOLDERS.values():
        for path in sorted(folder.glob("*.pt")):
            assert path.name not in files, f"{path.name} is in both checkpoint folders"
            files[path.name] = path
    return files


@cache
def stored(path: Path) -> dict[str, Any]:
    return torch.load(path, map_location="cpu", weights_only=True)


def table_rows(text: str) -> dict[str, list[str]]:
    """``{file name: cells}`` of the README's table (the rows whose first cell names a ``.pt``)."""
    rows: dict[str, list[str]] = {}
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        match = re.match(r"`([\w.-]+\.pt)`", cells[0]) if len(cells) >= 4 else None
        if match:
            assert match[1] not in rows, f"{match[1]} has two rows"
            rows[match[1]] = cells
    return rows


def sections(text: str) -> dict[str, str]:
    """``{file name: text}`` of the sections headed ``### `file.pt`...``."""
    found = {}
    for match in re.finditer(r"^### `([\w.-]+\.pt)`.*?$(.*?)(?=^#|\Z)", text, re.M | re.S):
        found[match[1]] = match[2]
    return found


def network_named(cell: str) -> str | None:
    """The stored name of the network a cell names first (the longest name at the first place)."""
    places = [(cell.find(shown), -len(shown), name) for shown, name in NETWORK_NAMES.items() if shown in cell]
    return min(places)[2] if places else None


def _value(text: str) -> Any:
    if text in ("true", "false"):
        return text == "true"
    try:
        return int(text)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        return text


def option(spec: Mapping[str, Any], path: list[str]) -> Any:
    """Option ``path`` (``["name"]``, or ``["inner", ..., "name"]``) of a model spec; KeyError when
    it has none. A name the spec's config lacks is looked up in the one inner network that has it."""
    config = spec.get("config") or {}
    if path[0] in config:
        value = config[path[0]]
        return value if len(path) == 1 else option(value, path[1:])
    inner = [v for v in config.values() if isinstance(v, Mapping) and "config" in v]
    holders = []
    for network in inner:
        try:
            holders.append(option(network, path))
        except KeyError:
            continue
    if len(holders) != 1:
        raise KeyError(".".join(path))
    return holders[0]


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b


def problems(text: str, files: Mapping[str, Path]) -> list[str]:
    """Every claim of the README ``text`` that the checkpoint ``files`` contradict."""
    found = []
    rows, extra = table_rows(text), sections(text)
    for name in sorted(set(files) - set(rows)):
        found.append(f"{name}: shipped, but has no row")
    for name, cells in rows.items():
        if name not in files:
            found.append(f"{name}: has a row, but no such file is shipped")
            continue
        path = files[name]
        in_package = "in `mvg/checkpoints/`" in cells[0]
        if in_package != (path.parent == FOLDERS["mvg/checkpoints"]):
            found.append(f"{name}: the row says it is in {'mvg/' if in_package else ''}checkpoints/, it is in {path.parent}")
        ckpt = stored(path)
        spec = ckpt["model"]
        network = network_named(cells[1])
        if network != spec["name"]:
            found.append(f"{name}: the row names the network {network!r}, the file holds {spec['name']!r}")
        mode = cells[2].split(",")[0].split()[0]
        data = (ckpt.get("config") or {}).get("data") or {}
        held = data.get("guidance", "fmvg" if spec.get("guided") else "none")
        if mode not in HINT_MODES or mode != held or (mode == "none") == bool(spec.get("guided")):
            found.append(f"{name}: the row says hints {mode!r}, the file holds {held!r} (guided: {spec.get('guided')})")
        named = " ".join(cells) + extra.get(name, "")
        for key, value in re.findall(r"`([\w.]+)=([^`\s]+)`", named):
            try:
                got = option(spec, key.split("."))
            except KeyError:
                found.append(f"{name}: the README names {key}={value}, the file has no option {key}")
                continue
            if not _same(got, _value(value)):
                found.append(f"{name}: the README names {key}={value}, the file holds {got!r}")
        halves = re.search(r"`([\w.-]+\.pt)` for samples with hints, `([\w.-]+\.pt)` for samples without", cells[1])
        if halves:
            for half, source in zip(("guided", "unguided"), halves.groups()):
                found += _same_network(name, ckpt, (f"{half}_model", f"{half}_net"), source, stored(files[source]), f"{half} network")
        inner = re.search(r"the network of `([\w.-]+\.pt)`", cells[1])
        if inner:
            found += _same_network(name, ckpt, ("network", "network"), inner[1], stored(files[inner[1]]), "network")
    return found


def _same_network(
    name: str, ckpt: Mapping[str, Any], keys: tuple[str, str], source: str, theirs: Mapping[str, Any], what: str
) -> list[str]:
    """Whether the inner network of checkpoint ``ckpt`` (``keys``: its spec's option and its weights'
    prefix) is the network of ``source`` (spec and weights); ``what`` names it in the messages."""
    found = []
    if option(ckpt["model"], [keys[0]]) != theirs["model"]:
        found.append(f"{name}: its {what} is not the network of {source}")
    prefix = f"{keys[1]}."
    weights = {k[len(prefix) :]: v for k, v in ckpt["state_dict"].items() if k.startswith(prefix)}
    if weights.keys() != theirs["state_dict"].keys() or not all(torch.equal(weights[k], v) for k, v in theirs["state_dict"].items()):
        found.append(f"{name}: its {what}'s weights are not those of {source}")
    return found


def test_the_readme_says_what_the_shipped_checkpoints_hold() -> None:
    assert problems(README.read_text(), shipped()) == []


def test_one_name_per_file() -> None:
    digests: dict[str, str] = {}
    for name, path in shipped().items():
        digest = hashlib.sha256(path.read_bytes()).hexdigest()
        assert digest not in digests, f"{name} and {digests[digest]} are the same file"
        digests[digest] = name


# ----------------------------------------------------------------------------- the check can fail


def _drifted(old: str, new: str) -> list[str]:
    text = README.read_text()
    assert old in text, old
    return problems(text.replace(old, new, 1), shipped())


@pytest.mark.parametrize(
    ("old", "new", "expected"),
    [
        ("but one: `propagate_initial=true`", "but one: `propagate_initial=false`", "patchmatchnet-fmvg-dtu.pt: the README names propagate_initial=false, the file holds True"),
        ("and mvg's own `pose_inverse=rigid`", "and `pose_inverse=general`", "patchmatchnet-fmvg-dtu.pt: the README names pose_inverse=general, the file holds 'rigid'"),
        ("`fill=bilateral`", "`fill=plane`", "recommended.pt: the README names fill=plane, the file holds 'bilateral'"),
        ("`hidden=32`", "`hidden=64`", "recommended.pt: the README names hidden=64, the file holds 32"),
        ("`recommended.pt` (in `mvg/checkpoints/`)", "`recommended.pt`", "recommended.pt: the row says it is in checkpoints/"),
        ("| `ucsnet-fmvg.pt` | UCSNet | fmvg, 3 %", "| `ucsnet-fmvg.pt` | MVSNet | fmvg, 3 %", "ucsnet-fmvg.pt: the row names the network 'mvsnet', the file holds 'ucsnet'"),
        ("| `mvsnet-none.pt` | MVSNet | none |", "| `mvsnet-none.pt` | MVSNet | fmvg |", "mvsnet-none.pt: the row says hints 'fmvg', the file holds 'none'"),
        ("the network of `patchmatchnet-dtu.pt`", "the network of `patchmatchnet-fmvg-dtu.pt`", "recommended.pt: its network is not the network of patchmatchnet-fmvg-dtu.pt"),
        ("`mvsnet-fallback.pt` | fallback (`mvg fallback`) of two MVSNets", "`mvsnet-fallback.pt` | fallback (`mvg fallback`) of two MVSNets, `mvsnet-none.pt` for samples with hints, `mvsnet-fmvg.pt` for samples without", "mvsnet-fallback.pt: its guided network is not the network of mvsnet-none.pt"),
        ("| `cas_mvsnet-none.pt` |", "| `cas_mvsnet-nothing.pt` |", "cas_mvsnet-none.pt: shipped, but has no row"),
    ],
)
def test_a_drifted_readme_fails_the_check(old: str, new: str, expected: str) -> None:
    found = _drifted(old, new)
    assert any(p.startswith(expected) for p in found), found


def test_an_option_in_a_files_section_is_checked_too() -> None:
    found = _drifted("`pose_inverse=general`; see\n`mvg/models/patchmatchnet.py`", "`pose_inverse=rigid`; see\n`mvg/models/patchmatchnet.py`")
    assert found == ["patchmatchnet-dtu.pt: the README names pose_inverse=rigid, the file holds 'general'"]
