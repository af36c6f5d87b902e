//! What a load test counts, and how it is reported: per-robot counters, the merged run
//! report (hdrhistogram latencies), the text table and the JSON file.
//!
//! Invariant: for every robot and run, `sent = answered + superseded + errors`. When a
//! stream breaks (or its drain times out), of the observations the server neither answered
//! nor reported superseded, the two newest (the most it could still hold: the step in
//! flight and the newest waiting) are errors with the code the stream ended with, and the
//! older ones count as superseded (the server had dropped them for a newer one).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::time::Duration;

use hdrhistogram::Histogram;
use serde::Serialize;

use super::queue::{ControlCounts, ControlPlan};

/// Latencies are recorded in microseconds, 1 us .. 1 h, 3 significant digits.
pub fn new_histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, 3_600_000_000, 3).expect("valid histogram bounds")
}

/// One simulated robot's counts.
#[derive(Debug, Clone)]
pub struct RobotStats {
    pub robot: usize,
    /// Observations put on a stream.
    pub sent: u64,
    /// Observations answered with a chunk.
    pub answered: u64,
    /// Observations the server dropped for a newer one (its running count per stream).
    pub superseded: u64,
    /// Observations not served, by gRPC status code name: in-band step errors, and those
    /// in flight when their stream broke.
    pub errors: BTreeMap<String, u64>,
    /// Streams that broke and connection attempts that failed, by code name.
    pub stream_errors: BTreeMap<String, u64>,
    /// The last message of each code in `errors` and `stream_errors`.
    pub last_error_message: BTreeMap<String, String>,
    /// Streams opened again after a failure.
    pub reconnects: u64,
    /// Answered observations whose step deliberated.
    pub deliberated: u64,
    /// Send -> answer, microseconds (answered observations only).
    pub latency_us: Histogram<u64>,
    /// Sums over answered steps of the server's own `Timing`: prefill, sample, critic and
    /// total microseconds.
    pub server_us: [u64; 4],
    /// From the run's start to this robot's last answer (or its end).
    pub elapsed: Duration,
    /// First and last error, since the run's start.
    pub error_window: Option<(Duration, Duration)>,
    /// What its action queue counted (`--control-hz`; `None` without).
    pub control: Option<ControlCounts>,
}

impl RobotStats {
    pub fn new(robot: usize) -> RobotStats {
        RobotStats {
            robot,
            sent: 0,
            answered: 0,
            superseded: 0,
            errors: BTreeMap::new(),
            stream_errors: BTreeMap::new(),
            last_error_message: BTreeMap::new(),
            reconnects: 0,
            deliberated: 0,
            latency_us: new_histogram(),
            server_us: [0; 4],
            elapsed: Duration::ZERO,
            error_window: None,
            control: None,
        }
    }

    pub fn errors_total(&self) -> u64 {
        self.errors.values().sum()
    }

    /// Counts `n` unserved observations with `code` at `at` (since the run's start).
    pub fn add_errors(&mut self, code: &str, n: u64, at: Duration) {
        if n == 0 {
            return;
        }
        *self.errors.entry(code.to_string()).or_default() += n;
        self.error_window = Some(match self.error_window {
            None => (at, at),
            Some((first, last)) => (first.min(at), last.max(at)),
        });
    }

    /// Answered observations per second over this robot's time.
    pub fn achieved_hz(&self) -> f64 {
        rate(self.answered, self.elapsed)
    }
}

fn rate(n: u64, over: Duration) -> f64 {
    let s = over.as_secs_f64();
    if s > 0.0 {
        n as f64 / s
    } else {
        0.0
    }
}

/// Latency percentiles in milliseconds.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Latency {
    pub count: u64,
    pub p50_ms: f64,
    pub p90_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
    pub mean_ms: f64,
}

