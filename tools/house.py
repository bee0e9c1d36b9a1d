#!/usr/bin/env python3
"""The house's rules, checked from the source (docs/ARCHITECTURE.md, "The house").

The file-level import graph: each `use crate::...`, `use super::...`,
`use self::...`, each inline `crate::`/`super::` path and each `mod x;` of a
file is an arrow to the file that defines the name (re-exports are followed
to the defining file; a name no file defines, such as an enum variant, points
at the module's own file). Cross-crate paths (`ewam_kernels::`, `crate::kernels`
from the engine) cannot close a cycle and are not drawn.

Rules:
  1. no cycle of arrows through more than 3 files;
  2. no library file imports the command folder (`src/commands/`) or the
     server's transport (`src/serve/transport/`); `src/lib.rs` only declares;
  3. the kernel crate names no model (no `ewam`, `qwen`, `wan`, `vae` in its
     code outside comments, the crate's own name aside);
  4. no function in `src/` or `kernels/` over 150 lines and no top-level
     `src/*.rs` file over 800 lines.

Usage: tools/house.py [--graph] [--root DIR]. Exit 1 with each breach named.
"""

import argparse
import os
import re
import sys

MAX_CYCLE = 3
MAX_FN_LINES = 150
MAX_TOP_FILE_LINES = 800
COMMANDS = "src/commands/"
TRANSPORT = "src/serve/transport/"
MODEL_WORDS = re.compile(r"\b\w*(ewam|qwen|wan_|_wan|vae)\w*\b", re.I)
CRATES = {"src": "src/lib.rs", "kernels": "kernels/lib.rs"}
EXTERN = {"ewam_kernels": "kernels"}  # how the engine names the kernel crate


def strip(text):
    """Comments, strings and char literals replaced by spaces (lines kept)."""
    out, i, n = [], 0, len(text)
    while i < n:
        c = text[i]
        if text.startswith("//", i):
            j = text.find("\n", i)
            j = n if j < 0 else j
            out.append(" " * (j - i))
            i = j
        elif text.startswith("/*", i):
            depth, j = 1, i + 2
            while j < n and depth:
                if text.startswith("/*", j):
                    depth, j = depth + 1, j + 2
                elif text.startswith("*/", j):
                    depth, j = depth - 1, j + 2
                else:
                    j += 1
            out.append(re.sub(r"[^\n]", " ", text[i:j]))
            i = j
        elif c == "r" and re.match(r'r#*"', text[i:i + 8]) and not re.match(r"\w", text[i - 1:i] or " "):
            hashes = re.match(r'r(#*)"', text[i:]).group(1)
            end = text.find('"' + hashes, i + 2 + len(hashes))
            j = n if end < 0 else end + 1 + len(hashes)
            out.append(re.sub(r"[^\n]", " ", text[i:j]))
            i = j
        elif c == '"':
            j = i + 1
            while j < n and text[j] != '"':
                j += 2 if text[j] == "\\" else 1
            out.append(re.sub(r"[^\n]", " ", text[i:j + 1]))
            i = j + 1
        elif c == "'" and (re.match(r"'(\\.|[^\\'])'", text[i:i + 4]) or text.startswith("'\\u{", i)):
            j = text.find("'", i + 2) + 1
            out.append(" " * (j - i))
            i = j
        else:
            out.append(c)
            i += 1
    return "".join(out)


class File:
    def __init__(self, root, rel):
        self.rel = rel
        self.raw = open(os.path.join(root, rel), encoding="utf-8").read()
        self.code = strip(self.raw)
        crate = rel.split("/")[0]
        self.crate = crate
        parts = rel[len(crate) + 1:-3].split("/")
        if parts[-1] in ("lib", "mod", "main"):
            parts = parts[:-1]
        self.module = tuple(parts)
        self.names = set()  # items defined here
        self.reexports = {}  # name -> (absolute path tuple)
        self.globs = []  # absolute module paths re-exported with *
        self.children = []  # `mod x;`
        self.refs = []  # (absolute path tuple, line)


def tree_paths(tree):
    """`a::{b, c::{d as e}, self}` -> [(segments, alias)]."""
    tree = tree.strip()
    m = re.match(r"^((?:[\w]+\s*::\s*)*)\{(.*)\}$", tree, re.S)
    if m:
        prefix = [s.strip() for s in m.group(1).split("::") if s.strip()]
        inner, depth, cur, parts = m.group(2), 0, "", []
        for ch in inner:
            if ch == "{":
                depth += 1
            elif ch == "}":
                depth -= 1
            if ch == "," and depth == 0:
                parts.append(cur)
                cur = ""
            else:
                cur += ch
        parts.append(cur)
        out = []
        for p in parts:
            if p.strip():
                for segs, alias in tree_paths(p):
                    out.append((prefix + segs, alias))
        return out
    alias = None
    am = re.match(r"^(.*?)\s+as\s+(\w+)$", tree, re.S)
    if am:
        tree, alias = am.group(1), am.group(2)
    return [([s.strip() for s in tree.split("::") if s.strip()], alias)]


