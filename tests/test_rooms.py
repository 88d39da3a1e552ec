"""The package's rooms import one way (docs/design.md): read from the source, every import counted,
at module level or inside a function."""
from __future__ import annotations

from tests.kit.rooms import ORDER, ROOMS, backward_edges, imports_of, module_cycles, module_name, package_files, room_of


def test_every_module_of_the_package_lies_in_a_room_of_the_order():
    files = package_files()
    assert len(files) > 60, "the package's files were not found"
    rooms = {room_of(module_name(p)) for p in files}
    assert rooms == set(ORDER) == {r for r, _, _ in ROOMS}, rooms


def test_no_import_goes_against_the_rooms_order():
    """Nothing in the bake imports a format, the ruler, the service or the command line; nothing
    in the Python API imports the service; the service does not import the command line."""
    assert backward_edges() == []


def test_no_two_modules_import_each_other():
    assert module_cycles() == []


def test_the_reader_sees_imports_inside_functions_and_not_strings(tmp_path):
    src = tmp_path / "m.py"
    src.write_text("import os\nfrom illumgrid.worker.volume import Volume\n"
                   "def f():\n    from illumgrid.service.app import create_app\n    return create_app\n"
                   "x = 'illumgrid.cli.main'\n")
    assert imports_of(src) == [("illumgrid.worker.volume", True), ("illumgrid.service.app", False)]
    assert room_of("illumgrid.service.app") == "service" and room_of("illumgrid.worker.formats.tiff") == "formats"
    assert room_of("numpy") is None