impl Latency {
    pub fn of(h: &Histogram<u64>) -> Latency {
        let ms = |us: u64| us as f64 / 1000.0;
        if h.is_empty() {
            return Latency {
                count: 0,
                p50_ms: 0.0,
                p90_ms: 0.0,
                p99_ms: 0.0,
                max_ms: 0.0,
                mean_ms: 0.0,
            };
        }
        Latency {
            count: h.len(),
            p50_ms: ms(h.value_at_quantile(0.50)),
            p90_ms: ms(h.value_at_quantile(0.90)),
            p99_ms: ms(h.value_at_quantile(0.99)),
            max_ms: ms(h.max()),
            mean_ms: h.mean() / 1000.0,
        }
    }
}

/// One robot in the JSON report.
#[derive(Debug, Clone, Serialize)]
pub struct RobotReport {
    pub robot: usize,
    pub sent: u64,
    pub answered: u64,
    pub superseded: u64,
    pub errors: u64,
    pub reconnects: u64,
    pub achieved_hz: f64,
    pub elapsed_s: f64,
    pub latency: Latency,
}

/// The boundary jumps of a run's switches (robot units): at each switch, max over the
/// action dims of |the new chunk's first executed action - the old queue's action for
/// that tick|; switches where the old queue had run dry (or the new chunk was dropped
/// entirely) are not counted. All 0 when `count` is 0.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct BoundaryJump {
    pub mean: f64,
    /// Nearest rank: the `ceil(0.99 n)`-th smallest.
    pub p99: f64,
    pub count: u64,
}

impl BoundaryJump {
    pub fn of<'a>(robots: impl Iterator<Item = &'a ControlCounts>) -> BoundaryJump {
        let mut v: Vec<f32> = robots
            .flat_map(|c| c.boundary_jumps.iter().copied())
            .collect();
        if v.is_empty() {
            return BoundaryJump {
                mean: 0.0,
                p99: 0.0,
                count: 0,
            };
        }
        v.sort_by(f32::total_cmp);
        let rank = (0.99 * v.len() as f64).ceil() as usize;
        BoundaryJump {
            mean: v.iter().map(|&j| f64::from(j)).sum::<f64>() / v.len() as f64,
            p99: f64::from(v[rank.clamp(1, v.len()) - 1]),
            count: v.len() as u64,
        }
    }
}

/// `boundary_jump` and `starved_steps` of some robots: `None` when the run had no control
/// loop, so the report says null rather than a misleading 0.
fn control_summary(
    control: Option<ControlPlan>,
    robots: &[&RobotStats],
) -> (Option<BoundaryJump>, Option<u64>) {
    if control.is_none() {
        return (None, None);
    }
    let counts = || robots.iter().filter_map(|r| r.control.as_ref());
    (
        Some(BoundaryJump::of(counts())),
        Some(counts().map(|c| c.starved_steps).sum()),
    )
}

/// Min / mean / max over the robots.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Spread {
    pub min: f64,
    pub mean: f64,
    pub max: f64,
}

impl Spread {
    fn of(values: impl Iterator<Item = f64>) -> Spread {
        let v: Vec<f64> = values.collect();
        if v.is_empty() {
            return Spread {
                min: 0.0,
                mean: 0.0,
                max: 0.0,
            };
        }
        Spread {
            min: v.iter().cloned().fold(f64::INFINITY, f64::min),
            mean: v.iter().sum::<f64>() / v.len() as f64,
            max: v.iter().cloned().fold(f64::NEG_INFINITY, f64::max),
        }
    }
}

