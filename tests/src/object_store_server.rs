//! What the local object-store servers of the tests share ([`crate::s3`], [`crate::azure`]):
//! the [`TestStore`] view of a server, a free loopback port, one raw HTTP request, and
//! creating the server's bucket once it answers.

use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

/// A local object-store server the tests write to through `object_store`: the URL of a
/// prefix in it, the environment a spawned binary reaches it with, and the same settings as
/// builder options for the test process.
pub trait TestStore {
    fn url(&self, prefix: &str) -> String;
    fn env(&self) -> Vec<(String, String)>;
    /// [`Self::env`] as `object_store` builder options, for
    /// `StoreLocation::open_with_options` in the test process.
    fn options(&self) -> Vec<(String, String)> {
        self.env()
            .into_iter()
            .map(|(key, value)| (key.to_ascii_lowercase(), value))
            .collect()
    }
}

/// A port no one listens on now.
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|listener| listener.local_addr())
        .map(|address| address.port())
        .expect("a free loopback port")
}

/// Sends `request` (a whole HTTP/1.1 request with `Connection: close`) to the loopback
/// `port`; the status line of the answer.
pub fn status_line(port: u16, request: &str) -> std::io::Result<String> {
    let mut stream = TcpStream::connect(("127.0.0.1", port))?;
    stream.set_read_timeout(Some(Duration::from_secs(10)))?;
    stream.write_all(request.as_bytes())?;
    let mut answer = String::new();
    stream.read_to_string(&mut answer)?;
    Ok(answer.lines().next().unwrap_or_default().to_string())
}

/// Retries `create` (a request that makes the server's bucket) until the server answers,
/// at most 60 s; panics naming `server` when it refuses with another status than `created`
/// or never answers.
pub fn create_once_up(
    server: &str,
    port: u16,
    created: &str,
    create: impl Fn() -> std::io::Result<String>,
) {
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        match create() {
            Ok(status) if status.split_whitespace().nth(1) == Some(created) => return,
            Ok(status) => panic!("{server} refused to create its bucket: {status}"),
            Err(err) => assert!(
                Instant::now() < deadline,
                "{server} did not answer on port {port} within 60 s: {err}"
            ),
        }
        std::thread::sleep(Duration::from_millis(200));
    }
}
