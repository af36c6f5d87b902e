//! Progress of the long jobs: an indicatif bar when stderr is a terminal, otherwise a log
//! line every few seconds (position, rate, ETA and the job's message, e.g. the loss), so a
//! job run under `nohup`, a CI runner or a pipe is not silent for minutes.
//!
//! `VLA_ATTC_PROGRESS=bar|lines` overrides the choice; `VLA_ATTC_PROGRESS_EVERY=SECONDS`
//! sets the interval of the lines (default 5; 0 logs every update). Lines go through
//! `tracing` (stderr, text or `--log-format json`), or to a sink given by the caller.

use std::io::IsTerminal as _;
use std::sync::{Arc, Mutex, PoisonError};
use std::time::{Duration, Instant};

/// Where the lines of a [`Progress`] in line mode go.
pub type Sink = Arc<dyn Fn(&str) + Send + Sync>;

/// Default seconds between two progress lines.
pub const DEFAULT_EVERY: Duration = Duration::from_secs(5);

/// A job's progress: a bar on a terminal, periodic lines otherwise.
pub struct Progress {
    what: String,
    len: u64,
    mode: Mode,
}

enum Mode {
    Bar(indicatif::ProgressBar),
    Lines(Mutex<Lines>),
}

struct Lines {
    every: Duration,
    sink: Option<Sink>,
    pos: u64,
    /// Where this run started (a resumed job counts its rate from here).
    first: u64,
    start: Instant,
    last: Option<Instant>,
    msg: String,
}

impl Progress {
    /// A bar when stderr is a terminal, else lines every `VLA_ATTC_PROGRESS_EVERY` seconds
    /// (see the module docs for the overrides).
    pub fn new(len: u64, what: &str) -> Progress {
        let forced = std::env::var("VLA_ATTC_PROGRESS").ok();
        let bar = match forced.as_deref() {
            Some("bar") => true,
            Some("lines") => false,
            _ => std::io::stderr().is_terminal(),
        };
        if bar {
            Progress::bar(len, what)
        } else {
            Progress::lines(len, what, every_from_env(), None)
        }
    }

    /// An indicatif bar on stderr.
    pub fn bar(len: u64, what: &str) -> Progress {
        let bar = indicatif::ProgressBar::new(len);
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "{msg:>12} [{elapsed_precise}] {wide_bar} {pos}/{len} ({per_sec}, eta {eta})",
            )
            .expect("a valid progress template"),
        );
        bar.set_message(what.to_string());
        Progress {
            what: what.to_string(),
            len,
            mode: Mode::Bar(bar),
        }
    }

    /// Lines at most every `every` (and at the end); to `sink`, or `tracing` when `None`.
    pub fn lines(len: u64, what: &str, every: Duration, sink: Option<Sink>) -> Progress {
        Progress {
            what: what.to_string(),
            len,
            mode: Mode::Lines(Mutex::new(Lines {
                every,
                sink,
                pos: 0,
                first: 0,
                start: Instant::now(),
                last: None,
                msg: String::new(),
            })),
        }
    }

    /// Sets the position without logging (where a resumed job starts).
    pub fn set_position(&self, pos: u64) {
        match &self.mode {
            Mode::Bar(bar) => bar.set_position(pos),
            Mode::Lines(l) => {
                let mut l = l.lock().unwrap_or_else(PoisonError::into_inner);
                l.pos = pos;
                l.first = pos;
                l.start = Instant::now();
            }
        }
    }

    /// Advances by `n`; in line mode logs when the interval has passed.
    pub fn inc(&self, n: u64) {
        match &self.mode {
            Mode::Bar(bar) => bar.inc(n),
            Mode::Lines(l) => {
                let mut l = l.lock().unwrap_or_else(PoisonError::into_inner);
                l.pos += n;
                let now = Instant::now();
                if l.last.is_none_or(|t| now.duration_since(t) >= l.every) {
                    l.last = Some(now);
                    let line = l.line(&self.what, self.len);
                    l.emit(&line);
                }
            }
        }
    }

    /// The job's own words after the numbers (e.g. `loss 0.1234`).
    pub fn set_message(&self, msg: impl Into<String>) {
        let msg = msg.into();
        match &self.mode {
            Mode::Bar(bar) => bar.set_message(format!("{} {msg}", self.what)),
            Mode::Lines(l) => l.lock().unwrap_or_else(PoisonError::into_inner).msg = msg,
        }
    }

    /// Removes the bar; in line mode logs a last line (unless nothing moved since the last).
    pub fn finish(&self) {
        match &self.mode {
            Mode::Bar(bar) => bar.finish_and_clear(),
            Mode::Lines(l) => {
                let l = l.lock().unwrap_or_else(PoisonError::into_inner);
                if l.pos > l.first {
                    let line = format!("{} (done)", l.line(&self.what, self.len));
                    l.emit(&line);
                }
            }
        }
    }

    /// Whether this shows a bar (stderr is a terminal).
    pub fn is_bar(&self) -> bool {
        matches!(self.mode, Mode::Bar(_))
    }
}

