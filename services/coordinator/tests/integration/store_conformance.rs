//! Runs the job-store conformance suite against SQLite (in memory and on disk) always, and
//! against Postgres when `SGWAM_TEST_POSTGRES_URL` is set (scripts/with-postgres.sh sets it).

use sgwam_coordinator::store::{JobStore, SqlJobStore, conformance};

#[tokio::test]
async fn sqlite_in_memory_passes_the_suite() {
    let store = SqlJobStore::connect("sqlite::memory:").await.unwrap();
    conformance::run_all(&store).await;
}

#[tokio::test]
async fn sqlite_file_passes_the_suite_and_survives_a_reopen() {
    let dir = std::env::temp_dir().join(format!("sgwam-store-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let url = format!("sqlite://{}?mode=rwc", dir.join("jobs.db").display());
    let store = SqlJobStore::connect(&url).await.unwrap();
    conformance::run_all(&store).await;
    let jobs_before = store.count_jobs_by_state().await.unwrap();
    drop(store);
    // A coordinator restart: migrations are applied once and the data is still there.
    let reopened = SqlJobStore::connect(&url).await.unwrap();
    assert_eq!(reopened.count_jobs_by_state().await.unwrap(), jobs_before);
    drop(reopened);
    std::fs::remove_dir_all(dir).unwrap();
}

#[tokio::test]
async fn postgres_passes_the_suite() {
    let Ok(base_url) = std::env::var("SGWAM_TEST_POSTGRES_URL") else {
        eprintln!(
            "SGWAM_TEST_POSTGRES_URL is not set: Postgres conformance skipped (see scripts/with-postgres.sh)"
        );
        return;
    };
    let url = fresh_database(&base_url).await;
    let store = SqlJobStore::connect(&url).await.unwrap();
    assert_eq!(store.backend_name(), "postgres");
    conformance::run_all(&store).await;
    let reopened = SqlJobStore::connect(&url).await.unwrap();
    assert_eq!(
        reopened.count_jobs_by_state().await.unwrap(),
        store.count_jobs_by_state().await.unwrap(),
        "migrations are idempotent"
    );
}

/// Creates an empty database next to the one in `base_url` and returns its URL, so every run
/// of the suite starts from an empty schema.
async fn fresh_database(base_url: &str) -> String {
    use sqlx::Connection;
    let name = format!(
        "sgwam_conformance_{}_{}",
        std::process::id(),
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap()
            .as_nanos()
    );
    let mut connection = sqlx::PgConnection::connect(base_url).await.unwrap();
    sqlx::query(&format!("CREATE DATABASE {name}"))
        .execute(&mut connection)
        .await
        .unwrap();
    let (without_query, query) = match base_url.split_once('?') {
        Some((head, query)) => (head, format!("?{query}")),
        None => (base_url, String::new()),
    };
    let scheme_end = without_query.find("://").map_or(0, |index| index + 3);
    let path_start = without_query[scheme_end..]
        .find('/')
        .map(|index| index + scheme_end);
    let server = match path_start {
        Some(index) => &without_query[..index],
        None => without_query,
    };
    format!("{server}/{name}{query}")
}
