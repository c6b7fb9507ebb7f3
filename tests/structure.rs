//! The library's dependency direction, checked against the table that the README's
//! `### Architecture` section gives: every `crate::<module>` path in a module's code must name a
//! module that its row allows, the rows must form no cycle, and the table must list exactly the
//! modules that `src/lib.rs` declares. A new upward import fails here with the file and line.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

mod common;

/// module → the modules it may import, from the README's architecture table
/// (`| module | owns | may import |`, "—" for none).
fn allowed_table(readme: &str) -> BTreeMap<String, BTreeSet<String>> {
    let section = readme
        .split("\n### Architecture")
        .nth(1)
        .expect("README.md has a `### Architecture` section");
    let section = section.split("\n## ").next().unwrap_or(section);
    let mut table = BTreeMap::new();
    let mut in_table = false;
    for line in section.lines() {
        let cells: Vec<&str> = line
            .trim()
            .trim_matches('|')
            .split('|')
            .map(str::trim)
            .collect();
        if !line.trim_start().starts_with('|') {
            if in_table {
                break;
            }
            continue;
        }
        if cells.first() == Some(&"module") {
            assert_eq!(
                cells.last(),
                Some(&"may import"),
                "the architecture table's last column is `may import`"
            );
            in_table = true;
            continue;
        }
        if !in_table
            || cells
                .iter()
                .all(|c| c.chars().all(|ch| ch == '-' || ch == ':'))
        {
            continue;
        }
        let name = cells[0].trim_matches('`').to_string();
        let deps = cells
            .last()
            .unwrap()
            .split(',')
            .map(|d| d.trim().trim_matches('`').to_string())
            .filter(|d| !d.is_empty() && d != "—")
            .collect();
        assert!(
            table.insert(name.clone(), deps).is_none(),
            "module `{name}` has two rows in the architecture table"
        );
    }
    assert!(
        !table.is_empty(),
        "no rows in the README's architecture table"
    );
    table
}