ITEM = re.compile(
    r"^\s*(?:pub(?:\([^)]*\))?\s+)?(?:(?:const|async|unsafe|extern\s+\"C\")\s+)*"
    r"(fn|struct|enum|trait|type|const|static|mod|union|macro_rules!)\s*(\w+)",
    re.M,
)


def scan(f):
    code = f.code
    # inline module blocks: positions -> module path
    spans = []  # (start, end, path)
    for m in re.finditer(r"\bmod\s+(\w+)\s*\{", code):
        depth, j = 1, m.end()
        while j < len(code) and depth:
            depth += {"{": 1, "}": -1}.get(code[j], 0)
            j += 1
        spans.append((m.start(), j, m.group(1)))

    def module_at(pos):
        path = list(f.module)
        for s, e, name in spans:
            if s <= pos < e:
                path.append(name)
        return path

    def absolute(segs, pos):
        here = module_at(pos)
        if not segs:
            return None
        if segs[0] == "crate":
            return [f.crate] + segs[1:]
        if segs[0] in EXTERN:
            return [EXTERN[segs[0]]] + segs[1:]
        if segs[0] in ("super", "self"):
            cur = list(here)
            while segs and segs[0] in ("super", "self"):
                if segs[0] == "super":
                    cur = cur[:-1]
                segs = segs[1:]
            return [f.crate] + cur + segs
        return None

    top_level = [(m.group(1), m.group(2), m.start()) for m in ITEM.finditer(code)]
    for kind, name, pos in top_level:
        if not module_at(pos)[len(f.module):]:
            f.names.add(name)
        if kind == "mod" and re.match(r"\s*;", code[code.find(name, pos) + len(name):][:5]) and not module_at(pos)[len(f.module):]:
            f.children.append(name)
    for m in re.finditer(r"(?:^|[\s;{}])((?:pub(?:\([^)]*\))?\s+)?use)\s+([^;]+);", code):
        is_pub = m.group(1).startswith("pub")
        pos = m.start(2)
        inline = module_at(pos)[len(f.module):]
        line = code.count("\n", 0, pos) + 1
        for segs, alias in tree_paths(m.group(2)):
            if segs and segs[-1] == "self":
                segs = segs[:-1]
            ab = absolute(segs, pos)
            if ab is None:
                # a local name from an earlier `use`/mod: relative paths are
                # rare here; `use foo::Bar` with foo a child module
                if segs and segs[0] in f.children:
                    ab = [f.crate] + list(f.module) + segs
                elif is_pub and not module_at(pos)[len(f.module):]:
                    f.reexports[alias or segs[-1]] = ("extern",) + tuple(segs)
                    continue
                else:
                    continue
            f.refs.append((tuple(ab), line))
            if is_pub and not inline:
                if ab[-1] == "*":
                    f.globs.append(tuple(ab[:-1]))
                else:
                    f.reexports[alias or ab[-1]] = tuple(ab)
    for m in re.finditer(r"(?<![\w:])((?:crate|super|self)(?:\s*::\s*\w+)+)", code):
        pre = code[max(0, m.start() - 200):m.start()]
        if re.search(r"\buse\s+[^;]*$", pre):
            continue
        segs = [s.strip() for s in m.group(1).split("::")]
        ab = absolute(segs, m.start())
        if ab:
            f.refs.append((tuple(ab), code.count("\n", 0, m.start()) + 1))


class House:
    def __init__(self, root):
        self.root = root
        self.files = {}
        for crate in CRATES:
            for dirpath, _, names in os.walk(os.path.join(root, crate)):
                for n in names:
                    if n.endswith(".rs"):
                        rel = os.path.relpath(os.path.join(dirpath, n), root)
                        if rel == "src/main.rs":
                            continue
                        self.files[rel] = File(root, rel)
        self.by_module = {}
        for f in self.files.values():
            self.by_module[(f.crate,) + f.module] = f
            scan(f)

    def resolve(self, path, depth=0):
        """The file that defines `path` (a tuple starting with the crate)."""
        if depth > 20:
            return None
        crate = path[0]
        if crate not in CRATES:
            return None
        cur = self.by_module.get((crate,))
        if cur is None:
            return None
        mod = (crate,)
        for i, seg in enumerate(path[1:], 1):
            nxt = self.by_module.get(mod + (seg,))
            if nxt is not None:
                cur, mod = nxt, mod + (seg,)
                continue
            if seg == "*":
                return cur
            if seg in cur.reexports:
                target = cur.reexports[seg] + tuple(path[i + 1:])
                return self.resolve(target, depth + 1)
            if seg in cur.names:
                return cur
            for g in cur.globs:
                hit = self.resolve(g + (seg,) + tuple(path[i + 1:]), depth + 1)
                if hit is not None and hit is not self.by_module.get(g):
                    return hit
            return cur
        return cur

    def arrows(self):
        edges = {rel: {} for rel in self.files}
        for f in self.files.values():
            for child in f.children:
                g = self.by_module.get((f.crate,) + f.module + (child,))
                if g is not None:
                    edges[f.rel].setdefault(g.rel, "mod " + child)
            for path, line in f.refs:
                g = self.resolve(path)
                if g is not None and g is not f:
                    edges[f.rel].setdefault(g.rel, "%s:%d %s" % (f.rel, line, "::".join(path)))
        return edges


