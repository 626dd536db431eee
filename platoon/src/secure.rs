//! `platoon run --secure`: the keystore a run's nodes authenticate with.

use std::path::Path;

use anyhow::Context as _;
use node_runtime::security::{self, Keystore};

/// Lifetime of a run's own keystore [days]: it is deleted when the run ends.
const THROWAWAY_DAYS: u32 = 1;

/// Secures the run in this process's environment ([`security::export`]): with the given
/// keystore, checked first, every enclave of the run; without, a keystore made for the
/// run alone, returned so that it lives as long as the run and is deleted after it.
pub fn secure_run(keystore: Option<&Path>, namespace: &str) -> anyhow::Result<Option<tempfile::TempDir>> {
    let (root, throwaway) = match keystore {
        Some(root) => {
            let root = std::fs::canonicalize(root).with_context(|| format!("--secure {}", root.display()))?;
            for enclave in Keystore::open(&root).run_enclaves() {
                enclave.check().with_context(|| {
                    format!("--secure {}: `platoon security create-enclaves {}` makes the enclaves of a run", root.display(), root.display())
                })?;
            }
            (root, None)
        }
        None => {
            // Only this user can read it (0700): it holds the run's private keys.
            let dir = tempfile::Builder::new().prefix("platoon-keystore-").tempdir().context("cannot make the run's keystore")?;
            let root = dir.path().join("keystore");
            Keystore::create(&root, THROWAWAY_DAYS)?.create_run_enclaves(namespace, THROWAWAY_DAYS)?;
            (root, Some(dir))
        }
    };
    security::export(&root);
    Ok(throwaway)
}
