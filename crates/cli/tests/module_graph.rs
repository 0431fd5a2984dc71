//! No crate of the workspace has a cycle between its source files: when file A uses file B,
//! nothing B uses (directly or further on) uses A. `scripts/module_cycles.py` applies the same
//! rule from the command line (and prints each crate's file graph with `--edges`).
//!
//! A file uses another when it names a path into it: `crate::a::b`, `super::x`, `self::x`, or a
//! child module by name (`child::Item`), in `use` declarations (groups included) and in code. A
//! path through a re-export (`crate::Result` where lib.rs has `pub use error::Result`) is a use
//! of the file that defines the item, not of the one re-exporting it; the `use` itself is a use
//! of its target. Comments and string literals are ignored; a file's inline modules
//! (`mod tests { ... }`) belong to it.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};

type Module = Vec<String>;
type Graph = BTreeMap<PathBuf, BTreeSet<PathBuf>>;

const PREFIXES: [&str; 3] = ["crate", "super", "self"];

/// The text with comments, string and char literals replaced by spaces.
fn strip(text: &str) -> String {
    let c: Vec<char> = text.chars().collect();
    let n = c.len();
    let word = |k: usize| k > 0 && (c[k - 1].is_alphanumeric() || c[k - 1] == '_');
    let at = |k: usize, s: &str| s.chars().enumerate().all(|(j, x)| c.get(k + j) == Some(&x));
    let mut out = String::with_capacity(n);
    let mut i = 0;
    while i < n {
        // a raw string: r"..", r#".."#, br".."
        let raw = if (c[i] == 'r' || at(i, "br")) && !word(i) {
            let mut k = i + if c[i] == 'b' { 2 } else { 1 };
            let hashes = (k..n).take_while(|&j| c[j] == '#').count();
            k += hashes;
            (c.get(k) == Some(&'"')).then_some((k + 1, hashes))
        } else {
            None
        };
        if at(i, "//") {
            while i < n && c[i] != '\n' {
                i += 1;
            }
        } else if at(i, "/*") {
            let mut depth = 1;
            i += 2;
            while i < n && depth > 0 {
                if at(i, "/*") {
                    depth += 1;
                    i += 2;
                } else if at(i, "*/") {
                    depth -= 1;
                    i += 2;
                } else {
                    i += 1;
                }
            }
            out.push(' ');
        } else if let Some((start, hashes)) = raw {
            let end: String = std::iter::once('"')
                .chain(std::iter::repeat_n('#', hashes))
                .collect();
            i = (start..n)
                .find(|&k| at(k, &end))
                .map_or(n, |k| k + end.len());
            out.push(' ');
        } else if c[i] == '"' || (at(i, "b\"") && !word(i)) {
            i += if c[i] == 'b' { 2 } else { 1 };
            while i < n && c[i] != '"' {
                i += if c[i] == '\\' { 2 } else { 1 };
            }
            i += 1;
            out.push(' ');
        } else if c[i] == '\'' {
            // a char literal ('x', '\n', '\u{..}'), else a lifetime or a label
            let end = if c.get(i + 1) == Some(&'\\') {
                (i + 3..(i + 13).min(n)).find(|&k| c[k] == '\'')
            } else if c.get(i + 1).is_some_and(|&x| x != '\'') && c.get(i + 2) == Some(&'\'') {
                Some(i + 2)
            } else {
                None
            };
            match end {
                Some(e) => {
                    i = e + 1;
                    out.push(' ');
                }
                None => {
                    out.push('\'');
                    i += 1;
                }
            }
        } else {
            out.push(c[i]);
            i += 1;
        }
    }
    out
}

/// Identifiers, `::` and single punctuation characters.
fn tokens(text: &str) -> Vec<String> {
    let c: Vec<char> = text.chars().collect();
    let mut out = Vec::new();
    let mut i = 0;
    while i < c.len() {
        if c[i].is_whitespace() {
            i += 1;
        } else if c[i].is_ascii_alphabetic() || c[i] == '_' {
            let start = i;
            while i < c.len() && (c[i].is_ascii_alphanumeric() || c[i] == '_') {
                i += 1;
            }
            out.push(c[start..i].iter().collect());
        } else if c[i] == ':' && c.get(i + 1) == Some(&':') {
            out.push("::".into());
            i += 2;
        } else {
            out.push(c[i].to_string());
            i += 1;
        }
    }
    out
}

fn is_ident(t: &str) -> bool {
    t.starts_with(|c: char| c.is_ascii_alphabetic() || c == '_')
}

