//! The module graph of `src/` (issue 14.5): the command line is the top, and no module below it
//! depends on it. Reads the sources (every `crate::NAME` path), so a `use crate::cli` added to a
//! subcommand fails here. No module takes part in an import cycle. And `config` is the loader at
//! the top: the core modules own their
//! parameter structs, and none of them (nor any edge) depends on `config`; only the subcommands
//! do. Unit tests (`#[cfg(test)] mod tests`) may build a config for their defaults.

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
        // The module's own code, not its unit tests.
        let end = ["#[cfg(test)]\nmod tests", "#[cfg(test)]\npub(crate) mod tests"]
            .iter()
            .filter_map(|m| text.find(m))
            .min()
            .unwrap_or(text.len());
        let text = text[..end].to_string();
        let deps = g.entry(module.clone()).or_default();
        for (i, _) in text.match_indices("crate::") {
            let rest = &text[i + "crate::".len()..];
            // `crate::{a::X, b}` names each of a and b.
            if let Some(group) = rest.strip_prefix('{') {
                let group = &group[..group.find('}').unwrap_or(group.len())];
                for part in group.split(',') {
                    let name: String = part.trim().chars().take_while(|c| c.is_alphanumeric() || *c == '_').collect();
                    if !name.is_empty() && name != module {
                        deps.insert(name);
                    }
                }
                continue;
            }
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

#[test]
fn the_config_loader_is_at_the_top_and_no_core_module_or_edge_depends_on_it() {
    let g = graph();
    let allowed = ["cli", "main", "fly", "replay", "check", "config"];
    let users: Vec<&String> =
        g.iter().filter(|(m, d)| d.contains("config") && !allowed.contains(&m.as_str())).map(|(m, _)| m).collect();
    assert!(users.is_empty(), "modules below the loader that depend on config: {users:?}");
    // It does load the core's sections, from the modules that own them.
    for owner in ["localise", "segment", "measure", "track", "control", "pipeline", "link", "recorder", "failsafe"] {
        assert!(g["config"].contains(owner), "config builds {owner}'s parameters: {:?}", g["config"]);
    }
    // And the core pipeline's modules reach nothing above them (no cycle through config).
    fn reaches(g: &BTreeMap<String, BTreeSet<String>>, from: &str, to: &str) -> bool {
        let (mut seen, mut stack) = (BTreeSet::new(), vec![from.to_string()]);
        while let Some(m) = stack.pop() {
            if m == to {
                return true;
            }
            if seen.insert(m.clone()) {
                stack.extend(g.get(&m).into_iter().flatten().cloned());
            }
        }
        false
    }
    for core in ["segment", "measure", "localise", "track", "control", "pipeline", "failsafe", "link", "recorder"] {
        assert!(!reaches(&g, core, "config"), "{core} reaches config");
    }
}

/// Issue 14: no import cycle at all among the top-level modules of `src/` (their own code).
#[test]
fn the_module_graph_has_no_cycle() {
    let g = graph();
    // Depth-first search with colours: reaching a module that is still open closes a cycle.
    fn visit<'a>(
        g: &'a BTreeMap<String, BTreeSet<String>>,
        m: &'a str,
        open: &mut Vec<&'a str>,
        done: &mut BTreeSet<&'a str>,
    ) -> Option<Vec<String>> {
        if let Some(k) = open.iter().position(|x| *x == m) {
            return Some(open[k..].iter().map(|s| s.to_string()).chain([m.to_string()]).collect());
        }
        if done.contains(m) {
            return None;
        }
        open.push(m);
        for d in g.get(m).into_iter().flatten() {
            if g.contains_key(d) {
                if let Some(c) = visit(g, d, open, done) {
                    return Some(c);
                }
            }
        }
        open.pop();
        done.insert(m);
        None
    }
    let mut done = BTreeSet::new();
    for m in g.keys() {
        let cycle = visit(&g, m, &mut vec![], &mut done);
        assert!(cycle.is_none(), "import cycle: {}", cycle.unwrap().join(" -> "));
    }
    assert!(g.len() > 20, "the graph reads every module: {:?}", g.keys());
}
