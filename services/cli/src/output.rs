//! Writing answers to standard output. Both writers return a closed pipe as an error of kind
//! `BrokenPipe`, which `main` turns into a quiet exit (`sgwam list | head`).

use std::io::Write;

use serde::Serialize;

/// Writes `text` as it is.
pub fn text(text: &str) -> anyhow::Result<()> {
    let mut stdout = std::io::stdout().lock();
    stdout.write_all(text.as_bytes())?;
    stdout.flush()?;
    Ok(())
}

/// Writes `value` as one pretty-printed JSON document and a newline (`--json`).
pub fn json<T: Serialize>(value: &T) -> anyhow::Result<()> {
    // Rendered first, so that a failed write is the io::Error itself (serde_json's own
    // error would hide its kind from `is_broken_pipe`).
    let mut document = serde_json::to_string_pretty(value)?;
    document.push('\n');
    text(&document)
}
