//! The commands of the `fbm` binary: their arguments (clap) and how their results are shown. Each calls the
//! library for the work itself.

pub mod bench;
pub mod data;
pub mod env;
pub mod prompt;
pub mod render;
pub mod report;
pub mod sweep;
pub mod train;

use std::io::IsTerminal;

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use fbm::report::stats::{iqm, mean};

/// A progress bar on stderr, hidden when stderr is not a terminal.
pub(crate) fn progress(len: u64, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(len);
    if !std::io::stderr().is_terminal() {
        bar.set_draw_target(ProgressDrawTarget::hidden());
    }
    bar.set_style(
        ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} {per_sec} eta {eta}")
            .unwrap()
            .progress_chars("=> "),
    );
    bar.set_message(what.to_string());
    bar
}

pub(crate) fn print_scores(title: &str, rows: &[(String, String, Vec<f64>)]) {
    println!("{title}");
    println!(
        "{:<16} {:<26} {:>10} {:>10} {:>9}",
        "setting", "task", "mean", "IQM", "episodes"
    );
    for (s, t, v) in rows {
        println!(
            "{s:<16} {t:<26} {:>10.1} {:>10.1} {:>9}",
            mean(v),
            iqm(v),
            v.len()
        );
    }
}
