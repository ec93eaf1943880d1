//! Atomic file writes: a temporary file (or folder) beside the target, synced, then renamed over
//! it and the folder holding it synced, so a crash leaves either the old one or the new one, never
//! half of one; a write that fails removes its temporary.

use std::io::Write;
use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

/// sha256 of a file, lower-case hex (streamed: large files are not read into memory).
pub fn file_sha256(path: &Path) -> std::io::Result<String> {
    let mut f = std::fs::File::open(path)?;
    let mut h = Sha256::new();
    std::io::copy(&mut f, &mut h)?;
    Ok(hex(&h.finalize()))
}

/// Lower-case hex of bytes.
pub fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Writes `bytes` to `path` atomically.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let tmp = Staging::new(path.with_file_name(format!(".{name}.tmp-{}", std::process::id())));
    let mut f = std::fs::File::create(tmp.path())?;
    f.write_all(bytes)?;
    f.sync_all()?;
    drop(f);
    tmp.commit(path)
}

/// Renames `from` over `to` and syncs the folder that holds `to`, so that the rename itself
/// outlives a power cut.
pub fn rename_durably(from: &Path, to: &Path) -> std::io::Result<()> {
    std::fs::rename(from, to)?;
    match to.parent() {
        Some(parent) if !parent.as_os_str().is_empty() => sync_path(parent),
        _ => sync_path(Path::new(".")),
    }
}

/// Syncs a file, or a folder and the files directly in it, to disk.
pub fn sync_tree(path: &Path) -> std::io::Result<()> {
    if path.is_dir() {
        for entry in std::fs::read_dir(path)? {
            let entry = entry?;
            if entry.file_type()?.is_file() {
                sync_path(&entry.path())?;
            }
        }
    }
    sync_path(path)
}

fn sync_path(path: &Path) -> std::io::Result<()> {
    std::fs::File::open(path)?.sync_all()
}

/// A temporary file or folder that is removed when dropped, unless [`Staging::commit`] has
/// renamed it into place: a write that fails half-way leaves nothing behind.
#[derive(Debug)]
pub struct Staging {
    path: PathBuf,
    committed: bool,
}

impl Staging {
    /// Stages at `path`, which the caller then creates (what is there already is removed).
    pub fn new(path: PathBuf) -> Self {
        remove(&path);
        Self { path, committed: false }
    }

    /// Where the temporary lives.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Syncs the temporary, renames it over `to` and syncs `to`'s folder.
    pub fn commit(mut self, to: &Path) -> std::io::Result<()> {
        sync_tree(&self.path)?;
        rename_durably(&self.path, to)?;
        self.committed = true;
        Ok(())
    }
}

impl Drop for Staging {
    fn drop(&mut self) {
        if !self.committed {
            remove(&self.path);
        }
    }
}

fn remove(path: &Path) {
    let removed =
        if path.is_dir() { std::fs::remove_dir_all(path) } else { std::fs::remove_file(path) };
    if let Err(e) = removed
        && e.kind() != std::io::ErrorKind::NotFound
    {
        tracing::warn!("cannot remove the temporary {}: {e}", path.display());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn replaces_the_whole_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.json");
        write_atomic(&p, b"first version, long").unwrap();
        write_atomic(&p, b"second").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"second");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1, "no temporary file left");
        // sha256("second"), from coreutils' sha256sum.
        assert_eq!(
            file_sha256(&p).unwrap(),
            "16367aacb67a4a017c8da8ab95682ccb390863780f7114dda0a0e0c55644c7c4"
        );
    }

    #[test]
    fn a_failed_write_leaves_no_temporary_and_the_target_as_it_was() {
        let dir = tempfile::tempdir().unwrap();
        // A non-empty folder where the file should go: the rename fails.
        let p = dir.path().join("a.json");
        std::fs::create_dir(&p).unwrap();
        std::fs::write(p.join("kept"), b"data").unwrap();
        assert!(write_atomic(&p, b"new").is_err());
        let names: Vec<_> =
            std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(names, ["a.json"], "no temporary file left");
        assert_eq!(std::fs::read(p.join("kept")).unwrap(), b"data");

        // A staged folder dropped before its commit is removed; a committed one is in place.
        let staged = Staging::new(dir.path().join(".tmp-b"));
        std::fs::create_dir(staged.path()).unwrap();
        std::fs::write(staged.path().join("f"), b"1").unwrap();
        drop(staged);
        assert!(!dir.path().join(".tmp-b").exists());
        let staged = Staging::new(dir.path().join(".tmp-c"));
        std::fs::create_dir(staged.path()).unwrap();
        std::fs::write(staged.path().join("f"), b"2").unwrap();
        staged.commit(&dir.path().join("c")).unwrap();
        assert_eq!(std::fs::read(dir.path().join("c").join("f")).unwrap(), b"2");
        assert!(!dir.path().join(".tmp-c").exists());
    }
}
