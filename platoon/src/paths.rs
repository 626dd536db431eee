//! The project's own files (`params/...`) from any working folder: a relative path that
//! does not exist from the working folder is taken from the repository the binaries were
//! built in.

use std::path::{Path, PathBuf};

/// The repository root: above `target/<profile>/` of the running binary, else where this
/// crate was compiled.
fn repository() -> Vec<PathBuf> {
    let from_binary = std::env::current_exe().ok().and_then(|exe| Some(exe.parent()?.parent()?.parent()?.to_owned()));
    let compiled = Path::new(env!("CARGO_MANIFEST_DIR")).parent().map(Path::to_owned);
    from_binary.into_iter().chain(compiled).collect()
}

/// `path` where it exists as given (absolute, or from the working folder), else the
/// repository's file of that relative name where that exists, else `path` unchanged (so
/// that the error names what the user gave).
pub fn project_file(path: &Path) -> PathBuf {
    if path.is_absolute() || path.exists() {
        return path.to_owned();
    }
    repository().into_iter().map(|root| root.join(path)).find(|p| p.exists()).unwrap_or_else(|| path.to_owned())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn project_files_are_found_from_another_folder() {
        let found = project_file(Path::new("params/reference_code.yaml"));
        assert!(found.exists(), "{}", found.display());
        assert_eq!(project_file(Path::new("no/such/file.yaml")), Path::new("no/such/file.yaml"));
        assert_eq!(project_file(Path::new("/abs/x.yaml")), Path::new("/abs/x.yaml"));
    }
}
