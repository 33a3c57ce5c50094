//! The dataset library's integration tests, one binary: store round trips, the loader, the
//! simulator's demonstrations and the importers (each behind its feature).

mod common;

mod import_lerobot;
mod import_libero;
mod loader;
mod store_roundtrip;
mod synth;
