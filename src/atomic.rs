//! Atomic writes: a file or a folder appears complete at its path or not at all. Every writer of datasets,
//! checkpoints, reports and run files goes through these two functions.

use std::io;
use std::path::{Path, PathBuf};

/// The hidden sibling `.NAME.partial-PID` that a write goes to before it is renamed into place.
fn partial(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "out".into());
    path.with_file_name(format!(".{name}.partial-{}", std::process::id()))
}

/// Writes a file through a temporary sibling (`write` gets its path) and renames it into place, so no
/// partial file is ever left at `path`. `io_err` turns this function's own I/O failures into `E`.
pub fn write_file<E>(
    path: &Path,
    write: impl FnOnce(&Path) -> Result<(), E>,
    io_err: impl Fn(&Path, io::Error) -> E,
) -> Result<(), E> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| io_err(dir, e))?;
    }
    let tmp = partial(path);
    match write(&tmp) {
        Ok(()) => std::fs::rename(&tmp, path).map_err(|e| {
            let _ = std::fs::remove_file(&tmp);
            io_err(path, e)
        }),
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            Err(e)
        }
    }
}

/// Removes what writes interrupted in `dir` left behind (their `.NAME.partial-PID` files and folders).
pub fn remove_partials(dir: &Path) {
    for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if name.starts_with('.') && name.contains(".partial-") {
            let p = e.path();
            let _ = if p.is_dir() {
                std::fs::remove_dir_all(&p)
            } else {
                std::fs::remove_file(&p)
            };
        }
    }
}

/// The folder that holds the previous contents of `dir` while [`replace_dir`] swaps in new ones.
pub fn previous_dir(dir: &Path) -> PathBuf {
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    dir.with_file_name(format!("{name}.previous"))
}

/// Fills a fresh temporary folder (`fill` gets its path) and then replaces `dir` with it. The old `dir` is
/// moved to [`previous_dir`] first and removed only once the new one is in place, so at every instant either
/// `dir` or its `.previous` folder is complete (a reader that finds no `dir` takes the `.previous` one).
pub fn replace_dir<T, E>(
    dir: &Path,
    fill: impl FnOnce(&Path) -> Result<T, E>,
    io_err: impl Fn(&Path, io::Error) -> E,
) -> Result<T, E> {
    let tmp = partial(dir);
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).map_err(|e| io_err(&tmp, e))?;
    let out = match fill(&tmp) {
        Ok(v) => v,
        Err(e) => {
            let _ = std::fs::remove_dir_all(&tmp);
            return Err(e);
        }
    };
    let old = previous_dir(dir);
    if dir.exists() {
        let _ = std::fs::remove_dir_all(&old);
        std::fs::rename(dir, &old).map_err(|e| io_err(dir, e))?;
    }
    std::fs::rename(&tmp, dir).map_err(|e| io_err(dir, e))?;
    let _ = std::fs::remove_dir_all(&old);
    Ok(out)
}
