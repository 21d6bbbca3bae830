"""An import-linter contract type of xaiframe's own: no module imports another module's private names.

import-linter's built-in contracts look at which *modules* import which; they
cannot see ``from xaiframe.run.runner import _helper``, which couples two
modules through a name the second never promised to keep. This contract reads
every module of the root packages (statically, with :mod:`ast`, also inside
functions) and reports each ``from M import _name`` where ``M`` is another
module of the product and ``_name`` is private (one leading underscore; dunders
such as ``__version__`` are public). It is registered in ``pyproject.toml``
(``[tool.importlinter] contract_types``) and run by ``lint-imports`` from the
repository root, which puts the root on ``sys.path`` so ``tests.`` imports.
"""
from __future__ import annotations

import ast
import importlib.util
from pathlib import Path
from typing import Any

from importlinter import Contract, ContractCheck, fields, output


def _is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def module_files(root_package: str) -> dict[str, Path]:
    """Every module of ``root_package`` by dotted name, found from the package's location without importing it."""
    spec = importlib.util.find_spec(root_package)
    if spec is None or not spec.submodule_search_locations:
        raise ValueError(f"{root_package!r} is not an importable package")
    out: dict[str, Path] = {}
    for location in spec.submodule_search_locations:
        base = Path(location)
        for path in sorted(base.rglob("*.py")):
            parts = list(path.relative_to(base).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join([root_package, *parts])] = path
    return out


def private_imports(modules: dict[str, Path]) -> list[tuple[str, int, str, str]]:
    """``(importer, line, imported module, name)`` of every private name one module imports from another."""
    found = []
    for importer, path in sorted(modules.items()):
        is_package = path.name == "__init__.py"
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
            if not isinstance(node, ast.ImportFrom):
                continue
            if node.level:
                base = importer.split(".") if is_package else importer.split(".")[:-1]
                base = base[: len(base) - (node.level - 1)]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module or ""
            if source.split(".")[0] not in {m.split(".")[0] for m in modules} or source == importer:
                continue
            found.extend((importer, node.lineno, source, a.name) for a in node.names if _is_private(a.name))
    return found


class NoPrivateNamesContract(Contract):
    """Modules of ``packages`` (default: the root packages) import no private name from another module."""

    type_name = "no_private_names"

    packages = fields.ListField(subfield=fields.StringField(), required=False)

    def check(self, graph: Any, verbose: bool, **kwargs: Any) -> ContractCheck:
        packages = list(self.packages or self.session_options["root_packages"])  # type: ignore[index]
        modules: dict[str, Path] = {}
        for package in packages:
            modules.update(module_files(package))
        found = private_imports(modules)
        return ContractCheck(kept=not found, metadata={"found": found})

    def render_broken_contract(self, check: ContractCheck) -> None:
        for importer, line, source, name in check.metadata["found"]:
            output.print_error(f"{importer}:{line} imports the private name {name} from {source}")
            output.new_line()
