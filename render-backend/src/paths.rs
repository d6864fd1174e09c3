//! What a client may name: a volume the server was started with, or a file inside its data
//! folder. Nothing else is ever opened on a client's behalf.

use std::path::{Component, Path, PathBuf};

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PathError {
    #[error("'{0}' is not a scene this server offers")]
    Unknown(String),
    #[error("'{0}': absolute paths are not allowed")]
    Absolute(String),
    #[error("'{0}': '..' is not allowed")]
    Parent(String),
    #[error("'{0}' leaves the data folder")]
    Escapes(String),
    #[error("'{0}' is not in the data folder")]
    Missing(String),
}

/// Resolves `name` inside `data_dir`: no absolute path, no `..`, and after following links the
/// file must still lie inside the folder.
pub fn resolve_in(data_dir: &Path, name: &str) -> Result<PathBuf, PathError> {
    let p = Path::new(name);
    if p.is_absolute() || name.starts_with('/') || name.starts_with('\\') {
        return Err(PathError::Absolute(name.into()));
    }
    for c in p.components() {
        match c {
            Component::ParentDir => return Err(PathError::Parent(name.into())),
            Component::Normal(_) | Component::CurDir => {}
            _ => return Err(PathError::Absolute(name.into())),
        }
    }
    let root = data_dir.canonicalize().map_err(|_| PathError::Missing(name.into()))?;
    let full = root.join(p).canonicalize().map_err(|_| PathError::Missing(name.into()))?;
    if !full.starts_with(&root) {
        return Err(PathError::Escapes(name.into()));
    }
    Ok(full)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_files_inside_the_folder_resolve() {
        let base = std::env::temp_dir().join(format!("voxwarp-paths-{}", std::process::id()));
        let data = base.join("data");
        std::fs::create_dir_all(data.join("sub")).unwrap();
        std::fs::write(data.join("sub/head.nrrd"), b"x").unwrap();
        std::fs::write(base.join("secret.raw"), b"x").unwrap();
        assert_eq!(resolve_in(&data, "sub/head.nrrd").unwrap(), data.join("sub/head.nrrd").canonicalize().unwrap());
        assert_eq!(resolve_in(&data, "/etc/passwd"), Err(PathError::Absolute("/etc/passwd".into())));
        assert_eq!(resolve_in(&data, "../secret.raw"), Err(PathError::Parent("../secret.raw".into())));
        assert_eq!(resolve_in(&data, "sub/../../secret.raw"), Err(PathError::Parent("sub/../../secret.raw".into())));
        assert_eq!(resolve_in(&data, "nope.raw"), Err(PathError::Missing("nope.raw".into())));
        #[cfg(unix)]
        {
            std::os::unix::fs::symlink(base.join("secret.raw"), data.join("link.raw")).unwrap();
            assert_eq!(resolve_in(&data, "link.raw"), Err(PathError::Escapes("link.raw".into())));
        }
        std::fs::remove_dir_all(base).unwrap();
    }
}
