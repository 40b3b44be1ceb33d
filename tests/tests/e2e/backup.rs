//! The database file at both ends: `backup` copies a live database while the coordinator
//! serves (and the copy opens as a coordinator database with the same rows), and a corrupt or
//! foreign file at start-up is refused with a clear error and left byte for byte as it was.

use std::path::Path;

use drfsearch_coordinator::Coordinator;
use drfsearch_coordinator::store::backup::backup;
use sha2::{Digest, Sha256};

use super::coordinator_grpc::support::*;

fn digest(p: &Path) -> String {
    hex::encode(Sha256::digest(std::fs::read(p).expect("read")))
}

async fn scalar(pool: &sqlx::SqlitePool, sql: &'static str) -> i64 {
    sqlx::query_scalar(sql).fetch_one(pool).await.expect(sql)
}

#[tokio::test]
async fn a_live_database_is_backed_up_while_the_coordinator_serves() {
    let dir = tempfile::tempdir().expect("tempdir");
    let db = dir.path().join("r.db");
    let mut h = start(&db, test_config(), None).await;
    h.search
        .submit_batch(request(2, 2, "backup"))
        .await
        .expect("submit");
    let w = h.register().await;
    // Half the shards done: the backup is taken mid-batch, with the WAL in use.
    let leases = poll(&mut h.work, &w, 2).await;
    for l in &leases {
        complete(&mut h.work, &w, l).await;
    }
    let out = dir.path().join("backups/r-copy.db");
    std::fs::create_dir_all(out.parent().expect("parent")).expect("mkdir");
    std::fs::write(&out, b"an older backup").expect("old backup");
    // Writers keep going while it copies.
    let writer = {
        let mut work = h.work.clone();
        let w = w.clone();
        tokio::spawn(async move {
            loop {
                let leases = poll(&mut work, &w, 1).await;
                let Some(l) = leases.first() else { break };
                complete(&mut work, &w, l).await;
            }
        })
    };
    let b = backup(&db, &out).await.expect("backup");
    writer.await.expect("writer");
    assert!(b.bytes > 0);
    let left: Vec<_> = std::fs::read_dir(out.parent().expect("parent"))
        .expect("list")
        .map(|e| e.expect("entry").file_name())
        .collect();
    assert_eq!(left, ["r-copy.db"], "no temporary file is left");
    // The copy is a complete, consistent coordinator database.
    let copy = Coordinator::open(&out, test_config())
        .await
        .expect("open the copy");
    let pool = copy.store.pool();
    let results = scalar(pool, "SELECT COUNT(*) FROM combination_results").await;
    let done = scalar(pool, "SELECT COUNT(*) FROM shards WHERE status = 'done'").await;
    assert!(results >= 2 * leases.len() as i64, "{results}");
    // Every done shard's rows; at most one more shard's, stored but not yet marked done (its
    // rows go in before the closing transaction, and the writer reports one at a time).
    assert!(
        (2 * done..=2 * done + 2).contains(&results),
        "{results} rows for {done} done shards of 2"
    );
    assert_eq!(scalar(pool, "SELECT COUNT(*) FROM batches").await, 1);
    copy.store.close().await;
    // A missing database is an error, not a new empty one.
    let e = backup(&dir.path().join("nope.db"), &dir.path().join("x.db"))
        .await
        .expect_err("missing");
    assert!(e.to_string().contains("no database"), "{e}");
    assert!(!dir.path().join("nope.db").exists());
    h.stop().await;
}

#[tokio::test]
async fn a_corrupt_or_foreign_database_is_refused_and_left_unchanged() {
    let dir = tempfile::tempdir().expect("tempdir");
    // Not SQLite at all.
    let text = dir.path().join("notes.db");
    std::fs::write(&text, "these are my notes, not a database\n".repeat(50)).expect("write");
    // Another program's SQLite database.
    let foreign = dir.path().join("shop.db");
    {
        let pool = sqlx::SqlitePool::connect_with(
            sqlx::sqlite::SqliteConnectOptions::new()
                .filename(&foreign)
                .create_if_missing(true),
        )
        .await
        .expect("create");
        sqlx::query("CREATE TABLE customers (id INTEGER PRIMARY KEY, name TEXT)")
            .execute(&pool)
            .await
            .expect("table");
        sqlx::query("INSERT INTO customers (name) VALUES ('Ada')")
            .execute(&pool)
            .await
            .expect("row");
        pool.close().await;
    }
    // One of ours, damaged: every page after the first overwritten.
    let damaged = dir.path().join("damaged.db");
    {
        let h = start(&damaged, test_config(), None).await;
        h.stop().await;
        let mut bytes = std::fs::read(&damaged).expect("read");
        assert!(bytes.len() > 8192, "{} bytes", bytes.len());
        let page = u16::from_be_bytes([bytes[16], bytes[17]]) as usize;
        for b in &mut bytes[page..] {
            *b = 0xA5;
        }
        std::fs::write(&damaged, bytes).expect("damage");
    }
    for (path, says) in [
        (&text, "is not an SQLite database"),
        (&foreign, "is not a drfsearch database"),
        (&damaged, "is corrupt"),
    ] {
        let before = digest(path);
        let e = Coordinator::open(path, test_config())
            .await
            .expect_err("refused");
        let msg = e.to_string();
        assert!(msg.contains(says), "{}: {msg}", path.display());
        assert!(msg.contains("left unchanged"), "{msg}");
        assert_eq!(digest(path), before, "{} was modified", path.display());
        for suffix in ["-wal", "-journal"] {
            let side = format!("{}{suffix}", path.display());
            assert!(!Path::new(&side).exists(), "{side} was created");
        }
    }
    // An empty file is a new database.
    let empty = dir.path().join("empty.db");
    std::fs::write(&empty, b"").expect("empty");
    let c = Coordinator::open(&empty, test_config())
        .await
        .expect("empty file");
    c.store.close().await;
}