impl Lines {
    fn line(&self, what: &str, len: u64) -> String {
        let secs = self.start.elapsed().as_secs_f64();
        let done = self.pos.saturating_sub(self.first);
        let rate = if secs > 0.0 { done as f64 / secs } else { 0.0 };
        let eta = if rate > 0.0 && len > self.pos {
            format_secs((len - self.pos) as f64 / rate)
        } else if self.pos >= len {
            "0s".into()
        } else {
            "?".into()
        };
        let pct = if len > 0 {
            100.0 * self.pos as f64 / len as f64
        } else {
            100.0
        };
        let mut line = format!(
            "{what}: {}/{len} ({pct:.0}%), {rate:.2}/s, elapsed {}, eta {eta}",
            self.pos,
            format_secs(secs)
        );
        if !self.msg.is_empty() {
            line.push_str(", ");
            line.push_str(&self.msg);
        }
        line
    }

    fn emit(&self, line: &str) {
        match &self.sink {
            Some(sink) => sink(line),
            None => tracing::info!(target: "vla_attc::progress", "{line}"),
        }
    }
}

fn every_from_env() -> Duration {
    std::env::var("VLA_ATTC_PROGRESS_EVERY")
        .ok()
        .and_then(|s| s.trim().parse::<f64>().ok())
        .filter(|s| s.is_finite() && *s >= 0.0)
        .map_or(DEFAULT_EVERY, Duration::from_secs_f64)
}

/// `75s` -> `1m15s`, `4000s` -> `1h06m`.
fn format_secs(s: f64) -> String {
    let s = s.max(0.0).round() as u64;
    match s {
        0..=59 => format!("{s}s"),
        60..=3599 => format!("{}m{:02}s", s / 60, s % 60),
        _ => format!("{}h{:02}m", s / 3600, (s % 3600) / 60),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn collecting() -> (Sink, Arc<Mutex<Vec<String>>>) {
        let lines = Arc::new(Mutex::new(Vec::new()));
        let l = Arc::clone(&lines);
        let sink: Sink = Arc::new(move |s: &str| l.lock().unwrap().push(s.to_string()));
        (sink, lines)
    }

    #[test]
    fn lines_carry_position_rate_eta_and_the_message() {
        let (sink, lines) = collecting();
        let p = Progress::lines(4, "train", Duration::ZERO, Some(sink));
        assert!(!p.is_bar());
        p.set_message("loss 0.5000");
        p.inc(1);
        p.inc(1);
        p.finish();
        let lines = lines.lock().unwrap();
        assert_eq!(lines.len(), 3, "{lines:?}");
        assert!(lines[0].starts_with("train: 1/4 (25%), "), "{}", lines[0]);
        assert!(lines[1].starts_with("train: 2/4 (50%), "), "{}", lines[1]);
        for l in lines.iter() {
            assert!(l.contains("/s, elapsed ") && l.contains(", eta "), "{l}");
            assert!(l.ends_with("loss 0.5000") || l.ends_with("(done)"), "{l}");
        }
        assert!(lines[2].ends_with("(done)"));
    }

    #[test]
    fn lines_are_throttled_and_a_resumed_run_counts_from_where_it_starts() {
        let (sink, lines) = collecting();
        let p = Progress::lines(100, "curate", Duration::from_secs(3600), Some(sink));
        p.set_position(40);
        for _ in 0..10 {
            p.inc(1);
        }
        p.finish();
        let lines = lines.lock().unwrap();
        // The first update logs, the rest fall inside the interval; then the final line.
        assert_eq!(lines.len(), 2, "{lines:?}");
        assert!(lines[0].starts_with("curate: 41/100 (41%)"), "{}", lines[0]);
        assert!(lines[1].starts_with("curate: 50/100 (50%)"), "{}", lines[1]);
    }

    #[test]
    fn durations_read_well() {
        assert_eq!(format_secs(5.2), "5s");
        assert_eq!(format_secs(75.0), "1m15s");
        assert_eq!(format_secs(4000.0), "1h06m");
    }
}
