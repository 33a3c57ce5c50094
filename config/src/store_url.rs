//! What a store location may be, judged from its text alone: a local path, or a URL of a scheme
//! an object store serves. The coordinator checks every location of a job with it at submit
//! (it never opens stores); `sgwam-dataset` opens them, with the backends its build has.

/// The URL schemes a store location may have, each with the `sgwam-dataset` feature that
/// opens it (`None`: every build). A location without `://` is a local path.
pub const STORE_URL_SCHEMES: &[(&str, Option<&str>)] = &[
    ("file", None),
    ("s3", Some("s3")),
    ("s3a", Some("s3")),
    ("gs", Some("gcs")),
    ("az", Some("azure")),
    ("azure", Some("azure")),
    ("abfs", Some("azure")),
    ("abfss", Some("azure")),
    ("adl", Some("azure")),
];

/// What is wrong with `url` as a store location, judged from its text alone (no I/O, no build
/// features), so a service that never opens stores can refuse what no worker could open: a
/// local path, or a URL of one of [`STORE_URL_SCHEMES`] with a location after the scheme.
pub fn store_url_problem(url: &str) -> Option<String> {
    if url.trim().is_empty() {
        return Some("is empty".into());
    }
    let (scheme, rest) = url.split_once("://")?;
    if !STORE_URL_SCHEMES.iter().any(|(known, _)| *known == scheme) {
        let expected: Vec<&str> = STORE_URL_SCHEMES.iter().map(|(name, _)| *name).collect();
        let shown: String = scheme.chars().take(32).collect();
        return Some(format!(
            "unknown URL scheme `{shown}`, expected a path or one of {}",
            expected.join(", ")
        ));
    }
    if rest.trim_matches('/').is_empty() {
        return Some("URL has no location after the scheme".into());
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paths_and_known_schemes_pass_and_the_rest_is_named() {
        for ok in [
            "runs/x",
            "/abs/path",
            "file:///tmp/x",
            "s3://bucket/prefix",
            "gs://b",
            "az://c/p",
        ] {
            assert_eq!(store_url_problem(ok), None, "{ok}");
        }
        let unknown = store_url_problem("ftp://host/x").unwrap();
        assert!(
            unknown.contains("unknown URL scheme `ftp`") && unknown.contains("s3"),
            "{unknown}"
        );
        assert!(store_url_problem("s3://").unwrap().contains("no location"));
        assert!(
            store_url_problem("memory://x").is_some(),
            "no worker could reach it"
        );
        assert_eq!(store_url_problem(" ").as_deref(), Some("is empty"));
    }
}
