"""Size of parts of the code at a git revision: raw lines and code lines (the redesign's measure, issue 12).

Code lines are the lines holding a token other than a comment, a docstring or
nothing: what a change of layout (imports, docstrings, formatting) does not move.

Usage: ``python bench/code_lines.py REV PATH [PATH ...]``, e.g.
``python bench/code_lines.py HEAD backend/afm/targets backend/afm/plans/supervisor.py`` (the supervisor was
``backend/afm/protocols/supervisor.py`` before the plans were named so).
"""

from __future__ import annotations

import ast
import io
import subprocess
import sys
import tokenize

_SKIP = {tokenize.COMMENT, tokenize.NL, tokenize.NEWLINE, tokenize.INDENT, tokenize.DEDENT, tokenize.ENDMARKER}


def code_lines(src: str) -> int:
    """Lines of ``src`` with a token that is not a comment or a docstring."""
    docs: set[int] = set()
    for node in ast.walk(ast.parse(src)):
        if isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef) and node.body:
            first = node.body[0]
            if (
                isinstance(first, ast.Expr)
                and isinstance(first.value, ast.Constant)
                and isinstance(first.value.value, str)
            ):
                docs.update(range(first.lineno, first.end_lineno + 1))
    lines: set[int] = set()
    for tok in tokenize.generate_tokens(io.StringIO(src).readline):
        if tok.type not in _SKIP:
            lines.update(r for r in range(tok.start[0], tok.end[0] + 1) if r not in docs)
    return len(lines)


def files(rev: str, path: str) -> list[str]:
    out = subprocess.run(["git", "ls-tree", "-r", "--name-only", rev, path], capture_output=True, text=True)
    if out.returncode != 0:
        raise SystemExit(f"code_lines: {rev} is not a revision of this repository ({out.stderr.strip()})")
    found = [f for f in out.stdout.split() if f.endswith(".py")]
    if not found:
        raise SystemExit(f"code_lines: no Python file under {path} at {rev}")
    return found


def main() -> None:
    if len(sys.argv) < 3:
        raise SystemExit("usage: python bench/code_lines.py REV PATH [PATH ...]")
    rev, paths = sys.argv[1], sys.argv[2:]
    for path in paths:
        raw = code = 0
        for f in files(rev, path):
            src = subprocess.run(["git", "show", f"{rev}:{f}"], capture_output=True, text=True, check=True).stdout
            raw += src.count("\n")
            code += code_lines(src)
        print(f"{rev} {path}: {raw} lines, {code} code lines")


if __name__ == "__main__":
    main()