/// The modules `src/lib.rs` declares (`pub mod x;` / `mod x;`).
fn declared_modules(lib: &str) -> BTreeSet<String> {
    lib.lines()
        .filter_map(|l| {
            let l = l.trim();
            let rest = l
                .strip_prefix("pub mod ")
                .or_else(|| l.strip_prefix("mod "))?;
            Some(rest.trim_end_matches(';').trim().to_string())
        })
        .collect()
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let p = e.path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// `(line, module)` for every `crate::<module>` path in the code of `src` (comments skipped).
fn crate_paths(src: &str) -> Vec<(usize, String)> {
    let mut out = Vec::new();
    for (i, line) in src.lines().enumerate() {
        let code = line.split("//").next().unwrap_or("");
        let mut rest = code;
        while let Some(at) = rest.find("crate::") {
            let before = rest[..at].chars().last();
            rest = &rest[at + "crate::".len()..];
            if before.is_some_and(|c| c.is_alphanumeric() || c == '_' || c == '$') {
                continue; // `$crate::`, `my_crate::`
            }
            if let Some(group) = rest.strip_prefix('{') {
                // `crate::{a::x, b}`: each top-level name (nested groups are one line here).
                let inner = group.split('}').next().unwrap_or("");
                for part in inner.split(',') {
                    let name: String = part
                        .trim()
                        .chars()
                        .take_while(|c| c.is_alphanumeric() || *c == '_')
                        .collect();
                    if !name.is_empty() {
                        out.push((i + 1, name));
                    }
                }
                continue;
            }
            let name: String = rest
                .chars()
                .take_while(|c| c.is_alphanumeric() || *c == '_')
                .collect();
            if !name.is_empty() {
                out.push((i + 1, name));
            }
        }
    }
    out
}

#[test]
fn modules_import_only_what_the_readme_architecture_table_allows() {
    let root = common::root();
    let readme = std::fs::read_to_string(root.join("README.md")).expect("README.md");
    let lib = std::fs::read_to_string(root.join("src/lib.rs")).expect("src/lib.rs");
    let table = allowed_table(&readme);
    let declared = declared_modules(&lib);
    let listed: BTreeSet<String> = table.keys().cloned().collect();
    assert_eq!(
        listed, declared,
        "the README's architecture table must list exactly the modules src/lib.rs declares"
    );
    for (m, deps) in &table {
        for d in deps {
            assert!(
                declared.contains(d),
                "README: `{m}` may import `{d}`, which is no module"
            );
            assert_ne!(d, m, "README: `{m}` lists itself");
        }
    }

    // The table itself points one way: no cycle (Kahn's order covers every module).
    let mut left = table.clone();
    while !left.is_empty() {
        let ready: Vec<String> = left
            .iter()
            .filter(|(_, deps)| deps.iter().all(|d| !left.contains_key(d)))
            .map(|(m, _)| m.clone())
            .collect();
        assert!(
            !ready.is_empty(),
            "the architecture table has a cycle among {:?}",
            left.keys().collect::<Vec<_>>()
        );
        for m in ready {
            left.remove(&m);
        }
    }

    let mut violations = Vec::new();
    let mut seen_edges = 0;
    for m in &declared {
        let mut files = Vec::new();
        let single = root.join(format!("src/{m}.rs"));
        if single.is_file() {
            files.push(single);
        }
        rust_files(&root.join("src").join(m), &mut files);
        assert!(!files.is_empty(), "module `{m}` has no source file");
        for f in files {
            let text = std::fs::read_to_string(&f).expect("source file");
            for (line, dep) in crate_paths(&text) {
                if &dep == m || !declared.contains(&dep) {
                    continue; // own paths; crate-root items
                }
                seen_edges += 1;
                if !table[m].contains(&dep) {
                    let rel = f.strip_prefix(&root).unwrap_or(&f).display().to_string();
                    violations.push(format!("{rel}:{line}: `{m}` imports `{dep}`"));
                }
            }
        }
    }
    assert!(
        seen_edges > 0,
        "no cross-module paths found: the scan is broken"
    );
    assert!(
        violations.is_empty(),
        "imports against the README's architecture table (fix the import, or change the \
         table deliberately):\n{}",
        violations.join("\n")
    );
}

#[test]
fn the_scanner_sees_plain_grouped_and_commented_paths() {
    let src = "use crate::data::x;\nuse crate::{model::a, util};\n// crate::robot\n\
               let y = $crate::sim::z; f(crate::geometry::p);";
    let got: Vec<String> = crate_paths(src).into_iter().map(|(_, m)| m).collect();
    assert_eq!(got, ["data", "model", "util", "geometry"]);
    let t = allowed_table(
        "x\n### Architecture\n\n| module | owns | may import |\n|---|---|---|\n\
         | `a` | things | — |\n| `b` | more | a, `c` |\n\n## Next\n| module | z | may import |\n",
    );
    assert_eq!(t.len(), 2);
    assert!(t["a"].is_empty());
    assert_eq!(t["b"].iter().collect::<Vec<_>>(), ["a", "c"]);
}

/// Longest function allowed outside tests (the README's "how we write code").
const MAX_FN_LINES: usize = 120;

/// `(first line, name, lines)` of every `fn` in `src` before its `#[cfg(test)]` module: from the
/// `fn` line to the line of its closing brace, braces in strings, chars and comments ignored.
fn functions(src: &str) -> Vec<(usize, String, usize)> {
    let lines: Vec<&str> = src.lines().collect();
    let code: Vec<String> = lines.iter().map(|l| strip_literals(l)).collect();
    let mut out = Vec::new();
    for (i, l) in code.iter().enumerate() {
        if l.trim_start().starts_with("#[cfg(test)]") {
            break;
        }
        let Some(name) = fn_name(l) else { continue };
        let (mut depth, mut opened) = (0i64, false);
        for (j, c) in code.iter().enumerate().skip(i) {
            for ch in c.chars() {
                match ch {
                    '{' => {
                        depth += 1;
                        opened = true;
                    }
                    '}' => depth -= 1,
                    _ => {}
                }
            }
            if !opened && c.trim_end().ends_with(';') {
                break; // a declaration without a body
            }
            if opened && depth <= 0 {
                out.push((i + 1, name.clone(), j - i + 1));
                break;
            }
        }
    }
    out
}

/// The name after `fn` when `line` starts a function item.
fn fn_name(line: &str) -> Option<String> {
    let mut words = line.split_whitespace().peekable();
    while let Some(w) = words.peek() {
        let modifier = w.starts_with("pub")
            || matches!(
                *w,
                "async" | "unsafe" | "const" | "extern" | "\"\"" | "default"
            );
        if !modifier {
            break;
        }
        words.next();
    }
    if words.next()? != "fn" {
        return None;
    }
    let name: String = words
        .next()?
        .chars()
        .take_while(|c| c.is_alphanumeric() || *c == '_')
        .collect();
    (!name.is_empty()).then_some(name)
}

/// `line` with string and char literals emptied and a trailing `//` comment cut.
fn strip_literals(line: &str) -> String {
    let mut out = String::with_capacity(line.len());
    let mut chars = line.chars().peekable();
    while let Some(c) = chars.next() {
        match c {
            '/' if chars.peek() == Some(&'/') => break,
            '"' => {
                while let Some(d) = chars.next() {
                    match d {
                        '\\' => {
                            chars.next();
                        }
                        '"' => break,
                        _ => {}
                    }
                }
                out.push_str("\"\"");
            }
            '\'' => {
                // A char literal ('x', '\n', '{') or a lifetime ('a).
                let rest: String = chars.clone().take(3).collect();
                let lit = rest.starts_with('\\') || rest.chars().nth(1) == Some('\'');
                if lit {
                    for d in chars.by_ref() {
                        if d == '\'' {
                            break;
                        }
                    }
                    out.push_str("' '");
                } else {
                    out.push('\'');
                }
            }
            _ => out.push(c),
        }
    }
    out
}

#[test]
fn no_library_or_binary_function_is_longer_than_the_limit() {
    let root = common::root();
    let mut files = Vec::new();
    rust_files(&root.join("src"), &mut files);
    assert!(files.len() > 50, "the scan found {} files", files.len());
    let mut long = Vec::new();
    let mut seen = 0;
    for f in &files {
        let text = std::fs::read_to_string(f).expect("source file");
        for (line, name, n) in functions(&text) {
            seen += 1;
            if n > MAX_FN_LINES {
                let rel = f.strip_prefix(&root).unwrap_or(f).display().to_string();
                long.push(format!("{rel}:{line}: fn {name} has {n} lines"));
            }
        }
    }
    assert!(
        seen > 500,
        "only {seen} functions found: the scan is broken"
    );
    assert!(
        long.is_empty(),
        "functions over {MAX_FN_LINES} lines (split them by role):\n{}",
        long.join("\n")
    );
}

#[test]
fn the_function_scanner_measures_bodies_and_skips_literals_and_tests() {
    let src = "pub(crate) fn a(x: &str) -> char {\n    let s = \"}}{\";\n    let c = '{';\n    \
               // }\n    '}'\n}\nfn decl();\nasync fn b<'a>(v: &'a u8) {\n}\n#[cfg(test)]\nfn t() {\n}\n";
    let got = functions(src);
    assert_eq!(
        got,
        [(1, "a".to_string(), 6), (8, "b".to_string(), 2)],
        "{got:?}"
    );
}
