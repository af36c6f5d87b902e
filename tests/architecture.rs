//! Dependencies point the way `docs/ARCHITECTURE.md` says: every `crate::<module>` a file
//! under `src/<module>` names must be listed for its module in the document's
//! "Dependencies" table, and no files of `src/` import each other around a circle.
//! `.ci/run` runs this first, so an import against the stated direction fails CI, and the
//! table cannot drift from the code.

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

// ---- No import circle between the files of `src/` ------------------------------------------
//
// The table above orders the top-level modules; inside a module the files must form no
// circle either (`docs/ARCHITECTURE.md`, "Dependencies"). Each file is read as Rust
// (syn): every path its code names (`use` trees, types, calls; `crate::`, `super::`,
// `self::` or a child module's name) is followed to the file that defines the item, through
// the `pub use` re-exports of the files on the way, so a facade `mod.rs` that re-exports
// its children is no edge of its own. Test modules (`#[cfg(test)]`) are left out.

use syn::visit::Visit;

/// A module's path from the crate root: `src/model/config.rs` is `["model", "config"]`,
/// `src/model/mod.rs` is `["model"]`, `src/lib.rs` is `[]`.
type ModPath = Vec<String>;

#[derive(Default)]
struct SourceFile {
    shown: String,
    /// Names the file defines at its top level (functions, types, modules, ...).
    defines: BTreeSet<String>,
    /// Its top-level `pub use path as name`: `name -> path`.
    reexports: BTreeMap<String, Vec<String>>,
    /// Its top-level `pub use path::*`.
    globs: Vec<Vec<String>>,
    /// Every path its own code names: (the module it is written in, the path).
    paths: Vec<(ModPath, Vec<String>)>,
}

fn is_cfg_test(attrs: &[syn::Attribute]) -> bool {
    attrs.iter().any(|a| match &a.meta {
        syn::Meta::List(l) => l.path.is_ident("cfg") && l.tokens.to_string() == "test",
        _ => false,
    })
}

/// A `use` tree as (path, the name it binds); a glob binds `*`.
fn flatten_use(tree: &syn::UseTree, prefix: Vec<String>, out: &mut Vec<(Vec<String>, String)>) {
    let with = |name: &syn::Ident| {
        let mut p = prefix.clone();
        p.push(name.to_string());
        p
    };
    match tree {
        syn::UseTree::Path(p) => flatten_use(&p.tree, with(&p.ident), out),
        syn::UseTree::Name(n) if n.ident == "self" => {
            out.push((prefix.clone(), prefix.last().cloned().unwrap_or_default()))
        }
        syn::UseTree::Name(n) => out.push((with(&n.ident), n.ident.to_string())),
        syn::UseTree::Rename(r) => out.push((with(&r.ident), r.rename.to_string())),
        syn::UseTree::Glob(_) => out.push((prefix, "*".to_string())),
        syn::UseTree::Group(g) => {
            for t in &g.items {
                flatten_use(t, prefix.clone(), out);
            }
        }
    }
}

struct Collect<'a> {
    module: ModPath,
    file: &'a mut SourceFile,
}

impl<'ast> Visit<'ast> for Collect<'_> {
    fn visit_item(&mut self, item: &'ast syn::Item) {
        let attrs = match item {
            syn::Item::Mod(i) => &i.attrs,
            syn::Item::Fn(i) => &i.attrs,
            syn::Item::Impl(i) => &i.attrs,
            syn::Item::Use(i) => &i.attrs,
            syn::Item::Const(i) => &i.attrs,
            syn::Item::Static(i) => &i.attrs,
            syn::Item::Struct(i) => &i.attrs,
            syn::Item::Enum(i) => &i.attrs,
            _ => return syn::visit::visit_item(self, item),
        };
        if !is_cfg_test(attrs) {
            syn::visit::visit_item(self, item);
        }
    }

    fn visit_item_mod(&mut self, m: &'ast syn::ItemMod) {
        if let Some((_, items)) = &m.content {
            self.module.push(m.ident.to_string());
            for item in items {
                self.visit_item(item);
            }
            self.module.pop();
        }
    }

    fn visit_item_use(&mut self, u: &'ast syn::ItemUse) {
        let mut uses = Vec::new();
        flatten_use(&u.tree, Vec::new(), &mut uses);
        for (path, _) in uses {
            self.file.paths.push((self.module.clone(), path));
        }
    }

    // `pub(super)` names no item.
    fn visit_visibility(&mut self, _: &'ast syn::Visibility) {}

    fn visit_path(&mut self, p: &'ast syn::Path) {
        let segments = p.segments.iter().map(|s| s.ident.to_string()).collect();
        self.file.paths.push((self.module.clone(), segments));
        syn::visit::visit_path(self, p);
    }
}

