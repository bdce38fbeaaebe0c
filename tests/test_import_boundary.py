"""Import rules: cbrlhf_core is a pure library (no service framework may be imported anywhere
under it), and no module imports the services/ folder by its folder name (its import name is
`cbrlhf`, tests/test_packaging.py)."""

import ast
import pathlib

FORBIDDEN = {"ray", "fastapi", "sqlmodel", "starlette", "uvicorn", "sqlalchemy", "cbrlhf"}
ROOT = pathlib.Path(__file__).resolve().parents[1]
CORE = ROOT / "cbrlhf_core"


def absolute_imports(path: pathlib.Path) -> list[str]:
    """The modules a file imports by absolute name."""
    names = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.append(node.module)
    return names


def test_core_imports_no_service_libraries():
    files = list(CORE.rglob("*.py"))
    assert files, "cbrlhf_core has no modules"
    offenders = [f"{path.relative_to(ROOT)}: {name}" for path in files
                 for name in absolute_imports(path) if name.split(".")[0] in FORBIDDEN]
    assert offenders == []


def test_no_module_imports_the_folder_name():
    files = [p for top in ("services", "cbrlhf_core", "tests", "bench", "examples", "scripts")
             for p in (ROOT / top).rglob("*.py")]
    offenders = [f"{path.relative_to(ROOT)}: {name}" for path in files
                 for name in absolute_imports(path) if name.split(".")[0] == "services"]
    assert offenders == []
