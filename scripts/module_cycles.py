#!/usr/bin/env python3
"""Module import circles in a crate (issue 28: layers point down). Reads every src/**/*.rs of
CRATE_DIR outside a trailing `#[cfg(test)] mod tests`, comments dropped, and takes a
top-level module's uses from its `crate::x` paths (also inside `crate::{x, y}`) and its
children's `super::` paths; prints each module's uses, the 2-cycles and the strongly
connected components of more than one module. A regex, not a parser.
Run: python3 scripts/module_cycles.py CRATE_DIR  (e.g. crates/control)"""
import re, sys, os
root = sys.argv[1]
src = os.path.join(root, 'src')
mods = {}
for dp, _, fs in os.walk(src):
    for f in fs:
        if f.endswith('.rs'):
            p = os.path.join(dp, f)
            rel = os.path.relpath(p, src)[:-3]
            parts = rel.split(os.sep)
            if parts[-1] in ('mod',):
                parts = parts[:-1]
            if parts == ['lib'] or parts == ['main']:
                name = 'crate'
            else:
                name = '::'.join(parts)
            mods[name] = p
top = lambda m: m.split('::')[0]
edges = {}
def strip_tests(text):
    # drop #[cfg(test)] mod tests { ... } blocks (roughly: from the cfg(test) line to end if it's a trailing mod)
    m = re.search(r'#\[cfg\(test\)\]\n(pub(\(crate\))? )?mod tests', text)
    return text if m is None else text[:m.start()]
for name, p in mods.items():
    t = strip_tests(open(p).read())
    t = re.sub(r'//[^\n]*', '', t)
    deps = set()
    for m in re.finditer(r'\bcrate::\{([^}]*)\}', t):
        for x in re.findall(r'(?:^|,)\s*([a-z_][a-z0-9_]*)', m.group(1)):
            deps.add(x)
    for m in re.finditer(r'\bcrate::([a-z_][a-z0-9_]*)', t):
        deps.add(m.group(1))
    parent = name.split('::')[:-1]
    for m in re.finditer(r'\bsuper::([a-z_][a-z0-9_]*|\{[^}]*\})', t):
        if parent:
            # super:: from a child refers to parent module items
            deps.add(parent[0])
    deps = {d for d in deps if any(top(k) == d for k in mods)}
    me = top(name) if name != 'crate' else 'crate'
    deps.discard(me)
    edges.setdefault(me, set()).update(deps)
edges.pop('crate', None)
for a in sorted(edges):
    print(f"{a} -> {', '.join(sorted(edges[a]))}")
cyc = [(a, b) for a in edges for b in edges[a] if a < b and a in edges.get(b, ())]
print('2-cycles:', cyc or 'none')
# SCCs
idx = {}; low = {}; st = []; on = set(); out = []; c = [0]
def sc(v):
    idx[v] = low[v] = c[0]; c[0] += 1; st.append(v); on.add(v)
    for w in edges.get(v, ()):
        if w not in idx: sc(w); low[v] = min(low[v], low[w])
        elif w in on: low[v] = min(low[v], idx[w])
    if low[v] == idx[v]:
        comp = []
        while True:
            w = st.pop(); on.discard(w); comp.append(w)
            if w == v: break
        if len(comp) > 1: out.append(sorted(comp))
for v in list(edges): 
    if v not in idx: sc(v)
print('cycles (SCC>1):', out or 'none')
