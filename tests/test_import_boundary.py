"""cbrlhf_core is a pure library: no service framework may be imported anywhere under it."""

import ast
import pathlib

FORBIDDEN = {"ray", "fastapi", "sqlmodel", "starlette", "uvicorn", "sqlalchemy", "cbrlhf"}
CORE = pathlib.Path(__file__).resolve().parents[1] / "cbrlhf_core"


def test_core_imports_no_service_libraries():
    offenders = []
    files = list(CORE.rglob("*.py"))
    assert files, "cbrlhf_core has no modules"
    for path in files:
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module]
            for name in names:
                if name.split(".")[0] in FORBIDDEN:
                    offenders.append(f"{path.relative_to(CORE.parent)}: {name}")
    assert offenders == []
