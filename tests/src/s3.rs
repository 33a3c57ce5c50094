//! A real S3-compatible server on loopback for the object-store tests: moto's server from the
//! project's `.venv` (`scripts/setup.sh` installs it), on a free port, with one bucket, killed
//! on drop. Processes reach it through the `AWS_*` variables of [`S3Server::env`]; code in the
//! test process through [`S3Server::options`].

use std::io::{Read, Write};
use std::net::TcpStream;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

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
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|listener| listener.local_addr())
            .map(|address| address.port())
            .expect("a free loopback port");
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

    /// `s3://<bucket>/<prefix>`.
    pub fn url(&self, prefix: &str) -> String {
        format!("s3://{}/{}", self.bucket, prefix.trim_matches('/'))
    }

    /// The environment with which `object_store` (in a spawned binary) reaches the server.
    pub fn env(&self) -> Vec<(String, String)> {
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

    /// The same settings as `object_store` builder options, for
    /// `StoreLocation::open_with_options` in the test process.
    pub fn options(&self) -> Vec<(String, String)> {
        self.env()
            .into_iter()
            .map(|(key, value)| (key.to_ascii_lowercase(), value))
            .collect()
    }

    /// Creates the bucket once the server answers (it takes a few seconds to start).
    fn create_bucket(&self) {
        let deadline = Instant::now() + Duration::from_secs(60);
        loop {
            match self.put_bucket() {
                Ok(status) if status.split_whitespace().nth(1) == Some("200") => return,
                Ok(status) => panic!("moto refused to create bucket {}: {status}", self.bucket),
                Err(err) => assert!(
                    Instant::now() < deadline,
                    "moto's S3 server did not answer on port {} within 60 s: {err}",
                    self.port
                ),
            }
            std::thread::sleep(Duration::from_millis(200));
        }
    }

    /// `PUT /<bucket>`; the status line of the answer.
    fn put_bucket(&self) -> std::io::Result<String> {
        let mut stream = TcpStream::connect(("127.0.0.1", self.port))?;
        stream.set_read_timeout(Some(Duration::from_secs(10)))?;
        write!(
            stream,
            "PUT /{} HTTP/1.1\r\nHost: 127.0.0.1:{}\r\nContent-Length: 0\r\nConnection: close\r\n\r\n",
            self.bucket, self.port
        )?;
        let mut answer = String::new();
        stream.read_to_string(&mut answer)?;
        Ok(answer.lines().next().unwrap_or_default().to_string())
    }
}
