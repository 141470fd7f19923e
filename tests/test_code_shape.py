"""Size limits of the product code (docs/architecture.md): a module over MAX_MODULE_LINES lines or a
function over MAX_FUNCTION_LINES lines needs a reason written in it, as a comment line starting
with `# size:` (for a function: inside its body or on the line above it; for a module: anywhere at
the top level). Long orchestration should read as a list of named steps instead.
"""
from __future__ import annotations

import ast
from pathlib import Path

from test_layers import ROOT, source_modules

MAX_MODULE_LINES = 600
MAX_FUNCTION_LINES = 80
MARK = "# size:"


def _has_mark(lines: list[str], first: int, last: int) -> bool:
    return any(line.strip().startswith(MARK) for line in lines[max(first - 2, 0):last])


def oversized(root: Path = ROOT) -> list[str]:
    out = []
    for mod, path in source_modules(root).items():
        text = path.read_text()
        lines = text.splitlines()
        if len(lines) > MAX_MODULE_LINES and not any(line.startswith(MARK) for line in lines):
            out.append(f"{path.relative_to(root)}: module of {len(lines)} lines (limit {MAX_MODULE_LINES})")
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                first = min([node.lineno] + [d.lineno for d in node.decorator_list])
                n = (node.end_lineno or node.lineno) - first + 1
                if n > MAX_FUNCTION_LINES and not _has_mark(lines, first, node.end_lineno or first):
                    out.append(f"{path.relative_to(root)}:{node.lineno}: {mod}.{node.name} is {n} lines "
                               f"(limit {MAX_FUNCTION_LINES})")
    return out


def test_the_check_sees_a_long_function(tmp_path: Path) -> None:
    (tmp_path / "geometry").mkdir()
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_FUNCTION_LINES))
    (tmp_path / "geometry" / "a.py").write_text(f"def f():\n{body}\n\n\ndef g():\n    # size: a reason\n{body}\n")
    got = oversized(tmp_path)
    assert len(got) == 1 and "geometry.a.f " in got[0]


def test_no_module_or_function_over_the_limits_without_a_reason() -> None:
    bad = oversized()
    assert not bad, "too long, with no `# size:` reason:\n" + "\n".join(bad)
