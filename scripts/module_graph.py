#!/usr/bin/env python3
"""The module graph of every crate in the workspace, and its circles.

    python3 scripts/module_graph.py            # each crate's edges, then any circle
    python3 scripts/module_graph.py --check    # exit 1 if a crate's modules import in a circle

A module's edges are the crate's other top-level modules it names, in code
or tests, as `crate::NAME` (in `use` or in a path), `super::NAME` from a
file one level down, or `use NAME::` at a crate root's module. Doc comments
and string literals are left out. The crate root (lib.rs/main.rs) may name
every module; a circle is a cycle among the modules themselves. The crates'
own dependencies cannot form a circle: cargo refuses them.
"""

import re
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def members():
    ws = tomllib.loads((ROOT / "Cargo.toml").read_text())
    for m in ws["workspace"]["members"]:
        yield ROOT / m


def strip(text: str) -> str:
    """Code without comments and string literals."""
    text = re.sub(r"//[^\n]*", "", text)
    text = re.sub(r'r#*"(?:.|\n)*?"#*', '""', text)
    text = re.sub(r'"(?:\\.|[^"\\])*"', '""', text)
    return text


def grouped(code: str, root: str):
    """The first names in `root::{a, b::c, d::{e}}` groups."""
    names = set()
    for m in re.finditer(r"\b" + root + r"::\{", code):
        depth, i, part, parts = 1, m.end(), "", []
        while i < len(code) and depth:
            ch = code[i]
            if ch == "{":
                depth += 1
            elif ch == "}":
                depth -= 1
            if depth == 1 and ch == ",":
                parts.append(part)
                part = ""
            elif depth >= 1:
                part += ch
            i += 1
        parts.append(part)
        for p in parts:
            w = re.match(r"\s*(?:r#)?(\w+)", p)
            if w:
                names.add(w.group(1))
    return names


def crate_modules(src: Path):
    """Top-level module name → the files of that module (and its children)."""
    mods = {}
    for f in sorted(src.rglob("*.rs")):
        rel = f.relative_to(src)
        if rel.parts[0] == "bin" or rel.name in ("lib.rs", "main.rs") and len(rel.parts) == 1:
            continue
        top = rel.parts[0].removesuffix(".rs")
        mods.setdefault(top, []).append(f)
    return mods


def edges(mods):
    names = set(mods)
    graph = {m: set() for m in mods}
    for m, files in mods.items():
        for f in files:
            code = strip(f.read_text())
            found = set(re.findall(r"\bcrate::(?:r#)?(\w+)", code)) | grouped(code, "crate")
            # `super::x` from a top-level module file is the crate root's x.
            if f.name != "mod.rs" and f.parent.name == "src":
                found |= set(re.findall(r"\bsuper::(?:r#)?(\w+)", code)) | grouped(code, "super")
            for n in found:
                if n in names and n != m:
                    graph[m].add(n)
    return graph


def cycles(graph):
    """Every elementary cycle reachable, found by depth-first search (small graphs)."""
    out, seen = [], set()

    def dfs(start, node, path):
        for nxt in sorted(graph[node]):
            if nxt == start:
                cyc = path[:]
                key = frozenset(cyc)
                if key not in seen:
                    seen.add(key)
                    out.append(cyc + [start])
            elif nxt not in path and nxt > start:
                dfs(start, nxt, path + [nxt])

    for s in sorted(graph):
        dfs(s, s, [s])
    return out


def main() -> int:
    check = "--check" in sys.argv
    bad = 0
    for crate in members():
        src = crate / "src"
        if not src.is_dir():
            continue
        mods = crate_modules(src)
        graph = edges(mods)
        found = cycles(graph)
        if not check:
            print(f"{crate.relative_to(ROOT)}:")
            for m in sorted(graph):
                print(f"  {m} -> {', '.join(sorted(graph[m])) or '-'}")
        for c in found:
            bad += 1
            print(f"{crate.relative_to(ROOT)}: modules import in a circle: {' -> '.join(c)}")
    if check and not bad:
        print(f"no module imports in a circle ({len(list(members()))} crates)")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