/// One run (a robot count and a clutch mode) of a load test.
#[derive(Debug, Clone, Serialize)]
pub struct RunReport {
    pub robots: usize,
    /// `auto`, `never` or `always`.
    pub mode: String,
    /// The per-robot send rate asked for; `None` for closed loop.
    pub target_hz: Option<f64>,
    pub closed_loop: bool,
    /// Actions each robot executes per second (`--control-hz`); `None`: no control loop.
    pub control_hz: Option<f64>,
    /// Whether the robots asked for real-time chunking (`--rtc`).
    pub rtc: bool,
    /// The sending time asked for.
    pub duration_s: f64,
    /// From the start until the last robot finished (sending time plus the drain).
    pub elapsed_s: f64,
    pub sent: u64,
    pub answered: u64,
    pub superseded: u64,
    pub errors: u64,
    pub errors_by_code: BTreeMap<String, u64>,
    pub stream_errors_by_code: BTreeMap<String, u64>,
    /// The last message seen for each code.
    pub last_error_message: BTreeMap<String, String>,
    pub reconnects: u64,
    /// Answered observations per second, all robots together.
    pub achieved_hz: f64,
    /// Answered observations per second of each robot over its own time.
    pub achieved_hz_per_robot: Spread,
    /// Observations sent per second, all robots together.
    pub sent_hz: f64,
    pub latency: Latency,
    /// Deliberating steps / answered steps.
    pub deliberation_rate: f64,
    /// Mean over answered steps of the server's own timing, in ms: where a step's time went
    /// (the rest of the latency is queueing and the network).
    pub server_ms: ServerSplit,
    /// First and last error in seconds since the start, over all robots.
    pub error_window_s: Option<(f64, f64)>,
    /// The switches' boundary jumps (`--control-hz`; null without).
    pub boundary_jump: Option<BoundaryJump>,
    /// Control ticks, after a robot's first answer, with no action left (`--control-hz`;
    /// null without).
    pub starved_steps: Option<u64>,
    /// The robots of each clutch mode (one entry unless the run was a `--mix`).
    pub by_mode: BTreeMap<String, ModeReport>,
    pub per_robot: Vec<RobotReport>,
}

/// The robots of one clutch mode in a run.
#[derive(Debug, Clone, Serialize)]
pub struct ModeReport {
    pub robots: usize,
    pub answered: u64,
    pub deliberation_rate: f64,
    /// Answered observations per second, these robots together.
    pub achieved_hz: f64,
    pub latency: Latency,
    /// As the run's, these robots only.
    pub boundary_jump: Option<BoundaryJump>,
    pub starved_steps: Option<u64>,
}

/// Mean milliseconds per answered step, as the server measured them.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct ServerSplit {
    pub prefill_ms: f64,
    pub sample_ms: f64,
    pub critic_ms: f64,
    pub total_ms: f64,
}

