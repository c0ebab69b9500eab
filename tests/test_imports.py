"""Imports run one way: command line (_cli) -> commands (_commands) -> library.

Read from the source with ``ast`` (every import statement, also those inside functions), so
an import added to dodge a cycle at run time is caught too.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import jgranular

PACKAGE = Path(jgranular.__file__).parent
COMMAND_LINE = {"__main__", "_cli", "_commands"}


def _imports(path):
    """The jgranular modules that ``path`` imports (relative or absolute imports)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level == 1 or (node.level == 0 and (node.module or "").startswith("jgranular")):
                parts = (node.module or "").split(".")
                head = parts[1:] if node.level == 0 else parts
                if head and head[0]:
                    found.add(head[0])
                else:  # from . import x / from jgranular import x
                    found |= {a.name for a in node.names}
        elif isinstance(node, ast.Import):
            for a in node.names:
                parts = a.name.split(".")
                if parts[0] == "jgranular" and len(parts) > 1:
                    found.add(parts[1])
    return found


def _graph():
    modules = {p.stem: p for p in PACKAGE.glob("*.py")}
    return {m: (_imports(p) & set(modules)) - {m} for m, p in modules.items()}


def test_the_graph_is_read():
    g = _graph()
    # a parser that found nothing would pass every check below
    assert {"_commands", "_io"} <= g["_cli"] | g["_commands"]
    assert "_memory" in g["_simulate"] and "_pav" in g["_projection"]


def test_no_library_module_imports_the_command_line():
    g = _graph()
    bad = {m: sorted(d & COMMAND_LINE) for m, d in g.items()
           if m not in COMMAND_LINE and d & COMMAND_LINE}
    assert not bad, f"library modules import the command line: {bad}"
    assert "_cli" not in g["_commands"]


def test_the_import_graph_has_no_cycle():
    # `import jgranular` (the package's __init__) is left out: the front door imports every
    # module, and the modules that `import jgranular as jg` inside functions run after it
    g = {m: d - {"__init__"} for m, d in _graph().items() if m != "__init__"}
    state = {}

    def visit(m, path):
        state[m] = "open"
        for d in sorted(g[m]):
            if state.get(d) == "open":
                raise AssertionError(f"import cycle: {' -> '.join(path + [m, d])}")
            if d not in state:
                visit(d, path + [m])
        state[m] = "done"

    for m in sorted(g):
        if m not in state:
            visit(m, [])


def test_inverse_no_longer_exports_the_cli():
    from jgranular import inverse

    assert "cli_fit" not in inverse.__all__ and not hasattr(inverse, "cli_fit")


def test_the_api_reference_lists_the_whole_front_door():
    # every name jgranular/__init__.py exports is documented in docs/api.rst (Sphinx builds
    # it with warnings as errors in .ci/run)
    tree = ast.parse((PACKAGE / "__init__.py").read_text())
    names = {a.asname or a.name for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)
             for a in n.names}
    api = (PACKAGE.parent / "docs" / "api.rst").read_text()
    documented = set(re.findall(r"\.\. auto(?:function|class|data)?:: (\w+)", api))
    documented |= {m.split(".")[-1] for m in re.findall(r"\.\. automodule:: ([\w.]+)", api)}
    assert len(names) > 15
    assert names <= documented, f"not in docs/api.rst: {sorted(names - documented)}"
