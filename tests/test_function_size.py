"""The size rule of src/dzc (issue 11): no function longer than 80 lines or with more than 8
parameters, unless its docstring says why (a paragraph starting ``Size exemption:``).

Lines are counted from ``def`` to the function's last line (docstring included); parameters
exclude ``self``/``cls``.  No folder is exempt.
"""

import ast
from pathlib import Path

import dzc

SRC = Path(dzc.__file__).parent
MAX_LINES = 80
MAX_PARAMS = 8
EXEMPTION = "Size exemption:"


def _functions():
    for path in sorted(SRC.rglob("*.py")):
        rel = path.relative_to(SRC)
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                yield rel, node


def _size(node) -> tuple[int, int]:
    a = node.args
    params = [*a.posonlyargs, *a.args, *a.kwonlyargs] + [x for x in (a.vararg, a.kwarg) if x is not None]
    if params and params[0].arg in ("self", "cls"):
        params = params[1:]
    return node.end_lineno - node.lineno + 1, len(params)


def test_no_function_is_too_long_or_takes_too_many_parameters():
    offenders = []
    for rel, node in _functions():
        lines, params = _size(node)
        if (lines > MAX_LINES or params > MAX_PARAMS) and EXEMPTION not in (ast.get_docstring(node) or ""):
            offenders.append(f"{rel}:{node.lineno} {node.name}: {lines} lines, {params} parameters")
    assert offenders == []


def test_the_rule_sees_what_it_should():
    # the counter itself, on code whose size is known
    tree = ast.parse("class A:\n    def f(self, a, b, *c, d, **e):\n        pass\n" + "def g():\n" + "    x = 1\n" * 90)
    f, g = sorted((n for n in ast.walk(tree) if isinstance(n, ast.FunctionDef)), key=lambda n: n.name)
    assert _size(f) == (2, 5)
    assert _size(g) == (91, 0)
    # every exemption gives a reason, not just the marker
    for rel, node in _functions():
        doc = ast.get_docstring(node) or ""
        if EXEMPTION in doc:
            reason = doc.split(EXEMPTION, 1)[1].strip()
            assert len(reason) > 40, f"{rel}:{node.lineno} {node.name}: exemption without a reason"
