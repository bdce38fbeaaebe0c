"""The installed import names: `cbrlhf` (the services/ folder) and `cbrlhf_core`, and no
generic top-level name such as `services` that another package could also install."""

import pathlib
import subprocess
import sys
import tomllib

ROOT = pathlib.Path(__file__).resolve().parents[1]
FOLDERS = {"cbrlhf": ROOT / "services", "cbrlhf_core": ROOT / "cbrlhf_core"}


def packages_on_disk() -> set[str]:
    names = set()
    for name, folder in FOLDERS.items():
        for init in folder.rglob("__init__.py"):
            parts = init.parent.relative_to(folder).parts
            names.add(".".join((name, *parts)))
    return names


def test_pyproject_lists_every_package_under_its_import_name():
    setuptools = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert setuptools["package-dir"] == {"cbrlhf": "services", "cbrlhf_core": "cbrlhf_core"}
    assert set(setuptools["packages"]) == packages_on_disk()


def test_installed_names_resolve_outside_the_repository(tmp_path):
    """From another folder (so the checkout is not on sys.path), `cbrlhf` is services/ and
    `services` is nothing; `python -m cbrlhf` is the CLI."""
    probe = ("import importlib.util, json; "
             "print(json.dumps([importlib.util.find_spec(n) and importlib.util.find_spec(n).origin"
             " for n in ('cbrlhf', 'cbrlhf_core', 'services')]))")
    out = subprocess.run([sys.executable, "-c", probe], cwd=tmp_path, capture_output=True,
                         text=True, check=True).stdout
    import json
    cbrlhf, core, services = json.loads(out)
    assert pathlib.Path(cbrlhf) == ROOT / "services" / "__init__.py"
    assert pathlib.Path(core) == ROOT / "cbrlhf_core" / "__init__.py"
    assert services is None
    cli = subprocess.run([sys.executable, "-m", "cbrlhf", "--help"], cwd=tmp_path,
                         capture_output=True, text=True)
    assert cli.returncode == 0 and "train" in cli.stdout, cli.stderr


def test_package_data_holds_every_file_the_migrations_read():
    """A non-editable install (the Docker image) has only the listed files: alembic's env.py
    and its versions must be among them, or the service cannot create its tables."""
    import fnmatch

    setuptools = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    patterns = setuptools["package-data"]["cbrlhf.labeling"]
    folder = ROOT / "services" / "labeling"
    files = [p.relative_to(folder).as_posix() for p in (folder / "alembic").rglob("*")
             if p.is_file() and "__pycache__" not in p.parts]
    assert "alembic/env.py" in files
    missing = [f for f in files if not any(fnmatch.fnmatch(f, pat) for pat in patterns)]
    assert missing == []
