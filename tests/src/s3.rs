//! A real S3-compatible server on loopback for the object-store tests: moto's server from the
//! project's `.venv` (`scripts/setup.sh` installs it), on a free port, with one bucket, killed
//! on drop. Processes reach it through the `AWS_*` variables of its [`TestStore::env`]; code
//! in the test process through [`TestStore::options`].

use std::process::{Child, Command, Stdio};

use crate::object_store_server::{TestStore, create_once_up, free_port, status_line};
use crate::venv_python;

/// A running moto S3 server with one bucket.
pub struct S3Server {
    child: Child,
    port: u16,
    pub bucket: String,
}

impl Drop for S3Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl S3Server {
    /// Starts the server and creates `bucket`. Panics, saying what to run, when moto is not
    /// installed: these tests are never skipped.
    pub fn start(bucket: &str) -> S3Server {
        let python = venv_python();
        let installed = Command::new(&python)
            .args(["-c", "import moto.server"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|status| status.success());
        assert!(
            installed,
            "moto's S3 server is not installed in {}: run scripts/setup.sh (it installs \
             scripts/requirements.txt, which pins moto[server])",
            python.display()
        );
        let port = free_port();
        let child = Command::new(&python)
            .args([
                "-m",
                "moto.server",
                "-H",
                "127.0.0.1",
                "-p",
                &port.to_string(),
            ])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("starting moto's S3 server");
        let server = S3Server {
            child,
            port,
            bucket: bucket.to_string(),
        };
        server.create_bucket();
        server
    }

    /// `http://127.0.0.1:<port>`.
    pub fn endpoint(&self) -> String {
        format!("http://127.0.0.1:{}", self.port)
    }

    /// Creates the bucket once the server answers (it takes a few seconds to start).
    fn create_bucket(&self) {
        let request = format!(
            "PUT /{} HTTP/1.1\r\nHost: 127.0.0.1:{}\r\nContent-Length: 0\r\nConnection: close\r\n\r\n",
            self.bucket, self.port
        );
        create_once_up("moto's S3 server", self.port, "200", || {
            status_line(self.port, &request)
        });
    }
}

impl TestStore for S3Server {
    /// `s3://<bucket>/<prefix>`.
    fn url(&self, prefix: &str) -> String {
        format!("s3://{}/{}", self.bucket, prefix.trim_matches('/'))
    }

    /// The environment with which `object_store` (in a spawned binary) reaches the server.
    fn env(&self) -> Vec<(String, String)> {
        [
            ("AWS_ENDPOINT", self.endpoint()),
            ("AWS_ALLOW_HTTP", "true".into()),
            ("AWS_ACCESS_KEY_ID", "testing".into()),
            ("AWS_SECRET_ACCESS_KEY", "testing".into()),
            ("AWS_REGION", "us-east-1".into()),
        ]
        .into_iter()
        .map(|(key, value)| (key.to_string(), value))
        .collect()
    }
}
