//! The database file's safety at both ends of its life: [`preflight`] checks an existing file
//! before the coordinator touches it, and [`backup`] copies a live database.
//!
//! Opening a file for the coordinator changes it (WAL mode, migrations), so a wrong `--db`
//! (another program's SQLite file, a text file, a damaged copy) would be altered before any
//! error. [`preflight`] looks first: the SQLite header, then, over a read-only connection, an
//! integrity check and the tables. A file that is not SQLite, is corrupt, or holds tables but
//! no migration history of ours is refused with a clear error and left exactly as it was.
//!
//! [`backup`] uses `VACUUM INTO`, which reads one consistent snapshot of the database (a read
//! transaction: the coordinator keeps writing meanwhile, WAL readers never block writers) and
//! writes a compact copy. It writes to a temporary file beside the target and renames it, so
//! the target is either the previous backup or a complete new one, never half of one.
//!
//! The rename would replace whatever the target is, so [`backup`] first refuses a target that
//! is the database itself or one of its `-wal`, `-shm` or `-journal` files, by path (after
//! resolving symlinks) and by device and inode (a hard link), and a target that is itself a
//! live SQLite database (a `-wal` or `-shm` beside it): renaming over the live file would leave
//! the coordinator writing to an unlinked inode while its WAL no longer matches the file at the
//! path, and every later write would be lost at the next restart. The temporary file is created
//! exclusively under a random name (`O_EXCL`: never a file or symlink someone put there).

use std::path::{Path, PathBuf};

use sqlx::sqlite::{SqliteConnectOptions, SqlitePoolOptions};

use crate::error::{Error, Result};

/// The first 16 bytes of every SQLite 3 database file.
const SQLITE_HEADER: &[u8; 16] = b"SQLite format 3\0";

fn refuse(path: &Path, why: impl std::fmt::Display) -> Error {
    Error::FailedPrecondition(format!(
        "the database file {} {why}; it was left unchanged (is --db the right file?)",
        path.display()
    ))
}

/// Checks an existing database file without changing it: SQLite, intact, and either empty or
/// ours (it has our migration history). A missing or empty file passes (it will be created).
pub async fn preflight(path: &Path) -> Result<()> {
    let mut header = [0u8; 16];
    let n = match std::fs::File::open(path) {
        Ok(mut f) => {
            use std::io::Read;
            let mut read = 0;
            while read < header.len() {
                match f.read(&mut header[read..]) {
                    Ok(0) => break,
                    Ok(k) => read += k,
                    Err(e) => return Err(refuse(path, format_args!("cannot be read ({e})"))),
                }
            }
            read
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(refuse(path, format_args!("cannot be opened ({e})"))),
    };
    if n == 0 {
        return Ok(());
    }
    if n < header.len() || &header != SQLITE_HEADER {
        return Err(refuse(path, "is not an SQLite database"));
    }
    // Without a WAL beside it the file alone is the whole database: open it immutable, so not
    // even a `-shm` or `-wal` file is created. With one (a coordinator running, or stopped
    // without a checkpoint), read it the WAL-aware way: the file alone may be mid-checkpoint.
    let wal = PathBuf::from(format!("{}-wal", path.display()));
    let opts = SqliteConnectOptions::new()
        .filename(path)
        .read_only(true)
        .immutable(!wal.exists())
        .create_if_missing(false);
    let pool = SqlitePoolOptions::new()
        .max_connections(1)
        .connect_with(opts)
        .await
        .map_err(|e| refuse(path, format_args!("cannot be opened as SQLite ({e})")))?;
    let checked = async {
        let problems: Vec<String> = sqlx::query_scalar("PRAGMA quick_check(5)")
            .fetch_all(&pool)
            .await
            .map_err(|e| refuse(path, format_args!("is corrupt ({e})")))?;
        if problems != ["ok"] {
            return Err(refuse(
                path,
                format_args!("is corrupt ({})", problems.join("; ")),
            ));
        }
        let tables: Vec<String> = sqlx::query_scalar(
            "SELECT name FROM sqlite_master WHERE type = 'table' AND name NOT LIKE 'sqlite_%'
             ORDER BY name",
        )
        .fetch_all(&pool)
        .await
        .map_err(|e| refuse(path, format_args!("is corrupt ({e})")))?;
        if !tables.is_empty() && !tables.iter().any(|t| t == "_sqlx_migrations") {
            let shown: Vec<&str> = tables.iter().take(5).map(String::as_str).collect();
            return Err(refuse(
                path,
                format_args!(
                    "is not a drfsearch database: it has tables ({}{}) but no drfsearch \
                     migration history",
                    shown.join(", "),
                    if tables.len() > 5 { ", ..." } else { "" }
                ),
            ));
        }
        Ok(())
    }
    .await;
    pool.close().await;
    checked
}

/// What a backup wrote.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Backup {
    pub path: PathBuf,
    pub bytes: u64,
}

