//! Dependencies point the way `docs/ARCHITECTURE.md` says: every `crate::<module>` a file
//! under `src/<module>` names must be listed for its module in the document's
//! "Dependencies" table. `.ci/run` runs this first, so an import against the stated
//! direction fails CI, and the table cannot drift from the code.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// `module -> modules it may use`, from the `| module | may use |` table.
fn allowed() -> BTreeMap<String, Option<BTreeSet<String>>> {
    let doc =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/ARCHITECTURE.md"))
            .expect("docs/ARCHITECTURE.md");
    let table = doc
        .split("| module | may use |")
        .nth(1)
        .expect("docs/ARCHITECTURE.md has a `| module | may use |` table");
    let mut out = BTreeMap::new();
    for line in table.lines().skip(2) {
        let line = line.trim();
        if !line.starts_with('|') {
            break;
        }
        let cells: Vec<&str> = line.trim_matches('|').split('|').map(str::trim).collect();
        let [module, uses] = cells[..] else {
            panic!("a dependency row has two cells: {line}");
        };
        let names = |s: &str| -> BTreeSet<String> {
            s.split(',')
                .map(|m| m.trim().trim_matches('`').to_string())
                .filter(|m| !m.is_empty() && m != "-")
                .collect()
        };
        let uses = if uses == "everything" {
            None
        } else {
            Some(names(uses))
        };
        out.insert(module.trim_matches('`').to_string(), uses);
    }
    out
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

/// The top-level module a file of `src/` belongs to (`None` for lib.rs / main.rs).
fn module_of(src: &Path, file: &Path) -> Option<String> {
    let rel = file.strip_prefix(src).unwrap();
    let first = rel.components().next()?.as_os_str().to_str()?.to_string();
    match first.strip_suffix(".rs") {
        Some("lib" | "main") => None,
        Some(m) => Some(m.to_string()),
        None => Some(first),
    }
}

/// Every `crate::<name>` in `text`, with its line number.
fn crate_refs(text: &str) -> Vec<(usize, String)> {
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let mut rest = line;
        while let Some(i) = rest.find("crate::") {
            let after = &rest[i + "crate::".len()..];
            let name: String = after
                .chars()
                .take_while(|c| c.is_ascii_alphanumeric() || *c == '_' || *c == '{')
                .collect();
            out.push((n + 1, name));
            rest = after;
        }
    }
    out
}

#[test]
fn every_import_follows_the_documented_direction() {
    let allowed = allowed();
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    files.sort();
    let mut modules = BTreeSet::new();
    let mut wrong = Vec::new();
    for file in &files {
        let Some(module) = module_of(&src, file) else {
            continue;
        };
        modules.insert(module.clone());
        let Some(uses) = allowed.get(&module) else {
            wrong.push(format!(
                "{}: module `{module}` has no row in the Dependencies table",
                file.display()
            ));
            continue;
        };
        let text = std::fs::read_to_string(file).unwrap();
        if text.contains("super::super::") {
            wrong.push(format!(
                "{}: `super::super::` hides which module is used; write `crate::...`",
                file.display()
            ));
        }
        for (line, name) in crate_refs(&text) {
            if name.starts_with('{') {
                wrong.push(format!(
                    "{}:{line}: `crate::{{..}}` groups modules; write one `crate::<module>` path each",
                    file.display()
                ));
                continue;
            }
            if name == module {
                continue;
            }
            if let Some(uses) = uses {
                if !uses.contains(&name) {
                    wrong.push(format!(
                        "{}:{line}: `{module}` uses `crate::{name}`, which docs/ARCHITECTURE.md does not allow (it may use: {})",
                        file.display(),
                        uses.iter().cloned().collect::<Vec<_>>().join(", ")
                    ));
                }
            }
        }
    }
    for module in allowed.keys() {
        if !modules.contains(module) {
            wrong.push(format!(
                "docs/ARCHITECTURE.md lists `{module}`, which src/ does not have"
            ));
        }
    }
    assert!(wrong.is_empty(), "{}", wrong.join("\n"));
}

#[test]
fn the_check_reads_paths_as_written() {
    let refs = crate_refs(
        "use crate::engine::Engine; // see [`crate::model::Policy`]\nuse crate::{a, b};",
    );
    assert_eq!(
        refs,
        vec![
            (1, "engine".to_string()),
            (1, "model".to_string()),
            (2, "{a".to_string())
        ]
    );
}