impl RunReport {
    /// Merges the robots' counts; each robot comes with its clutch mode.
    pub fn new(
        mode: &str,
        target_hz: Option<f64>,
        control: Option<ControlPlan>,
        duration: Duration,
        elapsed: Duration,
        with_modes: &[(&str, RobotStats)],
    ) -> RunReport {
        let robots: Vec<RobotStats> = with_modes.iter().map(|(_, r)| r.clone()).collect();
        let robots = robots.as_slice();
        let mut by_mode: BTreeMap<String, ModeReport> = BTreeMap::new();
        for &(m, _) in with_modes {
            if by_mode.contains_key(m) {
                continue;
            }
            let mine: Vec<&RobotStats> = with_modes
                .iter()
                .filter(|(n, _)| *n == m)
                .map(|(_, r)| r)
                .collect();
            let mut latency = new_histogram();
            for r in &mine {
                latency
                    .add(&r.latency_us)
                    .expect("histograms with the same bounds");
            }
            let answered: u64 = mine.iter().map(|r| r.answered).sum();
            let deliberated: u64 = mine.iter().map(|r| r.deliberated).sum();
            let (boundary_jump, starved_steps) = control_summary(control, &mine);
            by_mode.insert(
                m.to_string(),
                ModeReport {
                    robots: mine.len(),
                    answered,
                    deliberation_rate: if answered > 0 {
                        deliberated as f64 / answered as f64
                    } else {
                        0.0
                    },
                    achieved_hz: rate(answered, elapsed),
                    latency: Latency::of(&latency),
                    boundary_jump,
                    starved_steps,
                },
            );
        }
        let mut latency = new_histogram();
        let mut errors_by_code = BTreeMap::new();
        let mut stream_errors_by_code = BTreeMap::new();
        let mut last_error_message = BTreeMap::new();
        let mut window: Option<(Duration, Duration)> = None;
        for r in robots {
            latency
                .add(&r.latency_us)
                .expect("histograms with the same bounds");
            for (code, n) in &r.errors {
                *errors_by_code.entry(code.clone()).or_insert(0) += n;
            }
            for (code, n) in &r.stream_errors {
                *stream_errors_by_code.entry(code.clone()).or_insert(0) += n;
            }
            last_error_message.extend(r.last_error_message.clone());
            if let Some((a, b)) = r.error_window {
                window = Some(match window {
                    None => (a, b),
                    Some((x, y)) => (x.min(a), y.max(b)),
                });
            }
        }
        let sum = |f: fn(&RobotStats) -> u64| robots.iter().map(f).sum::<u64>();
        let answered = sum(|r| r.answered);
        let deliberated = sum(|r| r.deliberated);
        let (boundary_jump, starved_steps) =
            control_summary(control, &robots.iter().collect::<Vec<_>>());
        RunReport {
            robots: robots.len(),
            mode: mode.to_string(),
            target_hz,
            closed_loop: target_hz.is_none(),
            control_hz: control.map(|c| c.hz),
            rtc: control.is_some_and(|c| c.rtc),
            duration_s: duration.as_secs_f64(),
            elapsed_s: elapsed.as_secs_f64(),
            sent: sum(|r| r.sent),
            answered,
            superseded: sum(|r| r.superseded),
            errors: sum(RobotStats::errors_total),
            errors_by_code,
            stream_errors_by_code,
            last_error_message,
            reconnects: sum(|r| r.reconnects),
            achieved_hz: rate(answered, elapsed),
            achieved_hz_per_robot: Spread::of(robots.iter().map(RobotStats::achieved_hz)),
            sent_hz: rate(sum(|r| r.sent), elapsed),
            latency: Latency::of(&latency),
            deliberation_rate: if answered > 0 {
                deliberated as f64 / answered as f64
            } else {
                0.0
            },
            server_ms: {
                let mean = |i: usize| {
                    let us: u64 = robots.iter().map(|r| r.server_us[i]).sum();
                    if answered > 0 {
                        us as f64 / answered as f64 / 1e3
                    } else {
                        0.0
                    }
                };
                ServerSplit {
                    prefill_ms: mean(0),
                    sample_ms: mean(1),
                    critic_ms: mean(2),
                    total_ms: mean(3),
                }
            },
            error_window_s: window.map(|(a, b)| (a.as_secs_f64(), b.as_secs_f64())),
            boundary_jump,
            starved_steps,
            by_mode,
            per_robot: robots
                .iter()
                .map(|r| RobotReport {
                    robot: r.robot,
                    sent: r.sent,
                    answered: r.answered,
                    superseded: r.superseded,
                    errors: r.errors_total(),
                    reconnects: r.reconnects,
                    achieved_hz: r.achieved_hz(),
                    elapsed_s: r.elapsed.as_secs_f64(),
                    latency: Latency::of(&r.latency_us),
                })
                .collect(),
        }
    }
}

/// A whole load test: the target and every run, as written by `--json`.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub target: String,
    pub model_type: String,
    pub cameras: Vec<String>,
    /// `synthetic` or the dataset directory.
    pub observations: String,
    pub runs: Vec<RunReport>,
}

const HEADER: [&str; 15] = [
    "robots",
    "mode",
    "target Hz",
    "achieved Hz",
    "per robot Hz (min/mean/max)",
    "p50 ms",
    "p90 ms",
    "p99 ms",
    "max ms",
    "deliberated",
    "sent",
    "answered",
    "superseded",
    "errors (reconnects)",
    "server ms prefill/sample/critic",
];

/// The columns added when a run had a control loop (`--control-hz`).
const CONTROL_HEADER: [&str; 2] = ["jump mean / p99", "starved"];

/// The control columns of a row: blank without a control loop.
fn control_cells(jump: &Option<BoundaryJump>, starved: Option<u64>) -> [String; 2] {
    [
        jump.as_ref()
            .map(|j| format!("{:.3} / {:.3}", j.mean, j.p99))
            .unwrap_or_default(),
        starved.map(|s| s.to_string()).unwrap_or_default(),
    ]
}

