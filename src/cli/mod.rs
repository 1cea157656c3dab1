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

/// clap's parser of a count that must be at least 1 (episodes, labels, frames, steps...): a 0 ends in clap's
/// one-line error and exit 2, before any work.
pub(crate) fn positive(s: &str) -> Result<usize, String> {
    match s.trim().parse::<usize>() {
        Ok(0) => Err("must be at least 1".into()),
        Ok(n) => Ok(n),
        Err(_) => Err("expected a whole number of at least 1".into()),
    }
}

/// clap's parser of a positive, finite number (frames per second).
pub(crate) fn positive_f64(s: &str) -> Result<f64, String> {
    match s.trim().parse::<f64>() {
        Ok(x) if x > 0.0 && x.is_finite() => Ok(x),
        _ => Err("expected a positive number".into()),
    }
}

/// A progress bar on stderr, hidden when stderr is not a terminal.
pub(crate) fn progress(len: u64, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(len);
    if !std::io::stderr().is_terminal() {
        bar.set_draw_target(ProgressDrawTarget::hidden());
    }
    bar.set_style(bar_style("{msg} [{bar:30}] {pos}/{len} {rate} eta {eta}"));
    bar.set_message(what.to_string());
    bar
}

/// A bar style from `template`, where `{rate}` is the rate per second rounded for reading (`71.4/s`, `1234/s`).
pub(crate) fn bar_style(template: &str) -> ProgressStyle {
    ProgressStyle::with_template(template)
        .unwrap()
        .with_key(
            "rate",
            |s: &indicatif::ProgressState, w: &mut dyn std::fmt::Write| {
                let _ = write!(w, "{}/s", rounded_rate(s.per_sec()));
            },
        )
        .progress_chars("=> ")
}

/// A rate for reading: one decimal under 100, none above.
pub(crate) fn rounded_rate(r: f64) -> String {
    if r.is_finite() && r < 100.0 {
        format!("{r:.1}")
    } else {
        format!("{r:.0}")
    }
}

/// A duration for reading: `45 s`, `12 min 5 s`, `3 h 20 min`.
pub(crate) fn human_duration(s: f64) -> String {
    if !s.is_finite() || s < 0.0 {
        return "?".into();
    }
    let s = s.round() as u64;
    match s {
        0..60 => format!("{s} s"),
        60..3600 => format!("{} min {} s", s / 60, s % 60),
        _ => format!("{} h {} min", s / 3600, (s % 3600) / 60),
    }
}

/// How often a long command writes a plain progress line when stderr is not a terminal (under nohup, a pipe,
/// a background job or Slurm), where its bar is hidden: every `FBM_PROGRESS_SECONDS` seconds (30 by
/// default), so that a log file shows the run alive.
pub(crate) struct LogLines {
    pub(crate) on: bool,
    every: std::time::Duration,
    last: std::sync::Mutex<Option<std::time::Instant>>,
}

impl LogLines {
    pub(crate) fn new() -> LogLines {
        let secs = std::env::var("FBM_PROGRESS_SECONDS")
            .ok()
            .and_then(|v| v.parse::<f64>().ok())
            .filter(|s| s.is_finite() && *s >= 0.0)
            .unwrap_or(30.0);
        LogLines {
            on: !std::io::stderr().is_terminal(),
            every: std::time::Duration::from_secs_f64(secs),
            last: std::sync::Mutex::new(None),
        }
    }
    /// Whether a periodic line is due now (and, if so, the clock restarts).
    pub(crate) fn due(&self) -> bool {
        if !self.on {
            return false;
        }
        let mut last = self.last.lock().unwrap();
        let now = std::time::Instant::now();
        match *last {
            Some(t) if now.duration_since(t) < self.every => false,
            _ => {
                *last = Some(now);
                true
            }
        }
    }
    /// Starts the clock without a line (the first periodic line comes one interval after the start).
    pub(crate) fn start(&self) {
        *self.last.lock().unwrap() = Some(std::time::Instant::now());
    }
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