def sccs(edges):
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]
    sys.setrecursionlimit(10000)

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in edges[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            out.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def long_cycle(edges, comp, budget=2_000_000):
    """A simple cycle through more than MAX_CYCLE files in `comp`, or None."""
    members = set(comp)
    order = {v: i for i, v in enumerate(comp)}
    steps = [0]
    for s in comp:
        path, seen = [s], {s}

        def dfs(v):
            steps[0] += 1
            if steps[0] > budget:
                raise RuntimeError("cycle search over budget in " + ", ".join(comp))
            for w in sorted(edges[v]):
                if w not in members or order[w] < order[s]:
                    continue
                if w == s and len(path) > MAX_CYCLE:
                    return list(path)
                if w not in seen:
                    seen.add(w)
                    path.append(w)
                    hit = dfs(w)
                    if hit:
                        return hit
                    path.pop()
                    seen.discard(w)
            return None

        hit = dfs(s)
        if hit:
            return hit
    return None


def functions_over(f, limit):
    """(name, line, length) of each fn body longer than `limit` lines."""
    out = []
    code = f.code
    for m in re.finditer(r"\bfn\s+(\w+)[^;{]*\{", code):
        depth, j = 1, m.end()
        while j < len(code) and depth:
            depth += {"{": 1, "}": -1}.get(code[j], 0)
            j += 1
        start = code.count("\n", 0, m.start()) + 1
        end = code.count("\n", 0, j) + 1
        if end - start + 1 > limit:
            out.append((m.group(1), start, end - start + 1))
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--root", default=os.path.join(os.path.dirname(__file__), ".."))
    ap.add_argument("--graph", action="store_true", help="print every arrow")
    args = ap.parse_args()
    house = House(args.root)
    edges = house.arrows()
    breaches = []
    if args.graph:
        for v in sorted(edges):
            for w, why in sorted(edges[v].items()):
                print("%s -> %s   (%s)" % (v, w, why))
    for comp in sccs(edges):
        if len(comp) > MAX_CYCLE:
            cyc = long_cycle(edges, comp)
            if cyc:
                breaches.append(
                    "a cycle through %d files (in a circle of %d): %s"
                    % (len(cyc), len(comp), " -> ".join(cyc + [cyc[0]]))
                    + "".join("\n    %s -> %s: %s" % (a, b, edges[a][b]) for a, b in zip(cyc, cyc[1:] + cyc[:1]))
                )
    for v, out in sorted(edges.items()):
        if not v.startswith("src/") or v.startswith(COMMANDS) or v == "src/lib.rs":
            continue
        for w, why in out.items():
            if w.startswith(COMMANDS) or (w.startswith(TRANSPORT) and not v.startswith(TRANSPORT)):
                if w.startswith(TRANSPORT) and v.startswith("src/serve/") and why.startswith("mod "):
                    continue
                breaches.append("library file %s imports %s (%s)" % (v, w, why))
    for f in house.files.values():
        if f.crate == "kernels":
            for i, line in enumerate(f.code.split("\n"), 1):
                for m in MODEL_WORDS.finditer(line):
                    if m.group(0).lower() != "ewam_kernels":
                        breaches.append("kernel crate names a model: %s:%d `%s`" % (f.rel, i, m.group(0)))
        for name, line, n in functions_over(f, MAX_FN_LINES):
            breaches.append("function %s (%s:%d) is %d lines (at most %d)" % (name, f.rel, line, n, MAX_FN_LINES))
        if f.rel.count("/") == 1 and f.crate == "src":
            n = f.raw.count("\n")
            if n > MAX_TOP_FILE_LINES:
                breaches.append("top-level file %s is %d lines (at most %d)" % (f.rel, n, MAX_TOP_FILE_LINES))
    n_edges = sum(len(v) for v in edges.values())
    circles = [c for c in sccs(edges) if len(c) > 1]
    print(
        "house: %d files, %d arrows, %d circles (largest %d files)"
        % (len(edges), n_edges, len(circles), max([len(c) for c in circles] or [0]))
    )
    for b in breaches:
        print("  " + b)
    if breaches:
        print("house: %d breaches" % len(breaches))
        return 1
    print("house: every rule holds")
    return 0


if __name__ == "__main__":
    sys.exit(main())
