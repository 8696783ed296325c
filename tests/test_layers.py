"""The layering of common/__init__.py holds: `lint-imports` keeps every contract in .importlinter."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent


def _lint_imports() -> Path:
    """The `lint-imports` of this interpreter's environment (the `test` extra installs it)."""
    name = "lint-imports.exe" if os.name == "nt" else "lint-imports"
    path = Path(sys.executable).with_name(name)
    assert path.is_file(), (f"no {name} beside {sys.executable}: install the test extra "
                            f"(pip install -e '.[test]'), which brings import-linter")
    return path


def test_every_import_contract_is_kept():
    # Run from the repository root so that it reads .importlinter and analyses this checkout's
    # packages; no cache, so that it never answers for an older tree.
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    result = subprocess.run([str(_lint_imports()), "--config", str(REPO_ROOT / ".importlinter"), "--no-cache"],
                            cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=300)
    report = result.stdout + result.stderr
    assert result.returncode == 0, f"lint-imports found imports against the layering:\n{report}"
    assert "0 broken" in report, report


PRODUCT_PACKAGES = ("common", "services", "deploy")
MAX_MODULE_LINES = 600  # issue 19: a module past this holds several concerns; split it by them


def test_no_product_module_is_over_600_lines():
    too_long = {}
    for package in PRODUCT_PACKAGES:
        for path in sorted((REPO_ROOT / package).rglob("*.py")):
            lines = len(path.read_text(encoding="utf-8").splitlines())
            if lines > MAX_MODULE_LINES:
                too_long[str(path.relative_to(REPO_ROOT))] = lines
    assert not too_long, f"product modules over {MAX_MODULE_LINES} lines (split them by concern): {too_long}"