fn read_tree() -> BTreeMap<ModPath, SourceFile> {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut paths = Vec::new();
    rust_files(&src, &mut paths);
    let mut tree = BTreeMap::new();
    for path in paths {
        let rel = path.strip_prefix(&src).unwrap();
        let mut module: ModPath = rel
            .with_extension("")
            .components()
            .map(|c| c.as_os_str().to_str().unwrap().to_string())
            .collect();
        match module.last().map(String::as_str) {
            // The binary is a crate of its own.
            Some("main") if module.len() == 1 => continue,
            Some("lib") if module.len() == 1 => module.clear(),
            Some("mod") => {
                module.pop();
            }
            _ => {}
        }
        let text = std::fs::read_to_string(&path).unwrap();
        let ast = syn::parse_file(&text)
            .unwrap_or_else(|e| panic!("{}: not Rust that syn reads: {e}", path.display()));
        let mut file = SourceFile {
            shown: format!("src/{}", rel.display()),
            ..SourceFile::default()
        };
        for item in &ast.items {
            let (ident, public_use) = match item {
                syn::Item::Fn(i) => (Some(&i.sig.ident), None),
                syn::Item::Struct(i) => (Some(&i.ident), None),
                syn::Item::Enum(i) => (Some(&i.ident), None),
                syn::Item::Union(i) => (Some(&i.ident), None),
                syn::Item::Trait(i) => (Some(&i.ident), None),
                syn::Item::Type(i) => (Some(&i.ident), None),
                syn::Item::Const(i) => (Some(&i.ident), None),
                syn::Item::Static(i) => (Some(&i.ident), None),
                syn::Item::Mod(i) => (Some(&i.ident), None),
                syn::Item::Macro(i) => (i.ident.as_ref(), None),
                syn::Item::Use(u) if !matches!(u.vis, syn::Visibility::Inherited) => {
                    (None, Some(&u.tree))
                }
                _ => (None, None),
            };
            if let Some(ident) = ident {
                file.defines.insert(ident.to_string());
            }
            if let Some(tree) = public_use {
                let mut uses = Vec::new();
                flatten_use(tree, Vec::new(), &mut uses);
                for (path, name) in uses {
                    if name == "*" {
                        file.globs.push(path);
                    } else {
                        file.reexports.insert(name, path);
                    }
                }
            }
        }
        let mut collect = Collect {
            module: module.clone(),
            file: &mut file,
        };
        for item in &ast.items {
            // A re-export routes a path; it is followed where a path uses it.
            if matches!(item, syn::Item::Use(u) if !matches!(u.vis, syn::Visibility::Inherited)) {
                continue;
            }
            collect.visit_item(item);
        }
        tree.insert(module, file);
    }
    tree
}

/// The file that defines what `path`, written in module `from`, names; `None` for paths
/// outside the crate (other crates, locals, a name brought in by a `use` already counted).
fn resolve(
    tree: &BTreeMap<ModPath, SourceFile>,
    from: &[String],
    path: &[String],
    depth: usize,
) -> Option<ModPath> {
    let first = path.first()?;
    let mut absolute: Vec<String> = match first.as_str() {
        "crate" => path[1..].to_vec(),
        "self" => from.iter().chain(&path[1..]).cloned().collect(),
        "super" => {
            let ups = path.iter().take_while(|s| *s == "super").count();
            let base = from.get(..from.len().checked_sub(ups)?)?;
            base.iter().chain(&path[ups..]).cloned().collect()
        }
        // A child module named by a relative path (`image::Pad` in `model/mod.rs`).
        _ if path.len() > 1 => {
            let mut child = from.to_vec();
            child.push(first.clone());
            if !tree.contains_key(&child) {
                return None;
            }
            from.iter().chain(path).cloned().collect()
        }
        _ => return None,
    };
    // The deepest file on the way (an inline module belongs to its file).
    let mut at = absolute.len();
    while !tree.contains_key(&absolute[..at]) {
        at -= 1;
    }
    let rest = absolute.split_off(at);
    let file_key = absolute;
    let file = &tree[&file_key];
    let Some(name) = rest.first() else {
        return Some(file_key);
    };
    if file.defines.contains(name) || depth > 8 {
        return Some(file_key);
    }
    let follow = |via: &[String], tail: &[String]| {
        let full: Vec<String> = via.iter().chain(tail).cloned().collect();
        resolve(tree, &file_key, &full, depth + 1)
    };
    if let Some(via) = file.reexports.get(name) {
        if let Some(target) = follow(via, &rest[1..]) {
            return Some(target);
        }
    }
    for glob in &file.globs {
        if let Some(target) = follow(glob, &rest) {
            if target != file_key {
                return Some(target);
            }
        }
    }
    Some(file_key)
}

