//! Imports point one way (docs/development.md, "Imports point one way"): the library's
//! modules, one node per source file, with an edge wherever a file names a module that is
//! not its own descendant (`use crate::..`, `use super::..`, or an inline `crate::` /
//! `super::` path), form no cycle. A parent's naming of its children (declaring,
//! re-exporting, calling them) is the module tree, not an edge; a child's naming of its
//! parent is one. Test modules (`#[cfg(test)] mod ..`) are left out: they may reach the
//! crate root. Every crate of the workspace is checked on its own: the library, the
//! geometry and the command line.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// A module path below the crate root (`["model", "fused", "gcet"]`).
type ModPath = Vec<String>;

/// One source file: its module path and its code with comments and literals blanked.
struct Source {
    file: PathBuf,
    module: ModPath,
    code: String,
}

/// The file's module path: `src/lib.rs` is the root, `a/mod.rs` and `a.rs` are `a`.
fn module_of(src: &Path, file: &Path) -> ModPath {
    let rel = file.strip_prefix(src).expect("under src");
    let mut parts: Vec<String> = rel
        .iter()
        .map(|p| p.to_string_lossy().into_owned())
        .collect();
    let last = parts.pop().expect("a file name");
    let stem = last.trim_end_matches(".rs");
    if stem != "mod" && stem != "lib" {
        parts.push(stem.to_string());
    }
    parts
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).expect("read src") {
        let path = entry.expect("entry").path();
        if path.is_dir() {
            if path.file_name().is_some_and(|n| n == "bin") {
                continue;
            }
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

/// `text` with comments, string and char literals replaced by spaces (newlines kept, so
/// byte offsets still give line numbers).
fn code_only(text: &str) -> String {
    let b = text.as_bytes();
    let mut out = b.to_vec();
    let blank = |out: &mut Vec<u8>, from: usize, to: usize| {
        for c in &mut out[from..to] {
            if *c != b'\n' {
                *c = b' ';
            }
        }
    };
    let mut i = 0;
    while i < b.len() {
        let rest = &b[i..];
        if rest.starts_with(b"//") {
            let end = rest
                .iter()
                .position(|&c| c == b'\n')
                .map_or(b.len(), |p| i + p);
            blank(&mut out, i, end);
            i = end;
        } else if rest.starts_with(b"/*") {
            let (mut depth, mut j) = (0usize, i);
            while j < b.len() {
                if b[j..].starts_with(b"/*") {
                    depth += 1;
                    j += 2;
                } else if b[j..].starts_with(b"*/") {
                    depth -= 1;
                    j += 2;
                    if depth == 0 {
                        break;
                    }
                } else {
                    j += 1;
                }
            }
            blank(&mut out, i, j);
            i = j;
        } else if (rest.starts_with(b"r#") || rest.starts_with(b"r\""))
            && (i == 0 || !is_ident(b[i - 1]))
        {
            let hashes = rest[1..].iter().take_while(|&&c| c == b'#').count();
            if rest.get(1 + hashes) != Some(&b'"') {
                i += 1;
                continue;
            }
            let close: Vec<u8> = std::iter::once(b'"')
                .chain(std::iter::repeat_n(b'#', hashes))
                .collect();
            let body = i + 2 + hashes;
            let end = b[body..]
                .windows(close.len())
                .position(|w| w == close.as_slice())
                .map_or(b.len(), |p| body + p + close.len());
            blank(&mut out, i, end);
            i = end;
        } else if rest[0] == b'"' {
            let mut j = i + 1;
            while j < b.len() && b[j] != b'"' {
                j += if b[j] == b'\\' { 2 } else { 1 };
            }
            blank(&mut out, i, (j + 1).min(b.len()));
            i = j + 1;
        } else if rest[0] == b'\'' {
            // A char literal ('x', '\n', '\u{..}'), or else a lifetime.
            let end = if rest.get(1) == Some(&b'\\') {
                rest[2..]
                    .iter()
                    .position(|&c| c == b'\'')
                    .map(|p| i + 2 + p)
            } else {
                let ch = text[i + 1..].chars().next().map_or(1, char::len_utf8);
                (rest.get(1 + ch) == Some(&b'\'')).then_some(i + 1 + ch)
            };
            match end {
                Some(e) => {
                    blank(&mut out, i, e + 1);
                    i = e + 1;
                }
                None => i += 1,
            }
        } else {
            i += 1;
        }
    }
    String::from_utf8(out).expect("ascii blanks keep utf-8")
}

fn is_ident(c: u8) -> bool {
    c.is_ascii_alphanumeric() || c == b'_'
}

/// The offset one past the brace that closes the one at `open`.
fn matching_brace(code: &[u8], open: usize) -> usize {
    let mut depth = 0usize;
    for (j, &c) in code.iter().enumerate().skip(open) {
        match c {
            b'{' => depth += 1,
            b'}' => {
                depth -= 1;
                if depth == 0 {
                    return j + 1;
                }
            }
            _ => {}
        }
    }
    code.len()
}

/// `code` with every `#[cfg(test)] mod name { .. }` blanked.
fn without_test_modules(code: &str) -> String {
    let mut out = code.as_bytes().to_vec();
    let mut from = 0;
    while let Some(p) = code[from..].find("#[cfg(test)]") {
        let at = from + p;
        let after = at + "#[cfg(test)]".len();
        let next = code[after..].trim_start();
        let item = next.strip_prefix("pub ").unwrap_or(next);
        if item.starts_with("mod ") {
            if let Some(open) = code[after..].find('{').map(|o| after + o) {
                let end = matching_brace(code.as_bytes(), open);
                for c in &mut out[at..end] {
                    if *c != b'\n' {
                        *c = b' ';
                    }
                }
                from = end;
                continue;
            }
        }
        from = after;
    }
    String::from_utf8(out).expect("ascii blanks keep utf-8")
}

/// The inline modules (`mod name { .. }`) of a file, with the byte range each spans.
fn inline_modules(code: &str) -> Vec<(String, usize, usize)> {
    let b = code.as_bytes();
    let mut found = Vec::new();
    let mut from = 0;
    while let Some(p) = code[from..].find("mod ") {
        let at = from + p;
        from = at + 4;
        if at > 0 && is_ident(b[at - 1]) {
            continue;
        }
        let name: String = code[at + 4..]
            .chars()
            .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
            .collect();
        let after = code[at + 4 + name.len()..].trim_start();
        if !name.is_empty() && after.starts_with('{') {
            let open = code.len() - after.len();
            found.push((name, open, matching_brace(b, open)));
        }
    }
    found
}

/// The module (file path plus inline modules) whose code holds offset `at`.
fn scope_at(file_module: &ModPath, inline: &[(String, usize, usize)], at: usize) -> ModPath {
    let mut m = file_module.clone();
    for (name, open, close) in inline {
        if *open < at && at < *close {
            m.push(name.clone());
        }
    }
    m
}

/// Expands a use tree (`a::{b, c::{d, self}}`) into its paths.
fn expand(tree: &str) -> Vec<Vec<String>> {
    let tree = tree.trim();
    let Some(open) = tree.find('{') else {
        let path = tree.split(" as ").next().unwrap_or(tree);
        return vec![path
            .split("::")
            .map(|s| s.trim().to_string())
            .filter(|s| !s.is_empty() && s != "*")
            .collect()];
    };
    let prefix: Vec<String> = tree[..open]
        .split("::")
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty())
        .collect();
    let inner = &tree[open + 1..tree.rfind('}').unwrap_or(tree.len())];
    let (mut items, mut depth, mut start) = (Vec::new(), 0, 0);
    for (j, c) in inner.char_indices() {
        match c {
            '{' => depth += 1,
            '}' => depth -= 1,
            ',' if depth == 0 => {
                items.push(&inner[start..j]);
                start = j + 1;
            }
            _ => {}
        }
    }
    items.push(&inner[start..]);
    items
        .into_iter()
        .filter(|s| !s.trim().is_empty())
        .flat_map(expand)
        .map(|rest| {
            let mut p = prefix.clone();
            p.extend(rest.into_iter().filter(|s| s != "self"));
            p
        })
        .collect()
}

/// `path` as named from module `scope` -> an absolute module path, or `None` for another
/// crate's. Relative first segments resolve only in `use` (`relative`).
fn absolute(
    scope: &ModPath,
    path: &[String],
    relative: bool,
    modules: &BTreeSet<ModPath>,
) -> Option<ModPath> {
    let mut segs = path.iter().peekable();
    let mut base: ModPath = match segs.peek().map(|s| s.as_str()) {
        Some("crate") => {
            segs.next();
            Vec::new()
        }
        Some("super") | Some("self") => scope.clone(),
        Some(first) if relative => {
            let mut child = scope.clone();
            child.push(first.to_string());
            if !modules.contains(&child) {
                return None;
            }
            scope.clone()
        }
        _ => return None,
    };
    while let Some(s) = segs.peek() {
        match s.as_str() {
            "super" => {
                base.pop();
            }
            "self" => {}
            _ => break,
        }
        segs.next();
    }
    base.extend(segs.cloned());
    Some(base)
}

/// The longest prefix of `path` that is a module (file or inline).
fn resolve(path: &ModPath, modules: &BTreeSet<ModPath>) -> Option<ModPath> {
    (0..=path.len())
        .rev()
        .map(|n| path[..n].to_vec())
        .find(|p| modules.contains(p))
}

fn line_of(code: &str, at: usize) -> usize {
    code[..at].bytes().filter(|&c| c == b'\n').count() + 1
}

/// Every module path a file's code names, with the line that names it.
fn named_paths(
    src: &Source,
    modules: &BTreeSet<ModPath>,
    inline: &[(String, usize, usize)],
) -> Vec<(ModPath, usize)> {
    let mut code = src.code.clone();
    let mut found = Vec::new();
    // `use` items first (their trees expand), then blanked for the inline scan.
    let mut from = 0;
    while let Some(p) = code[from..].find("use ") {
        let at = from + p;
        from = at + 4;
        let b = code.as_bytes();
        if at > 0 && (is_ident(b[at - 1]) || b[at - 1] == b'$') {
            continue;
        }
        let Some(end) = code[at..].find(';').map(|e| at + e) else {
            break;
        };
        let scope = scope_at(&src.module, inline, at);
        for path in expand(&code[at + 4..end]) {
            if let Some(abs) = absolute(&scope, &path, true, modules) {
                found.push((abs, line_of(&code, at)));
            }
        }
        let blanks = " ".repeat(end - at);
        code.replace_range(at..end, &blanks);
        from = end;
    }
    let b = code.as_bytes();
    for key in ["crate::", "super::", "self::"] {
        let mut from = 0;
        while let Some(p) = code[from..].find(key) {
            let at = from + p;
            from = at + key.len();
            if at > 0 && (is_ident(b[at - 1]) || b[at - 1] == b'$' || b[at - 1] == b':') {
                continue;
            }
            let text: String = code[at..]
                .chars()
                .take_while(|c| c.is_ascii_alphanumeric() || *c == '_' || *c == ':')
                .collect();
            let path: Vec<String> = text
                .split("::")
                .filter(|s| !s.is_empty())
                .map(str::to_string)
                .collect();
            let scope = scope_at(&src.module, inline, at);
            if let Some(abs) = absolute(&scope, &path, false, modules) {
                found.push((abs, line_of(&code, at)));
            }
        }
    }
    found
}

fn name(m: &ModPath) -> String {
    if m.is_empty() {
        "crate".into()
    } else {
        format!("crate::{}", m.join("::"))
    }
}

/// The import graph of the crate whose sources are `src`: file module -> (file module ->
/// where).
fn import_graph(src: &Path) -> BTreeMap<ModPath, BTreeMap<ModPath, String>> {
    let shown = src
        .strip_prefix(env!("CARGO_MANIFEST_DIR"))
        .unwrap_or(src)
        .to_path_buf();
    let mut files = Vec::new();
    rust_files(src, &mut files);
    let sources: Vec<Source> = files
        .iter()
        .map(|f| Source {
            file: f.strip_prefix(src).expect("under src").to_path_buf(),
            module: module_of(src, f),
            code: without_test_modules(&code_only(
                &std::fs::read_to_string(f).expect("read source"),
            )),
        })
        .collect();
    // Every module, inline ones mapped to the file that holds them.
    let mut file_of: BTreeMap<ModPath, ModPath> = BTreeMap::new();
    let mut inline_of = Vec::new();
    for s in &sources {
        file_of.insert(s.module.clone(), s.module.clone());
        let inline = inline_modules(&s.code);
        for (_, open, _) in &inline {
            file_of.insert(scope_at(&s.module, &inline, open + 1), s.module.clone());
        }
        inline_of.push(inline);
    }
    let modules: BTreeSet<ModPath> = file_of.keys().cloned().collect();
    let mut graph: BTreeMap<ModPath, BTreeMap<ModPath, String>> = BTreeMap::new();
    for (s, inline) in sources.iter().zip(&inline_of) {
        let edges = graph.entry(s.module.clone()).or_default();
        for (path, line) in named_paths(s, &modules, inline) {
            let Some(target) = resolve(&path, &modules).map(|m| file_of[&m].clone()) else {
                continue;
            };
            // A parent declaring, re-exporting and using its children is the tree itself,
            // not a dependency; a child naming its parent is.
            if !target.starts_with(&s.module) {
                edges
                    .entry(target)
                    .or_insert_with(|| format!("{}:{line}", shown.join(&s.file).display()));
            }
        }
    }
    graph
}

/// A cycle of the graph, as its modules in order with the line of each edge, if any.
fn find_cycle(graph: &BTreeMap<ModPath, BTreeMap<ModPath, String>>) -> Option<Vec<String>> {
    fn visit(
        m: &ModPath,
        graph: &BTreeMap<ModPath, BTreeMap<ModPath, String>>,
        state: &mut BTreeMap<ModPath, u8>,
        stack: &mut Vec<(ModPath, String)>,
    ) -> Option<Vec<String>> {
        state.insert(m.clone(), 1);
        for (next, at) in graph.get(m).into_iter().flatten() {
            stack.push((next.clone(), at.clone()));
            match state.get(next).copied().unwrap_or(0) {
                1 => {
                    let last = stack.len() - 1;
                    let start = stack[..last].iter().rposition(|(s, _)| s == next)?;
                    let mut cycle = vec![name(next)];
                    cycle.extend(
                        stack[start + 1..]
                            .iter()
                            .map(|(s, at)| format!("-> {} ({at})", name(s))),
                    );
                    return Some(cycle);
                }
                0 => {
                    if let Some(c) = visit(next, graph, state, stack) {
                        return Some(c);
                    }
                }
                _ => {}
            }
            stack.pop();
        }
        state.insert(m.clone(), 2);
        None
    }
    let mut state = BTreeMap::new();
    for m in graph.keys() {
        if state.get(m).copied().unwrap_or(0) == 0 {
            let mut stack = vec![(m.clone(), String::new())];
            if let Some(c) = visit(m, graph, &mut state, &mut stack) {
                return Some(c);
            }
        }
    }
    None
}

#[test]
fn imports_point_one_way() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    for krate in [
        "crates/gctnet-geometry/src",
        "crates/gct-infer/src",
        "crates/gctnet-py/src",
    ] {
        let graph = import_graph(&root.join(krate));
        assert!(graph.len() > 5, "{krate}: {} modules", graph.len());
        if let Some(cycle) = find_cycle(&graph) {
            panic!("import cycle in {krate}:\n  {}", cycle.join("\n  "));
        }
    }
    let graph = import_graph(&root.join("src"));
    let edges: usize = graph.values().map(BTreeMap::len).sum();
    // The graph is the library's: the API reaches the model, which reaches the errors.
    let m = |p: &str| p.split("::").map(str::to_string).collect::<ModPath>();
    assert!(
        graph.len() > 50 && edges > 100,
        "{} modules, {edges} edges",
        graph.len()
    );
    assert!(
        graph[&m("api")].contains_key(&m("model")),
        "api -> model not seen"
    );
    if let Some(cycle) = find_cycle(&graph) {
        panic!("import cycle:\n  {}", cycle.join("\n  "));
    }
}

#[test]
fn a_cycle_is_named() {
    let mut graph: BTreeMap<ModPath, BTreeMap<ModPath, String>> = BTreeMap::new();
    let (a, b, c) = (
        vec!["a".to_string()],
        vec!["b".to_string()],
        vec!["c".to_string()],
    );
    graph
        .entry(a.clone())
        .or_default()
        .insert(b.clone(), "a.rs:1".into());
    graph
        .entry(b.clone())
        .or_default()
        .insert(c.clone(), "b.rs:2".into());
    graph
        .entry(c.clone())
        .or_default()
        .insert(b.clone(), "c.rs:3".into());
    let cycle = find_cycle(&graph).expect("a cycle");
    assert_eq!(
        cycle,
        ["crate::b", "-> crate::c (b.rs:2)", "-> crate::b (c.rs:3)"]
    );
    assert_eq!(
        expand("super::cpu::{self, mats, nn::{A, B as C}}"),
        [
            vec!["super", "cpu"],
            vec!["super", "cpu", "mats"],
            vec!["super", "cpu", "nn", "A"],
            vec!["super", "cpu", "nn", "B"],
        ]
    );
}