impl Report {
    /// The final table: one row per run, and with `per_robot` a row per robot under it.
    pub fn table(&self, per_robot: bool) -> String {
        let control = self.runs.iter().any(|r| r.control_hz.is_some());
        let mut rows: Vec<Vec<String>> = vec![HEADER.iter().map(|s| s.to_string()).collect()];
        if control {
            rows[0].extend(CONTROL_HEADER.iter().map(|s| s.to_string()));
        }
        for run in &self.runs {
            let target = match run.target_hz {
                Some(hz) => format!("{hz:.1}"),
                None => "closed".into(),
            };
            let s = &run.achieved_hz_per_robot;
            rows.push(vec![
                run.robots.to_string(),
                run.mode.clone(),
                target,
                format!("{:.2}", run.achieved_hz),
                format!("{:.2} / {:.2} / {:.2}", s.min, s.mean, s.max),
                format!("{:.1}", run.latency.p50_ms),
                format!("{:.1}", run.latency.p90_ms),
                format!("{:.1}", run.latency.p99_ms),
                format!("{:.1}", run.latency.max_ms),
                format!("{:.1}%", 100.0 * run.deliberation_rate),
                run.sent.to_string(),
                run.answered.to_string(),
                run.superseded.to_string(),
                format!("{} ({})", run.errors, run.reconnects),
                format!(
                    "{:.1} / {:.1} / {:.1}",
                    run.server_ms.prefill_ms, run.server_ms.sample_ms, run.server_ms.critic_ms
                ),
            ]);
            if control {
                let cells = control_cells(&run.boundary_jump, run.starved_steps);
                rows.last_mut().expect("just pushed").extend(cells);
            }
            if run.by_mode.len() > 1 {
                for (mode, m) in &run.by_mode {
                    rows.push(vec![
                        format!("  {}", m.robots),
                        format!("  {mode}"),
                        String::new(),
                        format!("{:.2}", m.achieved_hz),
                        String::new(),
                        format!("{:.1}", m.latency.p50_ms),
                        format!("{:.1}", m.latency.p90_ms),
                        format!("{:.1}", m.latency.p99_ms),
                        format!("{:.1}", m.latency.max_ms),
                        format!("{:.1}%", 100.0 * m.deliberation_rate),
                        String::new(),
                        m.answered.to_string(),
                        String::new(),
                        String::new(),
                        String::new(),
                    ]);
                    if control {
                        let cells = control_cells(&m.boundary_jump, m.starved_steps);
                        rows.last_mut().expect("just pushed").extend(cells);
                    }
                }
            }
            if per_robot {
                for r in &run.per_robot {
                    rows.push(vec![
                        format!("  #{}", r.robot),
                        String::new(),
                        String::new(),
                        format!("{:.2}", r.achieved_hz),
                        String::new(),
                        format!("{:.1}", r.latency.p50_ms),
                        format!("{:.1}", r.latency.p90_ms),
                        format!("{:.1}", r.latency.p99_ms),
                        format!("{:.1}", r.latency.max_ms),
                        String::new(),
                        r.sent.to_string(),
                        r.answered.to_string(),
                        r.superseded.to_string(),
                        format!("{} ({})", r.errors, r.reconnects),
                        String::new(),
                    ]);
                }
            }
        }
        let mut out = render(&rows);
        for run in &self.runs {
            if !run.errors_by_code.is_empty() || !run.stream_errors_by_code.is_empty() {
                let _ = writeln!(
                    out,
                    "{} robots, {}: errors by code {:?}; broken streams / failed connects by code {:?}",
                    run.robots, run.mode, run.errors_by_code, run.stream_errors_by_code
                );
            }
        }
        out
    }
}

