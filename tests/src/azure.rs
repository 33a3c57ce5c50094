//! A real Azure Blob Storage emulator on loopback for the object-store tests: Azurite from
//! `.venv/azurite` (`scripts/setup.sh` installs it from npm), on a free port, with one
//! container, killed on drop. Processes reach it through its [`TestStore::env`]; code in the
//! test process through [`TestStore::options`].

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::SystemTime;

use base64::Engine;
use hmac::{Hmac, Mac};

use crate::object_store_server::{TestStore, create_once_up, free_port, status_line};
use crate::repo_root;

/// The emulator's well-known account and key (the same in every Azurite).
const ACCOUNT: &str = "devstoreaccount1";
const ACCOUNT_KEY: &str =
    "Eby8vdM02xNOcqFlqUwJPLlmEtlCDXJ1OUzFT50uSRZ6IFsuFq2UVErCz4I6tq/K1SZFPTOtr/KBHBeksoGMGw==";
/// The REST API version of the container request.
const API_VERSION: &str = "2021-08-06";

/// A running Azurite blob service with one container.
pub struct AzuriteServer {
    child: Child,
    port: u16,
    data: PathBuf,
    pub container: String,
}

impl Drop for AzuriteServer {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
        let _ = std::fs::remove_dir_all(&self.data);
    }
}

impl AzuriteServer {
    /// Starts the blob service and creates `container`. Panics, saying what to run, when
    /// Azurite is not installed: these tests are never skipped.
    pub fn start(container: &str) -> AzuriteServer {
        let binary = repo_root().join(".venv/azurite/node_modules/.bin/azurite-blob");
        assert!(
            binary.exists(),
            "Azurite is not installed at {}: run scripts/setup.sh (it installs it with npm)",
            binary.display()
        );
        let port = free_port();
        let data =
            std::env::temp_dir().join(format!("sgwam-azurite-{}-{port}", std::process::id()));
        let child = Command::new(&binary)
            .args(["--blobHost", "127.0.0.1", "--blobPort", &port.to_string()])
            .arg("--location")
            .arg(&data)
            .args(["--silent", "--skipApiVersionCheck"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("starting Azurite");
        let server = AzuriteServer {
            child,
            port,
            data,
            container: container.to_string(),
        };
        server.create_container();
        server
    }

    /// `http://127.0.0.1:<port>`.
    pub fn endpoint(&self) -> String {
        format!("http://127.0.0.1:{}", self.port)
    }

    /// Creates the container once the emulator answers.
    fn create_container(&self) {
        create_once_up("Azurite", self.port, "201", || self.put_container());
    }

    /// `PUT /<account>/<container>?restype=container`, signed with the account key (Shared
    /// Key); the status line of the answer.
    fn put_container(&self) -> std::io::Result<String> {
        let date = httpdate::fmt_http_date(SystemTime::now());
        let headers = format!("x-ms-date:{date}\nx-ms-version:{API_VERSION}\n");
        // The emulator's resource path names the account twice: once as the account, once
        // as the first segment of the URL's path.
        let resource = format!("/{ACCOUNT}/{ACCOUNT}/{}\nrestype:container", self.container);
        let to_sign = format!("PUT\n\n\n\n\n\n\n\n\n\n\n\n{headers}{resource}");
        let key = base64::engine::general_purpose::STANDARD
            .decode(ACCOUNT_KEY)
            .expect("the emulator's key is base64");
        let mut mac = Hmac::<sha2::Sha256>::new_from_slice(&key).expect("any key length");
        mac.update(to_sign.as_bytes());
        let signature =
            base64::engine::general_purpose::STANDARD.encode(mac.finalize().into_bytes());
        let request = format!(
            "PUT /{ACCOUNT}/{}?restype=container HTTP/1.1\r\nHost: 127.0.0.1:{}\r\n\
             x-ms-date: {date}\r\nx-ms-version: {API_VERSION}\r\n\
             Authorization: SharedKey {ACCOUNT}:{signature}\r\nContent-Length: 0\r\n\
             Connection: close\r\n\r\n",
            self.container, self.port
        );
        status_line(self.port, &request)
    }
}

impl TestStore for AzuriteServer {
    /// `az://<container>/<prefix>`.
    fn url(&self, prefix: &str) -> String {
        format!("az://{}/{}", self.container, prefix.trim_matches('/'))
    }

    /// The environment with which `object_store` (in a spawned binary) reaches the emulator:
    /// its account, key and path-style endpoint over plain HTTP.
    fn env(&self) -> Vec<(String, String)> {
        [
            ("AZURE_STORAGE_ACCOUNT_NAME", ACCOUNT.to_string()),
            ("AZURE_STORAGE_ACCOUNT_KEY", ACCOUNT_KEY.to_string()),
            (
                "AZURE_STORAGE_ENDPOINT",
                format!("{}/{ACCOUNT}", self.endpoint()),
            ),
            ("AZURE_ALLOW_HTTP", "true".to_string()),
        ]
        .into_iter()
        .map(|(key, value)| (key.to_string(), value))
        .collect()
    }
}