/// The module path of a source file: lib.rs/main.rs is [], a/mod.rs and a.rs are [a].
fn file_module(src: &Path, path: &Path) -> Module {
    let rel = path.strip_prefix(src).unwrap_or(path).with_extension("");
    let mut parts: Module = rel
        .components()
        .map(|c| c.as_os_str().to_string_lossy().into_owned())
        .collect();
    if parts == ["lib"] || parts == ["main"] {
        return Vec::new();
    }
    if parts.last().is_some_and(|p| p == "mod") {
        parts.pop();
    }
    parts
}

/// The module each token of a file is in (the file's, or an inline module's inside it).
fn scan(module: &Module, toks: &[String]) -> Vec<Module> {
    let mut stack: Vec<(String, i64)> = Vec::new();
    let mut depth = 0i64;
    let mut out = Vec::with_capacity(toks.len());
    for (k, t) in toks.iter().enumerate() {
        if t == "mod" && toks.get(k + 2).is_some_and(|b| b == "{") {
            stack.push((toks[k + 1].clone(), depth + 1));
        }
        if t == "{" {
            depth += 1;
        } else if t == "}" {
            depth -= 1;
            while stack.last().is_some_and(|(_, d)| *d > depth) {
                stack.pop();
            }
        }
        let mut here = module.clone();
        here.extend(stack.iter().map(|(name, _)| name.clone()));
        out.push(here);
    }
    out
}

/// The (path, bound name) pairs of the use tree at `toks[i]`, and the index after it.
fn use_tree(
    toks: &[String],
    mut i: usize,
    prefix: &[String],
) -> (Vec<(Module, Option<String>)>, usize) {
    let mut out = Vec::new();
    let mut path: Module = prefix.to_vec();
    while i < toks.len() {
        let t = toks[i].as_str();
        if t == "{" {
            i += 1;
            while i < toks.len() && toks[i] != "}" {
                if toks[i] == "," {
                    i += 1;
                    continue;
                }
                let (sub, j) = use_tree(toks, i, &path);
                out.extend(sub);
                i = j.max(i + 1);
            }
            return (out, i + 1);
        }
        if t == "*" {
            path.push("*".into());
            out.push((path, None));
            return (out, i + 1);
        }
        if !is_ident(t) {
            return (out, i);
        }
        path.push(t.into());
        i += 1;
        if toks.get(i).is_some_and(|x| x == "::") {
            i += 1;
            continue;
        }
        let mut name = t.to_string();
        if t == "self" && path.len() > 1 {
            path.pop();
            name = path[path.len() - 1].clone();
        }
        if toks.get(i).is_some_and(|x| x == "as") && i + 1 < toks.len() {
            name = toks[i + 1].clone();
            i += 2;
        }
        out.push((path, (name != "_").then_some(name)));
        return (out, i);
    }
    (out, i)
}

/// The paths named at `toks[i]` in code (a use tree after `use`), and the index after them.
fn expr_path(toks: &[String], mut i: usize) -> (Vec<Module>, usize) {
    if i > 0 && toks[i - 1] == "use" {
        let (paths, j) = use_tree(toks, i, &[]);
        return (paths.into_iter().map(|(p, _)| p).collect(), j);
    }
    let mut path = vec![toks[i].clone()];
    i += 1;
    while i + 1 < toks.len() && toks[i] == "::" && is_ident(&toks[i + 1]) {
        path.push(toks[i + 1].clone());
        i += 2;
    }
    (vec![path], i)
}

