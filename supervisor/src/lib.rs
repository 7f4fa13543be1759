//! The supervisor: starts a pipeline from its file, runs it, stops it
//! cleanly and writes the run's report.
//!
//! [`pipeline`] loads and validates the file; [`run`] starts every stage as a
//! child process under a run-unique iceoryx2 prefix, watches them, and stops
//! them (SIGTERM, then SIGKILL); [`report`] turns what the stages recorded
//! into `frames.csv` and `report.json`, and [`report_page`] into
//! `report.html`.

pub mod arm;
pub mod control;
pub mod cpu;
pub mod csv;
pub mod maps;
pub mod pipeline;
pub mod report;
pub mod report_page;
pub mod restart;
pub mod run;
pub mod safety;
pub mod sweep;
