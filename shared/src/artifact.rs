//! A finished task's output folder, sealed: when a task ends well, its agent writes
//! [`MANIFEST`] into the folder, naming every file under it with its sha256; before the
//! coordinator serves the folder from its cache to another task, it checks the folder against
//! it ([`verify`]), off its lock. A folder cut short, changed after the fact or written by code
//! older than the manifest is not reused: the task runs again.

use std::collections::BTreeMap;
use std::path::{Component, Path};

use serde::{Deserialize, Serialize};

/// The manifest's file name, in the output folder.
pub const MANIFEST: &str = ".hdmi-artifact.json";

#[derive(Serialize, Deserialize)]
struct Manifest {
    /// Every regular file under the folder (but the manifest), by its path relative to the
    /// folder, with its sha256.
    files: BTreeMap<String, String>,
}

/// The regular files under `dir` (recursively; symbolic links are not followed), but the
/// manifest, with their sha256.
fn hash_tree(dir: &Path) -> std::io::Result<BTreeMap<String, String>> {
    let mut files = BTreeMap::new();
    let mut pending = vec![dir.to_owned()];
    while let Some(folder) = pending.pop() {
        for entry in std::fs::read_dir(&folder)? {
            let entry = entry?;
            let kind = entry.file_type()?;
            let path = entry.path();
            if kind.is_dir() {
                pending.push(path);
            } else if kind.is_file() && path != dir.join(MANIFEST) {
                let rel = path.strip_prefix(dir).unwrap_or(&path).to_string_lossy().into_owned();
                files.insert(rel, crate::fs::file_sha256(&path)?);
            }
        }
    }
    Ok(files)
}

/// Seals `dir` (made if missing): writes its manifest, atomically.
pub fn seal(dir: &Path) -> std::io::Result<()> {
    std::fs::create_dir_all(dir)?;
    let manifest = Manifest { files: hash_tree(dir)? };
    let text = serde_json::to_vec_pretty(&manifest).map_err(std::io::Error::other)?;
    crate::fs::write_atomic(&dir.join(MANIFEST), &text)
}

/// Checks `dir` against its manifest: every file it names is there with its sha256 (files added
/// later are let be). The error names the first file that differs, or the manifest's problem.
pub fn verify(dir: &Path) -> Result<(), String> {
    let path = dir.join(MANIFEST);
    let text = std::fs::read(&path).map_err(|e| {
        format!(
            "{}: {e} (the folder was never sealed: cut short, or older than seals)",
            path.display()
        )
    })?;
    let manifest: Manifest = serde_json::from_slice(&text)
        .map_err(|e| format!("{}: not a manifest: {e}", path.display()))?;
    for (rel, want) in &manifest.files {
        let inside = Path::new(rel).components().all(|c| matches!(c, Component::Normal(_)));
        if !inside {
            return Err(format!("{}: names `{rel}`, outside the folder", path.display()));
        }
        let file = dir.join(rel);
        let got = crate::fs::file_sha256(&file).map_err(|e| format!("{}: {e}", file.display()))?;
        if &got != want {
            return Err(format!("{}: sha256 {got}, but the manifest says {want}", file.display()));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_sealed_folder_verifies_until_a_file_changes_or_goes() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("train-0123");
        std::fs::create_dir_all(out.join("checkpoints/step-1")).unwrap();
        std::fs::write(out.join("checkpoints/step-1/model.safetensors"), b"weights").unwrap();
        std::fs::write(out.join("summary.json"), b"{}").unwrap();
        let e = verify(&out).unwrap_err();
        assert!(e.contains("never sealed"), "{e}");
        seal(&out).unwrap();
        let manifest: Manifest =
            serde_json::from_slice(&std::fs::read(out.join(MANIFEST)).unwrap()).unwrap();
        // The sha256 the manifest holds is coreutils' for the same file.
        let file = out.join("checkpoints/step-1/model.safetensors");
        let sha256sum = std::process::Command::new("sha256sum").arg(&file).output().unwrap();
        let reference = String::from_utf8(sha256sum.stdout).unwrap();
        assert_eq!(
            manifest.files["checkpoints/step-1/model.safetensors"],
            reference.split_whitespace().next().unwrap()
        );
        assert_eq!(manifest.files.len(), 2, "the manifest does not list itself");
        verify(&out).unwrap();
        std::fs::write(out.join("later.log"), b"added later").unwrap();
        verify(&out).unwrap();
        std::fs::write(out.join("checkpoints/step-1/model.safetensors"), b"weightz").unwrap();
        let e = verify(&out).unwrap_err();
        assert!(e.contains("model.safetensors") && e.contains("manifest says"), "{e}");
        std::fs::remove_file(out.join("checkpoints/step-1/model.safetensors")).unwrap();
        assert!(verify(&out).unwrap_err().contains("model.safetensors"));
        // An empty folder seals (a task with no files), and a missing one is made.
        seal(&dir.path().join("sleep-0")).unwrap();
        verify(&dir.path().join("sleep-0")).unwrap();
    }
}
