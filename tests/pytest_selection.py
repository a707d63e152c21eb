"""How many tests each pytest invocation of bench/device_run.sh selects, evaluated on the CPU (for
tests/test_device_scripts.py). A selection that matches nothing on the GPU is only found there, after the call's
time is spent; here each invocation's files, ``-m gpu`` and every top-level ``or`` term of its ``-k`` are matched
against the collected tests with pytest's own keyword matching.

    python tests/pytest_selection.py < invocations.json
        stdin: [{"files": [...], "gpu": bool, "k": str or null}, ...]
        -> one JSON line: [{"total": int, "terms": {term: int}}, ...] in the same order
"""

import json
import sys

import pytest


def split_or(expr: str):
    """The top-level ``or`` terms of a -k expression (parentheses respected)."""
    terms, depth, start, i = [], 0, 0, 0
    while i < len(expr):
        c = expr[i]
        if c == "(":
            depth += 1
        elif c == ")":
            depth -= 1
        elif depth == 0 and expr.startswith(" or ", i):
            terms.append(expr[start:i].strip())
            start = i = i + 4
            continue
        i += 1
    terms.append(expr[start:].strip())
    return [t for t in terms if t]


class _Collector:
    def __init__(self):
        self.items = []

    def pytest_collection_modifyitems(self, items):
        self.items.extend(items)


def main(invocations):
    from _pytest.mark import KeywordMatcher
    from _pytest.mark.expression import Expression
    files = sorted({f for inv in invocations for f in inv["files"]})
    collector = _Collector()
    code = pytest.main(["--collect-only", "-qq", "-p", "no:cacheprovider", *files], plugins=[collector])
    if code not in (0, 5):
        sys.exit(f"collection failed ({code})")
    items = [(it.nodeid.split("::")[0], it.get_closest_marker("gpu") is not None, KeywordMatcher.from_item(it))
             for it in collector.items]

    def count(inv, expr):
        match = Expression.compile(expr).evaluate if expr else (lambda m: True)
        return sum(1 for path, gpu, m in items
                   if path in inv["files"] and (gpu or not inv["gpu"]) and match(m))
    return [{"total": count(inv, inv["k"]), "terms": {t: count(inv, t) for t in split_or(inv["k"] or "")}}
            for inv in invocations]


if __name__ == "__main__":
    result = main(json.load(sys.stdin))
    print(json.dumps(result))