/// `file -> (file it uses -> the first path that says so)`.
fn file_graph() -> (
    BTreeMap<ModPath, SourceFile>,
    BTreeMap<ModPath, BTreeMap<ModPath, String>>,
) {
    let tree = read_tree();
    let mut graph = BTreeMap::new();
    for (key, file) in &tree {
        let edges: &mut BTreeMap<ModPath, String> = graph.entry(key.clone()).or_default();
        for (written_in, path) in &file.paths {
            // A name the file's own `pub use` brings in, used by its own code.
            let target = match (&path[..], file.reexports.get(&path[0])) {
                ([_], Some(via)) => resolve(&tree, key, via, 0),
                _ => resolve(&tree, written_in, path, 0),
            };
            if let Some(target) = target {
                if &target != key {
                    edges.entry(target).or_insert_with(|| path.join("::"));
                }
            }
        }
    }
    (tree, graph)
}

/// The strongly connected components of more than one file (Tarjan).
fn circles(graph: &BTreeMap<ModPath, BTreeMap<ModPath, String>>) -> Vec<Vec<ModPath>> {
    struct Walk<'g> {
        graph: &'g BTreeMap<ModPath, BTreeMap<ModPath, String>>,
        index: BTreeMap<&'g ModPath, usize>,
        low: BTreeMap<&'g ModPath, usize>,
        stack: Vec<&'g ModPath>,
        out: Vec<Vec<ModPath>>,
    }
    impl<'g> Walk<'g> {
        fn visit(&mut self, v: &'g ModPath) {
            let n = self.index.len();
            self.index.insert(v, n);
            self.low.insert(v, n);
            self.stack.push(v);
            for w in self.graph[v].keys() {
                if !self.index.contains_key(w) {
                    self.visit(w);
                    let lw = self.low[w];
                    let lv = self.low.get_mut(v).unwrap();
                    *lv = (*lv).min(lw);
                } else if self.stack.contains(&w) {
                    let iw = self.index[w];
                    let lv = self.low.get_mut(v).unwrap();
                    *lv = (*lv).min(iw);
                }
            }
            if self.low[v] == self.index[v] {
                let mut component = Vec::new();
                while let Some(w) = self.stack.pop() {
                    component.push(w.clone());
                    if w == v {
                        break;
                    }
                }
                if component.len() > 1 {
                    component.sort();
                    self.out.push(component);
                }
            }
        }
    }
    let mut walk = Walk {
        graph,
        index: BTreeMap::new(),
        low: BTreeMap::new(),
        stack: Vec::new(),
        out: Vec::new(),
    };
    for v in graph.keys() {
        if !walk.index.contains_key(v) {
            walk.visit(v);
        }
    }
    walk.out
}

#[test]
fn no_import_circle_between_the_files_of_src() {
    let (tree, graph) = file_graph();
    let mut report = Vec::new();
    for component in circles(&graph) {
        report.push(format!("a circle of {} files:", component.len()));
        for a in &component {
            for (b, path) in &graph[a] {
                if component.contains(b) {
                    report.push(format!(
                        "  {} -> {} (`{path}`)",
                        tree[a].shown, tree[b].shown
                    ));
                }
            }
        }
    }
    assert!(
        report.is_empty(),
        "files that import each other, directly or around a circle (move the shared part \
         into a file both can use):\n{}",
        report.join("\n")
    );
}

#[test]
fn paths_are_followed_to_the_file_that_defines_the_item() {
    let (_, graph) = file_graph();
    let key = |s: &str| -> ModPath { s.split('/').map(String::from).collect() };
    // Through the `model` facade's re-export to the file that defines `Policy`.
    let engine_uses = &graph[&key("engine/service")];
    assert!(
        engine_uses.contains_key(&key("model/policy")),
        "{engine_uses:?}"
    );
    assert!(!engine_uses.contains_key(&key("model")), "{engine_uses:?}");
    // A `super::` import of a sibling.
    assert!(graph[&key("model/pi")].contains_key(&key("model/siglip")));
}
