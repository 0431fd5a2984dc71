#!/usr/bin/env python3
"""Reports cycles between the source files of each crate under crates/.

A file uses another when it names a path into it: `crate::a::b`, `super::x`, `self::x`, or a
child module by name (`child::Item`), in `use` declarations (groups included) and in code. A
path through a re-export (`crate::Result` where lib.rs has `pub use error::Result`) counts as a
use of the file that defines the item, not of the one re-exporting it; the `use` itself is a
use of its target. Comments and string literals are ignored; a file's inline modules
(`mod tests { ... }`) belong to it. Exits 1 when any crate has a cycle (files that reach each
other), 0 otherwise. crates/cli/tests/module_graph.rs checks the same rule in `cargo test`.

    python3 scripts/module_cycles.py            # every crate
    python3 scripts/module_cycles.py --edges    # also print each crate's file graph
    python3 scripts/module_cycles.py --crates   # only print the crate graph (mermaid), from
                                                # the [dependencies] of crates/*/Cargo.toml
"""

import os
import re
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TOKEN = re.compile(r"[A-Za-z_][A-Za-z0-9_]*|::|\S")
IDENT = re.compile(r"[A-Za-z_]")
PREFIXES = ("crate", "super", "self")


def strip(text):
    """The text with comments, string and char literals replaced by spaces."""
    out = []
    i, n = 0, len(text)
    word = lambda k: k > 0 and (text[k - 1].isalnum() or text[k - 1] == "_")
    while i < n:
        c = text[i]
        raw = re.match(r'b?r(#*)"', text[i : i + 300]) if c in "br" and not word(i) else None
        if text.startswith("//", i):
            j = text.find("\n", i)
            i = n if j < 0 else j
        elif text.startswith("/*", i):
            depth, i = 1, i + 2
            while i < n and depth:
                if text.startswith("/*", i):
                    depth, i = depth + 1, i + 2
                elif text.startswith("*/", i):
                    depth, i = depth - 1, i + 2
                else:
                    i += 1
            out.append(" ")
        elif raw:
            end = '"' + raw.group(1)
            j = text.find(end, i + raw.end())
            i = n if j < 0 else j + len(end)
            out.append(" ")
        elif c == '"' or (text.startswith('b"', i) and not word(i)):
            i += 2 if c == "b" else 1
            while i < n and text[i] != '"':
                i += 2 if text[i] == "\\" else 1
            i += 1
            out.append(" ")
        elif c == "'":
            m = re.match(r"'(\\.[^']{0,9}|[^\\'])'", text[i : i + 16])
            if m:
                i += m.end()
                out.append(" ")
            else:  # a lifetime or a label
                out.append(c)
                i += 1
        else:
            out.append(c)
            i += 1
    return "".join(out)


def file_module(src, path):
    """The module path of a source file: lib.rs/main.rs is (), a/mod.rs and a.rs are (a,)."""
    rel = os.path.relpath(path, src)[: -len(".rs")].split(os.sep)
    if rel in (["lib"], ["main"]):
        return ()
    if rel[-1] == "mod":
        rel = rel[:-1]
    return tuple(rel)


def scan(mod, toks):
    """(the module each token is in, its index) for every token of a file."""
    stack, depth = [], 0
    for k, t in enumerate(toks):
        if t == "mod" and k + 2 < len(toks) and toks[k + 2] == "{":
            stack.append((toks[k + 1], depth + 1))
        if t == "{":
            depth += 1
        elif t == "}":
            depth -= 1
            while stack and stack[-1][1] > depth:
                stack.pop()
        yield mod + tuple(s for s, _ in stack), k


def use_tree(toks, i, prefix=()):
    """The (path, bound name) pairs of the use tree at toks[i], and the index after it."""
    out, path = [], list(prefix)
    while i < len(toks):
        t = toks[i]
        if t == "{":
            i += 1
            while i < len(toks) and toks[i] != "}":
                if toks[i] == ",":
                    i += 1
                    continue
                sub, j = use_tree(toks, i, tuple(path))
                out += sub
                i = max(j, i + 1)
            return out, i + 1
        if t == "*":
            return out + [(path + ["*"], None)], i + 1
        if not IDENT.match(t):
            return out, i
        path.append(t)
        i += 1
        if i < len(toks) and toks[i] == "::":
            i += 1
            continue
        name = t
        if t == "self" and len(path) > 1:
            path.pop()
            name = path[-1]
        if i + 1 < len(toks) and toks[i] == "as":
            name = toks[i + 1]
            i += 2
        return out + [(path, None if name == "_" else name)], i
    return out, i


def expr_path(toks, i):
    """The paths named at toks[i] in code (a use tree in a `use`), and the index after them."""
    if i > 0 and toks[i - 1] == "use":
        return use_tree(toks, i)
    path = [toks[i]]
    i += 1
    while i + 1 < len(toks) and toks[i] == "::" and IDENT.match(toks[i + 1]):
        path.append(toks[i + 1])
        i += 2
    return [(path, None)], i