/// The files SQLite keeps beside a database: its WAL, shared-memory index and rollback journal.
const COMPANIONS: [&str; 3] = ["-wal", "-shm", "-journal"];

/// `p` with its directory resolved (the file itself need not exist).
fn resolved(p: &Path) -> Option<PathBuf> {
    if let Ok(c) = p.canonicalize() {
        return Some(c);
    }
    let parent = match p.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.canonicalize().ok()?,
        _ => std::env::current_dir().ok()?,
    };
    Some(parent.join(p.file_name()?))
}

fn with_suffix(p: &Path, suffix: &str) -> PathBuf {
    let mut s = p.as_os_str().to_owned();
    s.push(suffix);
    PathBuf::from(s)
}

/// Refuses a backup target that is the database, one of its companion files, or another live
/// SQLite database (see the module docs).
fn check_target(db: &Path, out: &Path) -> Result<()> {
    let refuse = |why: String| {
        Err(Error::FailedPrecondition(format!(
            "refusing to back up to {}: {why}; nothing was written",
            out.display()
        )))
    };
    let (Some(db_path), Some(out_path)) = (resolved(db), resolved(out)) else {
        return refuse("its directory does not exist".into());
    };
    let db_files: Vec<PathBuf> = std::iter::once(db_path.clone())
        .chain(COMPANIONS.iter().map(|s| with_suffix(&db_path, s)))
        .collect();
    if db_files.contains(&out_path) {
        return refuse(format!(
            "it is the database {} or one of its own files",
            db.display()
        ));
    }
    #[cfg(unix)]
    if let Ok(target) = std::fs::metadata(out) {
        use std::os::unix::fs::MetadataExt;
        let same = db_files
            .iter()
            .filter_map(|f| std::fs::metadata(f).ok())
            .any(|m| (m.dev(), m.ino()) == (target.dev(), target.ino()));
        if same {
            return refuse(format!(
                "it is the same file as the database {} or one of its own files (a link)",
                db.display()
            ));
        }
    }
    if let Some(live) = COMPANIONS[..2]
        .iter()
        .map(|s| with_suffix(&out_path, s))
        .find(|f| f.exists())
    {
        return refuse(format!(
            "it is a live SQLite database ({} is beside it)",
            live.display()
        ));
    }
    Ok(())
}

/// Copies the live database at `db` to `out` (`VACUUM INTO` a temporary file beside `out`,
/// checked, then renamed over `out`). Safe while a coordinator writes to `db`; refuses an `out`
/// that is the database, one of its files or another live database.
pub async fn backup(db: &Path, out: &Path) -> Result<Backup> {
    if !db.exists() {
        return Err(Error::FailedPrecondition(format!(
            "no database at {}",
            db.display()
        )));
    }
    check_target(db, out)?;
    preflight(db).await?;
    let name = out
        .file_name()
        .ok_or_else(|| Error::FailedPrecondition(format!("{} is not a file path", out.display())))?
        .to_string_lossy()
        .into_owned();
    let io = |what: &'static str| move |e: std::io::Error| Error::Internal(format!("{what}: {e}"));
    // Created here, exclusively (`O_EXCL` never follows a symlink): `VACUUM INTO` writes into
    // an empty file, and this one is ours.
    let tmp = out.with_file_name(format!(".{name}.partial-{}", uuid::Uuid::new_v4().simple()));
    std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(&tmp)
        .map_err(io("creating the temporary backup file"))?;
    // No journal mode or other setting is changed on the source: only read.
    let opts = SqliteConnectOptions::new()
        .filename(db)
        .create_if_missing(false)
        .busy_timeout(std::time::Duration::from_secs(30));
    let pool = match SqlitePoolOptions::new()
        .max_connections(1)
        .connect_with(opts)
        .await
    {
        Ok(p) => p,
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            return Err(Error::db("opening the database to back up")(e));
        }
    };
    let copied = sqlx::query("VACUUM INTO ?")
        .bind(tmp.to_string_lossy().into_owned())
        .execute(&pool)
        .await
        .map_err(Error::db("copying the database (VACUUM INTO)"));
    pool.close().await;
    if let Err(e) = copied {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    // The copy must itself pass the start-up check before it replaces anything.
    if let Err(e) = preflight(&tmp).await {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    // Checked again just before the rename: the target may have changed meanwhile.
    if let Err(e) = check_target(db, out) {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    drfsearch_sim::files::persist(&tmp, out).map_err(io("renaming the backup into place"))?;
    let bytes = std::fs::metadata(out)
        .map_err(io("reading the backup's size"))?
        .len();
    Ok(Backup {
        path: out.to_path_buf(),
        bytes,
    })
}
