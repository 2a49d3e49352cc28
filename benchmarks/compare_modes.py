"""Two outputs of ``benchmarks/modes.py`` side by side: are the accuracy columns identical, and
how did the latencies move?

For a change that must not alter behaviour (a refactoring): run ``modes.py`` with the same
arguments on the old and the new code (e.g. a ``git worktree`` of the old commit, one core each,
at the same time), then ``python benchmarks/compare_modes.py OLD.txt NEW.txt``. Prints, per
table row, the latency median and p95 of old and new with their ratio, every row whose other
columns differ, and a count. Figures, never pass/fail.
"""

from __future__ import annotations

import argparse
import re
import sys

LATENCY = (10, 11)  # the latency median and p95 columns of a modes.py table row
ROW = re.compile(r"^(ddca|hybrid|ipopt|baseline|truth|markers)")


def parse(path: str) -> dict[tuple[str, str], list[str]]:
    """``{(section, row name): cells}`` of every estimator row of a modes.py output: its text
    tables (stdout) or its markdown (``--out``)."""
    rows: dict[tuple[str, str], list[str]] = {}
    section = ""
    with open(path, encoding="utf-8") as fh:
        for line in fh:
            if line.startswith("## "):
                section = line[3:].strip()
            elif section and line.startswith("|"):  # a markdown table row
                cells = [c.strip() for c in line.strip().strip("|").split("|")]
                if ROW.match(cells[0]):
                    rows[(section, cells[0])] = cells
            elif section and ROW.match(line):
                cells = re.split(r"\s{2,}", line.strip())
                rows[(section, cells[0])] = cells
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("old")
    parser.add_argument("new")
    args = parser.parse_args(argv)
    old, new = parse(args.old), parse(args.new)
    differing = 0
    for key, a in old.items():
        b = new.get(key)
        if b is None:
            print(f"only in {args.old}: {key}")
            continue
        keep = [i for i in range(max(len(a), len(b))) if i not in LATENCY]
        if [a[i] for i in keep if i < len(a)] != [b[i] for i in keep if i < len(b)]:
            differing += 1
            print(f"DIFFERS {key}: {a} | {b}")
        try:
            (ma, pa), (mb, pb) = (float(a[i]) for i in LATENCY), (float(b[i]) for i in LATENCY)
        except (ValueError, IndexError):
            continue  # a row without latencies (truth, bound)
        print(f"{key[0][:36]:36s} {key[1]:18s} median {ma:8.3g} -> {mb:8.3g} ({mb / ma:4.2f}x)"
              f"  p95 {pa:8.3g} -> {pb:8.3g} ({pb / pa:4.2f}x)")  # fmt: skip
    print(f"{len(old)} rows, {differing} with other columns differing")
    return 0


if __name__ == "__main__":
    sys.exit(main())