class Crate:
    def __init__(self, crate_dir):
        src = os.path.join(crate_dir, "src")
        self.src = src
        self.files = {}  # module -> file
        for dirpath, _, names in os.walk(src):
            for name in names:
                if name.endswith(".rs"):
                    path = os.path.join(dirpath, name)
                    self.files[file_module(src, path)] = path
        self.tokens = {}
        self.modules = dict(self.files)  # every module, inline ones too -> its file
        self.children = {}  # module -> names of its child modules
        for mod, path in self.files.items():
            with open(path, encoding="utf-8") as f:
                toks = TOKEN.findall(strip(f.read()))
            self.tokens[mod] = toks
            if mod:
                self.children.setdefault(mod[:-1], set()).add(mod[-1])
            for here, k in scan(mod, toks):
                if toks[k] == "mod" and k + 2 < len(toks) and toks[k + 2] in ("{", ";"):
                    self.children.setdefault(here, set()).add(toks[k + 1])
                    if toks[k + 2] == "{":
                        self.modules[here + (toks[k + 1],)] = path
        # names bound by `use` in each module: module -> {name: (where the use is, path)}
        self.aliases = {}
        for mod, toks in self.tokens.items():
            for here, k in scan(mod, toks):
                if toks[k] == "use":
                    bound = self.aliases.setdefault(here, {})
                    for p, name in use_tree(toks, k + 1)[0]:
                        if name is not None:
                            bound[name] = (here, p)

    def local(self, here, path):
        return bool(path) and (path[0] in PREFIXES or path[0] in self.children.get(here, ()))

    def resolve(self, here, path, depth=0):
        """The module defining what `path` names from module `here` (following re-exports), or
        None when that is outside the crate."""
        if depth > 32 or not self.local(here, path):
            return None
        cur, segs = list(here), list(path)
        while segs and segs[0] in PREFIXES:
            s = segs.pop(0)
            if s == "crate":
                cur = []
            elif s == "super":
                if not cur:
                    return None
                cur.pop()
        while segs and tuple(cur + [segs[0]]) in self.modules:
            cur.append(segs.pop(0))
        at = tuple(cur)
        if at not in self.modules:
            return None
        bound = self.aliases.get(at, {})
        if segs and segs[0] in bound:
            use_at, target = bound[segs[0]]
            if not self.local(use_at, target):
                return None  # a name the module imports from another crate
            return self.resolve(use_at, list(target) + segs[1:], depth + 1)
        return at

    def edges(self):
        """file -> the files it uses."""
        out = {path: set() for path in self.files.values()}
        for mod, toks in self.tokens.items():
            path, after = self.files[mod], 0
            for here, k in scan(mod, toks):
                if k < after or not self.local(here, [toks[k]]):
                    continue
                if k + 1 >= len(toks) or toks[k + 1] != "::":
                    continue
                if k > 0 and toks[k - 1] in ("::", "."):
                    continue
                paths, after = expr_path(toks, k)
                for p, _ in paths:
                    target = self.resolve(here, [s for s in p if s != "*"])
                    if target is not None and self.modules[target] != path:
                        out[path].add(self.modules[target])
        return out


def cycles(edges):
    """The strongly connected components of more than one file (Tarjan)."""
    index, low, on, stack, out = {}, {}, set(), [], []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(edges[v]):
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
            if len(comp) > 1:
                out.append(sorted(comp))

    sys.setrecursionlimit(10000)
    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def crate_graph():
    """crate -> the workspace crates its [dependencies] name."""
    crates = os.path.join(ROOT, "crates")
    names = sorted(
        n for n in os.listdir(crates) if os.path.isfile(os.path.join(crates, n, "Cargo.toml"))
    )
    graph = {}
    for name in names:
        with open(os.path.join(crates, name, "Cargo.toml"), encoding="utf-8") as f:
            text = f.read()
        deps = text.split("[dependencies]", 1)[1].split("\n[", 1)[0] if "[dependencies]" in text else ""
        graph[name] = [d for d in names if re.search(rf"^{re.escape(d)}(\.workspace|\s*=)", deps, re.M)]
    return graph


def main():
    if "--crates" in sys.argv[1:]:
        print("graph TD")
        for name, deps in crate_graph().items():
            print(f"  {name} --> {' & '.join(deps)}" if deps else f"  {name}")
        return 0
    show = "--edges" in sys.argv[1:]
    crates = os.path.join(ROOT, "crates")
    found = False
    for name in sorted(os.listdir(crates)):
        crate_dir = os.path.join(crates, name)
        if not os.path.isdir(os.path.join(crate_dir, "src")):
            continue
        crate = Crate(crate_dir)
        edges = crate.edges()
        rel = lambda p: os.path.relpath(p, crate.src)
        if show:
            print(f"{name}:")
            for v in sorted(edges):
                if edges[v]:
                    print(f"  {rel(v)} -> {', '.join(sorted(rel(w) for w in edges[v]))}")
        for comp in cycles(edges):
            found = True
            print(f"{name}: cycle among {', '.join(rel(p) for p in comp)}")
            for v in comp:
                inner = sorted(rel(w) for w in edges[v] if w in comp)
                print(f"  {rel(v)} uses {', '.join(inner)}")
    if not found:
        print("no module cycles")
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main())
