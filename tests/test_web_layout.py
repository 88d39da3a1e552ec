"""The page's folders (docs/viewer.md): every relative import, worker and wasm URL in web/ names a
file that is there, and the folders import one way, down from page/ (no folder imports one above
it), read from the modules' own text."""
from __future__ import annotations

import re
from pathlib import Path

WEB = Path(__file__).resolve().parents[1] / "web"

# Top first: a folder may import itself and any folder after it, never one before it.
ORDER = ("page", "draw", "light", "mc", "gl", "formats")

# import ... from './x.js', import('./x.js'), new URL('./x.js', import.meta.url), a JSDoc import('./x.js')
_SPEC = re.compile(r"""(?:\bfrom\s*|\bimport\s*\(\s*|\bimport\s+|\bnew\s+URL\s*\(\s*)(['"])(\.{1,2}/[^'"?]+)(?:\?[^'"]*)?\1""")


def _references() -> list[tuple[Path, str, Path]]:
    """(module, specifier as written, the file it resolves to) for every relative one in web/."""
    refs = []
    for module in sorted(WEB.rglob("*.js")):
        for m in _SPEC.finditer(module.read_text()):
            refs.append((module, m.group(2), (module.parent / m.group(2)).resolve()))
    return refs


def _folder(path: Path) -> str:
    return path.relative_to(WEB.resolve()).parts[0]


def test_every_module_sits_in_a_folder_of_the_layout():
    loose = [p.name for p in WEB.glob("*.js")]
    assert not loose, f"modules at the top of web/ (put each in one of {ORDER}): {loose}"
    folders = {p.name for p in WEB.iterdir() if p.is_dir() and p.name != "__pycache__"}
    assert folders == set(ORDER), f"web/'s folders {sorted(folders)} are not the layout's {ORDER}"


def test_every_relative_import_names_a_file_that_is_there():
    refs = _references()
    assert len(refs) > 50, f"only {len(refs)} relative imports found: the pattern misses the modules' imports"
    missing = [f"{m.relative_to(WEB)}: {spec}" for m, spec, target in refs if not target.is_file()]
    assert not missing, f"imports of files that are not there: {missing}"


def test_the_folders_import_one_way():
    upward = []
    for module, spec, target in _references():
        if target.suffix != ".js":  # the wasm binary, the viewer's page for the widget's frame
            continue
        src, dst = _folder(module.resolve()), _folder(target)
        if ORDER.index(dst) < ORDER.index(src):
            upward.append(f"{module.relative_to(WEB)} imports {spec}")
    assert not upward, f"imports against the one-way order {ORDER}: {upward}"
