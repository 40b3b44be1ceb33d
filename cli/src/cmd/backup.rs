//! `drfsearch backup`: a consistent copy of a coordinator's database while it runs
//! (`drfsearch_coordinator::store::backup::backup`: `VACUUM INTO` a temporary file, checked,
//! renamed into place).

use std::path::PathBuf;

use anyhow::Context;

use crate::cmd::client::runtime;

/// `drfsearch backup`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The coordinator's SQLite database (it may be serving meanwhile).
    #[arg(long, env = "DRFSEARCH_DB")]
    pub db: PathBuf,
    /// Where the copy goes (replaced only once the new copy is complete and checked).
    #[arg(long, env = "DRFSEARCH_BACKUP_OUT")]
    pub out: PathBuf,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    runtime()?.block_on(async move {
        let b = drfsearch_coordinator::store::backup::backup(&a.db, &a.out)
            .await
            .with_context(|| format!("backing up {}", a.db.display()))?;
        println!(
            "backed up {} to {} ({} bytes)",
            a.db.display(),
            b.path.display(),
            b.bytes
        );
        Ok(())
    })
}
