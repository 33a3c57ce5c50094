//! The schema migrations, embedded in the binary.
//!
//! Each backend has its own folder (`migrations/sqlite`, `migrations/postgres`) because DDL
//! differs (autoincrement keys, clustered tables); the queries are shared. They are embedded
//! with `include_str!` through sqlx's public `MigrationSource`, which gives what
//! `sqlx::migrate!` gives without building sqlx's proc-macro crate (and a second copy of the
//! database drivers) on every machine. A test checks the list against the folders.

use std::borrow::Cow;
use std::future::Future;
use std::pin::Pin;

use sqlx::error::BoxDynError;
use sqlx::migrate::{Migration, MigrationSource, MigrationType, Migrator};

/// One embedded migration file: (version, description, SQL).
type Embedded = (i64, &'static str, &'static str);

/// SQLite migrations, in version order.
pub(super) const SQLITE: &[Embedded] = &[
    (
        1,
        "init",
        include_str!("../../migrations/sqlite/0001_init.sql"),
    ),
    (
        2,
        "sweeps",
        include_str!("../../migrations/sqlite/0002_sweeps.sql"),
    ),
    (
        3,
        "faults",
        include_str!("../../migrations/sqlite/0003_faults.sql"),
    ),
    (
        4,
        "evaluations",
        include_str!("../../migrations/sqlite/0004_evaluations.sql"),
    ),
];

/// Postgres migrations, in version order (same versions as SQLite).
pub(super) const POSTGRES: &[Embedded] = &[
    (
        1,
        "init",
        include_str!("../../migrations/postgres/0001_init.sql"),
    ),
    (
        2,
        "sweeps",
        include_str!("../../migrations/postgres/0002_sweeps.sql"),
    ),
    (
        3,
        "faults",
        include_str!("../../migrations/postgres/0003_faults.sql"),
    ),
    (
        4,
        "evaluations",
        include_str!("../../migrations/postgres/0004_evaluations.sql"),
    ),
];

/// A [`MigrationSource`] over embedded files.
#[derive(Debug)]
struct EmbeddedSource(&'static [Embedded]);

impl MigrationSource<'static> for EmbeddedSource {
    fn resolve(
        self,
    ) -> Pin<Box<dyn Future<Output = Result<Vec<Migration>, BoxDynError>> + Send + 'static>> {
        let migrations = self
            .0
            .iter()
            .map(|(version, description, sql)| {
                Migration::new(
                    *version,
                    Cow::Borrowed(*description),
                    MigrationType::Simple,
                    Cow::Borrowed(*sql),
                    false,
                )
            })
            .collect();
        Box::pin(async move { Ok(migrations) })
    }
}

/// The migrator of one backend's embedded migrations.
pub(super) async fn migrator(
    files: &'static [Embedded],
) -> Result<Migrator, sqlx::migrate::MigrateError> {
    Migrator::new(EmbeddedSource(files)).await
}

#[cfg(test)]
mod tests {
    use super::*;

    fn on_disk(folder: &str) -> Vec<String> {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("migrations")
            .join(folder);
        let mut names: Vec<String> = std::fs::read_dir(dir)
            .unwrap()
            .map(|entry| entry.unwrap().file_name().into_string().unwrap())
            .filter(|name| name.ends_with(".sql"))
            .collect();
        names.sort();
        names
    }

    fn embedded(files: &[Embedded]) -> Vec<String> {
        files
            .iter()
            .map(|(version, description, _)| format!("{version:04}_{description}.sql"))
            .collect()
    }

    #[test]
    fn every_migration_file_is_embedded_for_both_backends() {
        assert_eq!(embedded(SQLITE), on_disk("sqlite"));
        assert_eq!(embedded(POSTGRES), on_disk("postgres"));
    }
}
