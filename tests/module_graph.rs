//! The module graph of `src/` (issue 14.5): the command line is the top, and no module below it
//! depends on it. Reads the sources (every `crate::NAME` path), so a `use crate::cli` added to a
//! subcommand fails here. The other cycle of issue 14 (`config` and the core modules) is still
//! there; this test pins the part that is fixed.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

/// Module name (top level under src/) -> the top-level modules its files name as `crate::X`.
fn graph() -> BTreeMap<String, BTreeSet<String>> {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut g: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    let mut files = vec![];
    for e in std::fs::read_dir(&src).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            for f in std::fs::read_dir(&p).unwrap() {
                files.push((p.file_name().unwrap().to_string_lossy().into_owned(), f.unwrap().path()));
            }
        } else if p.extension().is_some_and(|x| x == "rs") {
            files.push((p.file_stem().unwrap().to_string_lossy().into_owned(), p));
        }
    }
    for (module, path) in files {
        let text = std::fs::read_to_string(&path).unwrap();
        let deps = g.entry(module.clone()).or_default();
        for (i, _) in text.match_indices("crate::") {
            let rest = &text[i + "crate::".len()..];
            let name: String = rest.chars().take_while(|c| c.is_alphanumeric() || *c == '_').collect();
            // Doc links and comments name modules too; count only code lines.
            let line_start = text[..i].rfind('\n').map_or(0, |k| k + 1);
            let line = text[line_start..].trim_start();
            if !name.is_empty() && name != module && !line.starts_with("//") {
                deps.insert(name);
            }
        }
    }
    g
}

#[test]
fn nothing_below_the_command_line_depends_on_it() {
    let g = graph();
    assert!(g.contains_key("cli") && g.contains_key("replay") && g.contains_key("fly"), "{:?}", g.keys());
    let users: Vec<&String> = g.iter().filter(|(_, d)| d.contains("cli")).map(|(m, _)| m).collect();
    assert!(users.is_empty(), "modules that depend on cli (only main.rs may): {users:?}");
    // The subcommands' own modules are below cli, and cli reaches them.
    for sub in ["replay", "fly", "check"] {
        assert!(g["cli"].contains(sub), "cli dispatches to {sub}: {:?}", g["cli"]);
    }
}
