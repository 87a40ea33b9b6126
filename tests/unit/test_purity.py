"""xrloc_core stays pure: numpy, numba and the standard library only, no I/O frameworks."""

import ast
import pathlib
import sys

CORE = pathlib.Path(__file__).resolve().parents[2] / "xrloc_core"
ALLOWED_THIRD_PARTY = {"numpy", "numba"}
FORBIDDEN_STDLIB = {"asyncio", "socket", "selectors", "ssl", "http", "urllib", "sqlite3", "subprocess"}


def imported_roots(path: pathlib.Path):
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name.split(".")[0], node.lineno
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.module.split(".")[0], node.lineno


def test_core_imports_only_numpy_numba_and_stdlib():
    files = sorted(CORE.rglob("*.py"))
    assert files, "xrloc_core has no modules?"
    bad = []
    for f in files:
        for root, lineno in imported_roots(f):
            if root == "xrloc_core":
                continue
            if root in FORBIDDEN_STDLIB or (root not in sys.stdlib_module_names and root not in ALLOWED_THIRD_PARTY):
                bad.append(f"{f.relative_to(CORE.parent)}:{lineno}: {root}")
    assert not bad, "impure imports in xrloc_core:\n" + "\n".join(bad)
