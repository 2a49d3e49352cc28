"""The import rules of docs/ARCHITECTURE.md ("Who imports whom"), checked on the source (an AST
walk over every module, function-local imports included) and on what an import really loads."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("ctcr_est", "solvers", "learn")

# the domain types of ctcr_est that solvers and learn may import (cheap: numpy and scipy only)
DOMAIN = {
    "ctcr_est", "ctcr_est.errors", "ctcr_est.robot", "ctcr_est.configuration", "ctcr_est.loads",
    "ctcr_est.shape", "ctcr_est.estimate", "ctcr_est.metrics", "ctcr_est._io", "ctcr_est._checks",
}  # fmt: skip
# one shared domain service: the unloaded robot the learned encodings compare markers with
LEARN_SERVICES = {"ctcr_est.kinematics", "ctcr_est.kinematics_table"}
# edges inside solvers, each with its reason (docs/ARCHITECTURE.md)
SOLVER_EDGES = {
    ("solvers.inverse", "solvers.collocation"),  # the NLP is built on the collocation model
    ("solvers.collocation", "solvers.shooting"),  # the shooting solution as a last-resort guess
    ("solvers.baseline", "solvers.shooting"),  # the baseline fits shooting solves
    ("solvers.baseline", "solvers.inverse"),  # the same cold start and band: a fair comparison
    ("solvers.inverse", "solvers.compiled"),  # the NLP's derivatives compiled and cached on disk
}


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> list[tuple[str, tuple[str, ...], int]]:
    """(imported module, imported names, line) of every import in the file."""
    mod = _module_name(path)
    package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            out.append((target, tuple(a.name for a in node.names), node.lineno))
        elif isinstance(node, ast.Import):
            out.extend((a.name, (), node.lineno) for a in node.names)
    return out


def _sources() -> list[Path]:
    return sorted(p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py"))


def _first_party(target: str) -> bool:
    return target.split(".")[0] in PACKAGES


def test_solvers_and_learn_import_only_the_domain_of_ctcr_est() -> None:
    bad = []
    for path in _sources():
        mod = _module_name(path)
        top = mod.split(".")[0]
        if top == "ctcr_est":
            continue
        for target, _, line in _imports(path):
            if not _first_party(target) or target.split(".")[0] == top == "learn":
                continue
            if top == "solvers" and target.startswith("solvers"):
                # at the granularity of solvers.X (a module or a subpackage of one job)
                src, dst = ".".join(mod.split(".")[:2]), ".".join(target.split(".")[:2])
                if dst not in ("solvers", src) and (src, dst) not in SOLVER_EDGES:
                    bad.append(f"{mod}:{line} imports {target} (not a documented solvers edge)")
                continue
            if target.startswith(("solvers", "learn")):
                bad.append(
                    f"{mod}:{line} imports {target}: solvers and learn never import each other"
                )
            elif target not in DOMAIN and not (top == "learn" and target in LEARN_SERVICES):
                bad.append(f"{mod}:{line} imports {target}, which is not a ctcr_est domain type")
    assert not bad, "\n".join(bad)


def test_no_module_imports_a_private_name_of_another() -> None:
    bad = []
    for path in _sources():
        for target, names, line in _imports(path):
            private = [n for n in names if n.startswith("_") and n != "__version__"]
            if _first_party(target) and private:
                bad.append(f"{_module_name(path)}:{line} imports {private} from {target}")
    assert not bad, "\n".join(bad)


def _loaded_by(statement: str) -> set[str]:
    code = f"import sys; {statement}; print('\\n'.join(sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, cwd=ROOT)  # fmt: skip
    return set(out.stdout.split())


@pytest.mark.parametrize(
    ("statement", "forbidden"),
    [
        ("import ctcr_est.errors", {"casadi", "torch", "scipy", "ctcr_est.estimator"}),
        ("import ctcr_est", {"casadi", "torch", "ctcr_est.estimator", "ctcr_est.tracker"}),
        ("import ctcr_est.robot", {"casadi", "torch", "ctcr_est.estimator"}),
        ("import solvers.shooting", {"casadi", "torch", "ctcr_est.estimator", "ctcr_est.tracker"}),
        ("import solvers.collocation", {"torch", "ctcr_est.estimator", "ctcr_est.tracker"}),
        ("import learn", {"casadi", "ctcr_est.estimator", "solvers"}),
    ],
)
def test_importing_a_module_loads_nothing_heavy(statement: str, forbidden: set[str]) -> None:
    assert not _loaded_by(statement) & forbidden


def test_package_exports_resolve_lazily() -> None:
    import ctcr_est as ce

    assert set(ce.__all__) == set(ce._EXPORTS) | {"__version__"}
    for name in ce.__all__:
        assert getattr(ce, name) is not None
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        ce.nope  # noqa: B018
