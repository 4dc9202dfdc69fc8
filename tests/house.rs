//! The house rule: no source file (Rust, Python, shell) over 600 lines. A file that grows
//! past it is split at a seam, behaviour unchanged, rather than let grow.

use std::path::{Path, PathBuf};

const MAX_LINES: usize = 600;
/// Where the project's code lives (msg/ and params/ hold none yet, but would be held to it).
const ROOTS: [&str; 6] = ["src", "tests", "launch_scripts", ".ci", "msg", "params"];
const EXTENSIONS: [&str; 3] = ["rs", "py", "sh"];
/// Build outputs, caches, vendored code and the run outputs are not the project's source.
const SKIPPED_DIRS: [&str; 5] = ["__pycache__", "target", "build", "out", "third_party"];

fn skipped(dir: &Path) -> bool {
    let name = dir.file_name().and_then(|n| n.to_str()).unwrap_or("");
    name.starts_with('.') || SKIPPED_DIRS.contains(&name)
}

fn source_files(dir: &Path, files: &mut Vec<PathBuf>) {
    let entries = std::fs::read_dir(dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
    for entry in entries {
        let entry = entry.unwrap();
        let (path, kind) = (entry.path(), entry.file_type().unwrap());
        if kind.is_dir() {
            if !skipped(&path) {
                source_files(&path, files);
            }
        } else if kind.is_file()
            && path
                .extension()
                .and_then(|e| e.to_str())
                .is_some_and(|e| EXTENSIONS.contains(&e))
        {
            files.push(path);
        }
    }
}

/// Lines as `wc -l` counts them, and a last line without its newline.
fn line_count(path: &Path) -> usize {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let newlines = bytes.iter().filter(|&&b| b == b'\n').count();
    newlines + usize::from(bytes.last().is_some_and(|&b| b != b'\n'))
}

#[test]
fn no_source_file_is_over_600_lines() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut files = Vec::new();
    for dir in ROOTS.iter().map(|d| root.join(d)).filter(|d| d.is_dir()) {
        source_files(&dir, &mut files);
    }
    let this = root.join("tests/house.rs");
    assert!(files.contains(&this), "the walk missed {}", this.display());
    files.sort();
    let over: Vec<String> = files
        .iter()
        .map(|f| (f, line_count(f)))
        .filter(|&(_, n)| n > MAX_LINES)
        .map(|(f, n)| format!("  {}: {n} lines", f.strip_prefix(root).unwrap().display()))
        .collect();
    assert!(
        over.is_empty(),
        "{} file(s) over the house limit of {MAX_LINES} lines; split it at a seam (behaviour \
         unchanged):\n{}",
        over.len(),
        over.join("\n")
    );
}