struct Crate {
    files: BTreeMap<Module, PathBuf>,
    tokens: BTreeMap<Module, Vec<String>>,
    /// Every module, inline ones too, with the file it is in.
    modules: HashMap<Module, PathBuf>,
    children: HashMap<Module, BTreeSet<String>>,
    /// The names `use` binds in each module: name -> (the module the `use` is in, its path).
    aliases: HashMap<Module, HashMap<String, (Module, Module)>>,
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let path = entry.path();
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

impl Crate {
    fn load(src: &Path) -> Self {
        let mut paths = Vec::new();
        rust_files(src, &mut paths);
        let files: BTreeMap<Module, PathBuf> = paths
            .into_iter()
            .map(|p| (file_module(src, &p), p))
            .collect();
        let mut krate = Crate {
            modules: files.iter().map(|(m, p)| (m.clone(), p.clone())).collect(),
            files,
            tokens: BTreeMap::new(),
            children: HashMap::new(),
            aliases: HashMap::new(),
        };
        for (module, path) in &krate.files {
            let text = std::fs::read_to_string(path)
                .unwrap_or_else(|e| panic!("reading {}: {e}", path.display()));
            let toks = tokens(&strip(&text));
            if let Some((last, parent)) = module.split_last() {
                krate
                    .children
                    .entry(parent.to_vec())
                    .or_default()
                    .insert(last.clone());
            }
            let heres = scan(module, &toks);
            for k in 0..toks.len() {
                let kind = toks.get(k + 2).map(String::as_str);
                if toks[k] == "mod" && matches!(kind, Some("{") | Some(";")) {
                    let here = &heres[k];
                    krate
                        .children
                        .entry(here.clone())
                        .or_default()
                        .insert(toks[k + 1].clone());
                    if kind == Some("{") {
                        let mut inner = here.clone();
                        inner.push(toks[k + 1].clone());
                        krate.modules.insert(inner, path.clone());
                    }
                }
            }
            krate.tokens.insert(module.clone(), toks);
        }
        let mut aliases: HashMap<Module, HashMap<String, (Module, Module)>> = HashMap::new();
        for (module, toks) in &krate.tokens {
            let heres = scan(module, toks);
            for k in 0..toks.len() {
                if toks[k] == "use" {
                    let bound = aliases.entry(heres[k].clone()).or_default();
                    for (p, name) in use_tree(toks, k + 1, &[]).0 {
                        if let Some(name) = name {
                            bound.insert(name, (heres[k].clone(), p));
                        }
                    }
                }
            }
        }
        krate.aliases = aliases;
        krate
    }

    fn local(&self, here: &Module, path: &[String]) -> bool {
        path.first().is_some_and(|first| {
            PREFIXES.contains(&first.as_str())
                || self.children.get(here).is_some_and(|c| c.contains(first))
        })
    }

    /// The module defining what `path` names from module `here` (following re-exports), or
    /// None when that is outside the crate.
    fn resolve(&self, here: &Module, path: &[String], depth: usize) -> Option<Module> {
        if depth > 32 || !self.local(here, path) {
            return None;
        }
        let mut cur = here.clone();
        let mut segs: Vec<String> = path.to_vec();
        while segs.first().is_some_and(|s| PREFIXES.contains(&s.as_str())) {
            match segs.remove(0).as_str() {
                "crate" => cur.clear(),
                "super" => {
                    cur.pop()?;
                }
                _ => {}
            }
        }
        while let Some(first) = segs.first() {
            let mut next = cur.clone();
            next.push(first.clone());
            if !self.modules.contains_key(&next) {
                break;
            }
            cur = next;
            segs.remove(0);
        }
        if !self.modules.contains_key(&cur) {
            return None;
        }
        let bound = segs
            .first()
            .and_then(|first| self.aliases.get(&cur).and_then(|a| a.get(first)));
        match bound {
            Some((use_at, target)) => {
                if !self.local(use_at, target) {
                    return None; // a name the module imports from another crate
                }
                let mut full = target.clone();
                full.extend(segs[1..].iter().cloned());
                self.resolve(use_at, &full, depth + 1)
            }
            None => Some(cur),
        }
    }

    /// file -> the files it uses.
    fn edges(&self) -> Graph {
        let mut out: Graph = self
            .files
            .values()
            .map(|p| (p.clone(), BTreeSet::new()))
            .collect();
        for (module, toks) in &self.tokens {
            let path = &self.files[module];
            let heres = scan(module, toks);
            let mut after = 0;
            for k in 0..toks.len() {
                if k < after || !self.local(&heres[k], &toks[k..=k]) {
                    continue;
                }
                if toks.get(k + 1).is_none_or(|t| t != "::") {
                    continue;
                }
                if k > 0 && (toks[k - 1] == "::" || toks[k - 1] == ".") {
                    continue;
                }
                let (paths, next) = expr_path(toks, k);
                after = next;
                for p in paths {
                    let p: Module = p.into_iter().filter(|s| s != "*").collect();
                    if let Some(target) = self.resolve(&heres[k], &p, 0) {
                        let file = &self.modules[&target];
                        if file != path {
                            if let Some(set) = out.get_mut(path) {
                                set.insert(file.clone());
                            }
                        }
                    }
                }
            }
        }
        out
    }
}

/// The strongly connected components of more than one file (Tarjan).
fn cycles(graph: &Graph) -> Vec<Vec<PathBuf>> {
    struct State<'g> {
        graph: &'g Graph,
        index: HashMap<&'g PathBuf, usize>,
        low: HashMap<&'g PathBuf, usize>,
        on: BTreeSet<&'g PathBuf>,
        stack: Vec<&'g PathBuf>,
        out: Vec<Vec<PathBuf>>,
    }
    fn visit<'g>(s: &mut State<'g>, v: &'g PathBuf) {
        let i = s.index.len();
        s.index.insert(v, i);
        s.low.insert(v, i);
        s.stack.push(v);
        s.on.insert(v);
        let graph = s.graph;
        for w in &graph[v] {
            if !s.index.contains_key(w) {
                visit(s, w);
                let lw = s.low[w];
                let lv = s.low.get_mut(v).expect("visited");
                *lv = (*lv).min(lw);
            } else if s.on.contains(w) {
                let iw = s.index[w];
                let lv = s.low.get_mut(v).expect("visited");
                *lv = (*lv).min(iw);
            }
        }
        if s.low[v] == s.index[v] {
            let mut comp = Vec::new();
            while let Some(w) = s.stack.pop() {
                s.on.remove(w);
                comp.push(w.clone());
                if w == v {
                    break;
                }
            }
            if comp.len() > 1 {
                comp.sort();
                s.out.push(comp);
            }
        }
    }
    let mut s = State {
        graph,
        index: HashMap::new(),
        low: HashMap::new(),
        on: BTreeSet::new(),
        stack: Vec::new(),
        out: Vec::new(),
    };
    for v in graph.keys() {
        if !s.index.contains_key(v) {
            visit(&mut s, v);
        }
    }
    s.out
}