/// Columns padded to their widest cell, separated by two spaces.
fn render(rows: &[Vec<String>]) -> String {
    let cols = rows.iter().map(Vec::len).max().unwrap_or(0);
    let width: Vec<usize> = (0..cols)
        .map(|c| {
            rows.iter()
                .filter_map(|r| r.get(c))
                .map(|s| s.chars().count())
                .max()
                .unwrap_or(0)
        })
        .collect();
    let mut out = String::new();
    for row in rows {
        let line: Vec<String> = row
            .iter()
            .enumerate()
            .map(|(c, cell)| format!("{cell:>w$}", w = width[c]))
            .collect();
        let _ = writeln!(out, "{}", line.join("  ").trim_end());
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn robot(id: usize, answered: u64, superseded: u64, errors: u64, secs: u64) -> RobotStats {
        let mut r = RobotStats::new(id);
        r.sent = answered + superseded + errors;
        r.answered = answered;
        r.superseded = superseded;
        r.deliberated = answered / 2;
        r.add_errors("UNAVAILABLE", errors, Duration::from_secs(secs));
        for i in 0..answered {
            r.latency_us.record(1000 * (i + 1)).unwrap();
        }
        r.elapsed = Duration::from_secs(10);
        r
    }

    #[test]
    fn a_run_sums_its_robots_and_keeps_the_error_window() {
        let rs = [
            ("never", robot(0, 20, 3, 2, 4)),
            ("always", robot(1, 10, 0, 1, 6)),
        ];
        let run = RunReport::new(
            "never=1,always=1",
            Some(5.0),
            None,
            Duration::from_secs(8),
            Duration::from_secs(10),
            &rs,
        );
        assert_eq!(run.sent, 36);
        assert_eq!(run.sent, run.answered + run.superseded + run.errors);
        assert_eq!(run.errors_by_code["UNAVAILABLE"], 3);
        assert_eq!(run.achieved_hz, 3.0);
        assert_eq!(run.achieved_hz_per_robot.min, 1.0);
        assert_eq!(run.achieved_hz_per_robot.max, 2.0);
        assert_eq!(run.deliberation_rate, 15.0 / 30.0);
        assert_eq!(run.error_window_s, Some((4.0, 6.0)));
        assert_eq!(run.latency.count, 30);
        // 1..=20 ms and 1..=10 ms: the median of the 30 is 8 ms.
        assert!((run.latency.p50_ms - 8.0).abs() < 0.01, "{:?}", run.latency);
        assert!(
            (run.latency.max_ms - 20.0).abs() < 0.02,
            "{:?}",
            run.latency
        );
        // Each mode on its own.
        let never = &run.by_mode["never"];
        let always = &run.by_mode["always"];
        assert_eq!((never.robots, never.answered, always.answered), (1, 20, 10));
        assert_eq!((never.achieved_hz, always.achieved_hz), (2.0, 1.0));
        assert!(
            (never.latency.p99_ms - 20.0).abs() < 0.02,
            "{:?}",
            never.latency
        );
        assert!(
            (always.latency.p99_ms - 10.0).abs() < 0.02,
            "{:?}",
            always.latency
        );
        assert_eq!(
            never.latency.count + always.latency.count,
            run.latency.count
        );
    }

    #[test]
    fn the_table_has_a_row_per_run_and_names_error_codes() {
        let report = Report {
            target: "http://x".into(),
            model_type: "pi0".into(),
            cameras: vec![],
            observations: "synthetic".into(),
            runs: vec![
                RunReport::new(
                    "never",
                    Some(10.0),
                    None,
                    Duration::from_secs(5),
                    Duration::from_secs(5),
                    &[("never", robot(0, 5, 0, 0, 0))],
                ),
                RunReport::new(
                    "always",
                    None,
                    None,
                    Duration::from_secs(5),
                    Duration::from_secs(10),
                    &[
                        ("always", robot(0, 5, 0, 2, 1)),
                        ("always", robot(1, 5, 0, 0, 0)),
                    ],
                ),
            ],
        };
        let t = report.table(true);
        let lines: Vec<&str> = t.lines().collect();
        assert!(lines[0].contains("achieved Hz"), "{t}");
        assert!(
            lines[1].contains("never") && lines[1].contains("10.0"),
            "{t}"
        );
        assert!(
            lines
                .iter()
                .any(|l| l.contains("always") && l.contains("closed")),
            "{t}"
        );
        assert!(t.contains("\"UNAVAILABLE\": 2"), "{t}");
        assert_eq!(
            lines
                .iter()
                .filter(|l| l.trim_start().starts_with('#'))
                .count(),
            3
        );
    }

    fn controlled(id: usize, starved: u64, jumps: &[f32]) -> RobotStats {
        let mut r = robot(id, 4, 0, 0, 0);
        r.control = Some(ControlCounts {
            starved_steps: starved,
            boundary_jumps: jumps.to_vec(),
        });
        r
    }

    #[test]
    fn control_runs_report_jumps_and_starved_steps_per_run_and_mode() {
        // 100 jumps 0.01 .. 1.00 over two robots of one mode, and one robot of another.
        let low: Vec<f32> = (1..=50).map(|i| i as f32 / 100.0).collect();
        let high: Vec<f32> = (51..=100).map(|i| i as f32 / 100.0).collect();
        let rs = [
            ("never", controlled(0, 3, &low)),
            ("never", controlled(1, 4, &high)),
            ("always", controlled(2, 10, &[2.0, 4.0])),
        ];
        let control = ControlPlan {
            hz: 50.0,
            rtc: true,
        };
        let run = RunReport::new(
            "never=2,always=1",
            Some(5.0),
            Some(control),
            Duration::from_secs(8),
            Duration::from_secs(10),
            &rs,
        );
        assert_eq!((run.control_hz, run.rtc), (Some(50.0), true));
        assert_eq!(run.starved_steps, Some(17));
        let j = run.boundary_jump.clone().unwrap();
        // 102 jumps: the 101st smallest (ceil(0.99 * 102)) is 2.0; the mean is
        // (50.5 + 6) / 102.
        assert_eq!(j.count, 102);
        assert_eq!(j.p99, 2.0);
        assert!((j.mean - 56.5 / 102.0).abs() < 1e-6, "{j:?}");
        let never = &run.by_mode["never"];
        let nj = never.boundary_jump.clone().unwrap();
        // 100 jumps: the 99th smallest is 0.99; the mean 50.5 / 100.
        assert_eq!((nj.count, never.starved_steps), (100, Some(7)));
        assert!(
            (nj.p99 - 0.99).abs() < 1e-6 && (nj.mean - 0.505).abs() < 1e-6,
            "{nj:?}"
        );
        let always = &run.by_mode["always"];
        assert_eq!(
            always.boundary_jump,
            Some(BoundaryJump {
                mean: 3.0,
                p99: 4.0,
                count: 2
            })
        );
        let report = Report {
            target: "http://x".into(),
            model_type: "pi0".into(),
            cameras: vec![],
            observations: "synthetic".into(),
            runs: vec![run],
        };
        let t = report.table(false);
        assert!(t.lines().next().unwrap().contains("starved"), "{t}");
        assert!(
            t.contains("0.554 / 2.000") && t.contains("3.000 / 4.000"),
            "{t}"
        );
    }

    #[test]
    fn without_a_control_loop_the_control_fields_are_null() {
        let run = RunReport::new(
            "never",
            Some(10.0),
            None,
            Duration::from_secs(5),
            Duration::from_secs(5),
            &[("never", robot(0, 5, 0, 0, 0))],
        );
        let json = serde_json::to_value(&run).unwrap();
        assert!(json["boundary_jump"].is_null() && json["starved_steps"].is_null());
        assert!(json["by_mode"]["never"]["starved_steps"].is_null());
        assert_eq!(json["rtc"], false);
        // No jumps at all with a control loop: zeros and a count of 0, not null.
        let run = RunReport::new(
            "never",
            Some(10.0),
            Some(ControlPlan {
                hz: 10.0,
                rtc: false,
            }),
            Duration::from_secs(5),
            Duration::from_secs(5),
            &[("never", controlled(0, 0, &[]))],
        );
        assert_eq!(run.boundary_jump.unwrap().count, 0);
        assert_eq!(run.starved_steps, Some(0));
    }
}
