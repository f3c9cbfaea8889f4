//! `MANIFEST.toml`: the checksums (and provenance) of the model files shipped in `models/`.
//!
//! A model file listed in the manifest of its folder (or a parent folder, up to the models root)
//! must match its SHA-256 exactly, so a truncated, replaced or corrupted file fails at start-up.
//! A file not listed anywhere (a user's own export) loads unverified, with a warning.

use serde::Deserialize;
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};

/// Why a model file could not be verified.
#[derive(Debug, thiserror::Error)]
pub enum ManifestError {
    /// The manifest itself is unreadable or malformed.
    #[error("model manifest {path}: {reason}")]
    Manifest {
        /// The manifest file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// The file's checksum differs from the manifest's.
    #[error(
        "model file {file}: SHA-256 is {actual}, but {manifest} lists {expected}: the file is corrupt or not the one shipped"
    )]
    Mismatch {
        /// The model file.
        file: PathBuf,
        /// The manifest that lists it.
        manifest: PathBuf,
        /// Checksum in the manifest.
        expected: String,
        /// Checksum of the file.
        actual: String,
    },
}

#[derive(Debug, Deserialize)]
struct Manifest {
    #[serde(default)]
    model: Vec<Entry>,
}

#[derive(Debug, Deserialize)]
struct Entry {
    file: String,
    sha256: String,
}

/// How a model file was checked.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Verified {
    /// Listed in this manifest, checksum equal.
    Listed(PathBuf),
    /// Not listed in any manifest found above the file.
    Unlisted,
}

/// Lowercase hex SHA-256 of `bytes`.
pub fn sha256_hex(bytes: &[u8]) -> String {
    hex::encode(Sha256::digest(bytes))
}

/// Checks `bytes`, read from `file`, against the nearest `MANIFEST.toml` (the file's folder and
/// up to two parents) that lists it.
pub fn verify(file: &Path, bytes: &[u8]) -> Result<Verified, ManifestError> {
    let canonical = std::fs::canonicalize(file).unwrap_or_else(|_| file.to_path_buf());
    let mut dir = canonical.parent();
    for _ in 0..3 {
        let Some(d) = dir else { break };
        let path = d.join("MANIFEST.toml");
        if path.is_file() {
            let text = std::fs::read_to_string(&path)
                .map_err(|e| ManifestError::Manifest { path: path.clone(), reason: e.to_string() })?;
            let m: Manifest = toml::from_str(&text)
                .map_err(|e| ManifestError::Manifest { path: path.clone(), reason: e.to_string() })?;
            for e in &m.model {
                let listed = std::fs::canonicalize(d.join(&e.file)).unwrap_or_else(|_| d.join(&e.file));
                if listed == canonical {
                    let actual = sha256_hex(bytes);
                    if !actual.eq_ignore_ascii_case(e.sha256.trim()) {
                        return Err(ManifestError::Mismatch {
                            file: file.to_path_buf(),
                            manifest: path,
                            expected: e.sha256.clone(),
                            actual,
                        });
                    }
                    return Ok(Verified::Listed(path));
                }
            }
        }
        dir = d.parent();
    }
    Ok(Verified::Unlisted)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn listed_files_must_match_and_unlisted_ones_pass() {
        let dir = std::env::temp_dir().join(format!("endo-manifest-{}", std::process::id()));
        std::fs::create_dir_all(dir.join("sub")).expect("temp dir");
        let f = dir.join("sub/net.onnx");
        std::fs::write(&f, b"weights").expect("write");
        let sum = sha256_hex(b"weights");
        std::fs::write(dir.join("MANIFEST.toml"), format!("[[model]]\nfile = \"sub/net.onnx\"\nsha256 = \"{sum}\"\n"))
            .expect("write");
        assert_eq!(
            verify(&f, b"weights").expect("ok"),
            Verified::Listed(std::fs::canonicalize(dir.join("MANIFEST.toml")).expect("c"))
        );
        let err = verify(&f, b"weightz").expect_err("mismatch").to_string();
        assert!(err.contains("net.onnx") && err.contains("corrupt"), "{err}");
        let other = dir.join("sub/own.onnx");
        std::fs::write(&other, b"x").expect("write");
        assert_eq!(verify(&other, b"x").expect("ok"), Verified::Unlisted);
        std::fs::write(dir.join("MANIFEST.toml"), "[[model]\n").expect("write");
        assert!(verify(&f, b"weights").expect_err("bad manifest").to_string().contains("MANIFEST.toml"));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