/// Every cycle of the crate at `src`, described file by file.
fn report(name: &str, src: &Path) -> Vec<String> {
    let graph = Crate::load(src).edges();
    let rel = |p: &PathBuf| p.strip_prefix(src).unwrap_or(p).display().to_string();
    cycles(&graph)
        .into_iter()
        .map(|comp| {
            let mut line = format!(
                "{name}: cycle among {}",
                comp.iter().map(rel).collect::<Vec<_>>().join(", ")
            );
            for v in &comp {
                let inner: Vec<String> = graph[v]
                    .iter()
                    .filter(|w| comp.contains(w))
                    .map(rel)
                    .collect();
                line.push_str(&format!("\n  {} uses {}", rel(v), inner.join(", ")));
            }
            line
        })
        .collect()
}

#[test]
fn no_crate_has_a_cycle_between_its_files() {
    let crates = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let mut found = Vec::new();
    let mut checked = 0;
    let mut entries: Vec<PathBuf> = std::fs::read_dir(&crates)
        .expect("the crates directory")
        .flatten()
        .map(|e| e.path())
        .collect();
    entries.sort();
    for dir in entries {
        let src = dir.join("src");
        if src.is_dir() {
            let name = dir.file_name().map(|n| n.to_string_lossy().into_owned());
            found.extend(report(&name.unwrap_or_default(), &src));
            checked += 1;
        }
    }
    assert!(
        checked >= 10,
        "only {checked} crates found under {}",
        crates.display()
    );
    assert!(found.is_empty(), "module cycles:\n{}", found.join("\n"));
}

/// The checker itself: a crate whose files use each other (directly, through `super::` and a
/// `use` group) is reported; a use through a lib.rs re-export is not a use of lib.rs.
#[test]
fn the_checker_finds_cycles_and_follows_re_exports() {
    let dir = std::env::temp_dir().join(format!("dualcot-module-graph-{}", std::process::id()));
    let src = dir.join("src");
    let write = |rel: &str, text: &str| {
        let p = src.join(rel);
        std::fs::create_dir_all(p.parent().expect("a parent")).expect("temp dir");
        std::fs::write(p, text).expect("temp file");
    };
    let _ = std::fs::remove_dir_all(&dir);
    write(
        "lib.rs",
        "pub mod a;\npub mod b;\npub mod c;\npub mod error;\npub use error::Error;\n",
    );
    write("error.rs", "pub struct Error;\n");
    write(
        "a.rs",
        "use crate::{b::B, Error};\n// crate::c::C in a comment\nconst S: &str = \"crate::c\";\n",
    );
    write("b.rs", "pub struct B;\nfn f() { let _ = crate::a::f; }\n");
    write(
        "c.rs",
        "use crate::Error;\n#[cfg(test)]\nmod tests { use super::*; }\n",
    );
    let found = report("t", &src);
    let _ = std::fs::remove_dir_all(&dir);
    assert_eq!(found.len(), 1, "{found:?}");
    assert!(
        found[0].starts_with("t: cycle among a.rs, b.rs\n"),
        "{}",
        found[0]
    );
}
