"""docs/method.md cites the method's paper and names only functions that exist (issue 11)."""

import importlib
import re
from pathlib import Path

DOCS = Path(__file__).resolve().parents[1] / "docs"


def _resolve(dotted: str):
    parts = dotted.split(".")
    for k in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:k]))
        except ImportError:
            continue
        for name in parts[k:]:
            obj = getattr(obj, name)
        return obj
    raise ImportError(dotted)


def test_method_md_cites_the_paper():
    text = (DOCS / "method.md").read_text()
    assert "YANG Shang, ZHOU Zhao-fa, LIU Xian-yi" in text
    assert "Fast star identification method based on common star" in text
    assert "10.3969/j.issn.1001-5078.2018.11.020" in text
    for eq in [*range(1, 9), 17, 25]:  # every equation group is mapped
        assert re.search(rf"\| eqs?\. [0-9-]*\b{eq}\b", text) or re.search(rf"\| eqs?\. {eq}\b", text), eq


def test_every_function_docs_name_exists():
    names = set()
    for doc in ("method.md", "api.md"):
        names |= set(re.findall(r"`(dzc(?:\.[A-Za-z_][A-Za-z0-9_]*)+)", (DOCS / doc).read_text()))
    assert len(names) > 20
    missing = []
    for name in sorted(names):
        try:
            _resolve(name)
        except (ImportError, AttributeError):
            missing.append(name)
    assert missing == []
