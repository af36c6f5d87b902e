//! The clutch threshold `tau`: the calibration file (`docs/FORMATS.md#calibration-file`, `calibrate` output)
//! and the order in which a request's threshold is resolved (`docs/CLUTCH.md#threshold-order`).
//!
//! Owns: the calibration JSON format, its validation, percentile computation and lookup,
//! the threshold and percentile rules ([`valid_threshold`], [`valid_percentile`]: every
//! front end, `serve`'s defaults ([`ClutchDefaults`]) and `eval-clutch` check with these),
//! and [`resolve_threshold`].
//!
//! Invariant: a [`Calibration`] that came out of [`Calibration::from_samples`],
//! [`Calibration::load`] or passed [`Calibration::validate`] has metric `"dtw"`, action
//! space `"normalized"`, `steps >= 1`, `num_observations >= 1`, and exactly 101 finite,
//! non-negative, non-decreasing `percentiles` (index k = k-th percentile of `U_t`), so
//! [`Calibration::threshold_at`] is finite, non-negative and non-decreasing in its
//! argument. [`resolve_threshold`] only ever returns a finite threshold `>= 0`.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

/// The only uncertainty metric this server computes (paper Sec. 4.1).
pub const METRIC_DTW: &str = "dtw";
/// The action space in which `U_t` is computed (`docs/CLUTCH.md#action-space`: normalized actions,
/// restricted to the real action dims).
pub const ACTION_SPACE_NORMALIZED: &str = "normalized";
/// Number of stored percentiles (0, 1, ..., 100).
pub const NUM_PERCENTILES: usize = 101;
/// The server's default clutch percentile when none is configured (`docs/CLUTCH.md#threshold-order`).
pub const DEFAULT_PERCENTILE: f32 = 80.0;

/// Distribution of the clutch uncertainty `U_t` over an offline dataset: the
/// calibration file written by `vla-attc calibrate` and read by `serve --calibration`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Calibration {
    /// Uncertainty metric; always [`METRIC_DTW`].
    pub metric: String,
    /// Space the actions were compared in; always [`ACTION_SPACE_NORMALIZED`].
    pub action_space: String,
    /// Denoising steps used to sample the two clutch chunks.
    pub steps: u32,
    /// Number of observations (`U_t` values) the percentiles were computed from.
    pub num_observations: u64,
    /// The base model the calibration was made for (free text: a path, a name, a hash).
    pub model: String,
    /// `percentiles[k]` is the k-th percentile of `U_t`, k = 0..=100.
    pub percentiles: Vec<f32>,
}

/// Why a calibration could not be built, loaded, validated or saved. Every message names
/// the offending field or file.
#[derive(Debug, thiserror::Error)]
pub enum CalibrationError {
    /// Reading or writing the file failed.
    #[error("calibration file {}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
    /// The file is not JSON of the calibration shape (serde names the missing or mistyped
    /// field and its line/column).
    #[error("calibration file {}: not a valid calibration: {source}", path.display())]
    Parse {
        /// The file.
        path: PathBuf,
        /// The JSON error.
        #[source]
        source: serde_json::Error,
    },
    /// A field has a value the format does not allow.
    #[error("calibration field `{field}`: {reason}")]
    Invalid {
        /// The field's name, as in the JSON.
        field: &'static str,
        /// What is wrong with it.
        reason: String,
    },
    /// A loaded file has a field with a value the format does not allow.
    #[error("calibration file {}: field `{field}`: {reason}", path.display())]
    InvalidFile {
        /// The file.
        path: PathBuf,
        /// The field's name, as in the JSON.
        field: &'static str,
        /// What is wrong with it.
        reason: String,
    },
    /// [`Calibration::from_samples`] was given no values.
    #[error("calibration: no U_t samples to compute percentiles from")]
    NoSamples,
    /// [`Calibration::from_samples`] was given a value that cannot be a DTW distance.
    #[error("calibration: U_t sample {index} is {value}; samples must be finite and >= 0")]
    BadSample {
        /// Position of the sample.
        index: usize,
        /// Its value.
        value: f32,
    },
}

impl CalibrationError {
    /// The JSON field this error is about, if it is about one field.
    pub fn field(&self) -> Option<&'static str> {
        match self {
            Self::Invalid { field, .. } | Self::InvalidFile { field, .. } => Some(field),
            _ => None,
        }
    }
}

fn invalid(field: &'static str, reason: impl Into<String>) -> CalibrationError {
    CalibrationError::Invalid {
        field,
        reason: reason.into(),
    }
}

/// Percentile `q` (0..=100) of ascending `sorted` with numpy's default ("linear")
/// interpolation: position `q/100 * (n-1)`, linear between the neighbouring order
/// statistics, computed in f64 as numpy does (`a + (b-a)*t`, or `b - (b-a)*(1-t)` for
/// `t >= 0.5`).
fn percentile_linear(sorted: &[f32], q: f64) -> f64 {
    let n = sorted.len();
    let pos = q * (n - 1) as f64 / 100.0;
    let lo = (pos.floor() as usize).min(n - 1);
    let hi = (lo + 1).min(n - 1);
    let t = pos - lo as f64;
    let (a, b) = (f64::from(sorted[lo]), f64::from(sorted[hi]));
    let v = if t >= 0.5 {
        b - (b - a) * (1.0 - t)
    } else {
        a + (b - a) * t
    };
    v.clamp(a, b)
}

impl Calibration {
    /// Builds a calibration from `U_t` samples: the 101 percentiles 0..=100 with numpy's
    /// default linear interpolation; metric `"dtw"`, action space `"normalized"`,
    /// `num_observations = values.len()`. `steps` are the denoising steps the samples
    /// were made with; `model` identifies the base model (free text).
    ///
    /// Errors: no samples, or a sample that is not finite and `>= 0`.
    pub fn from_samples(
        values: &[f32],
        steps: u32,
        model: impl Into<String>,
    ) -> Result<Self, CalibrationError> {
        if values.is_empty() {
            return Err(CalibrationError::NoSamples);
        }
        if let Some((index, &value)) = values
            .iter()
            .enumerate()
            .find(|(_, v)| !(v.is_finite() && **v >= 0.0))
        {
            return Err(CalibrationError::BadSample { index, value });
        }
        let mut sorted = values.to_vec();
        sorted.sort_unstable_by(f32::total_cmp);
        let mut percentiles = Vec::with_capacity(NUM_PERCENTILES);
        let mut prev = 0.0f32;
        for k in 0..NUM_PERCENTILES {
            // Each value lies between two neighbouring order statistics, so the sequence
            // is already non-decreasing; the running max only guards the f64 -> f32 cast.
            let v = (percentile_linear(&sorted, k as f64) as f32).max(prev);
            percentiles.push(v);
            prev = v;
        }
        let cal = Self {
            metric: METRIC_DTW.to_owned(),
            action_space: ACTION_SPACE_NORMALIZED.to_owned(),
            steps,
            num_observations: values.len() as u64,
            model: model.into(),
            percentiles,
        };
        cal.validate()?;
        Ok(cal)
    }

    /// Checks the invariant of this module (see the module docs); the error names the
    /// first offending field.
    pub fn validate(&self) -> Result<(), CalibrationError> {
        if self.metric != METRIC_DTW {
            return Err(invalid(
                "metric",
                format!(
                    "is {:?}; this server computes only {METRIC_DTW:?}",
                    self.metric
                ),
            ));
        }
        if self.action_space != ACTION_SPACE_NORMALIZED {
            return Err(invalid(
                "action_space",
                format!(
                    "is {:?}; the clutch compares {ACTION_SPACE_NORMALIZED:?} actions",
                    self.action_space
                ),
            ));
        }
        if self.steps == 0 {
            return Err(invalid("steps", "must be at least 1"));
        }
        if self.num_observations == 0 {
            return Err(invalid("num_observations", "must be at least 1"));
        }
        if self.percentiles.len() != NUM_PERCENTILES {
            return Err(invalid(
                "percentiles",
                format!(
                    "must have {NUM_PERCENTILES} values (percentiles 0..100), got {}",
                    self.percentiles.len()
                ),
            ));
        }
        for (k, &v) in self.percentiles.iter().enumerate() {
            if !(v.is_finite() && v >= 0.0) {
                return Err(invalid(
                    "percentiles",
                    format!("value {k} is {v}; must be finite and >= 0"),
                ));
            }
            if k > 0 && v < self.percentiles[k - 1] {
                return Err(invalid(
                    "percentiles",
                    format!(
                        "must be non-decreasing, but value {k} ({v}) is below value {} ({})",
                        k - 1,
                        self.percentiles[k - 1]
                    ),
                ));
            }
        }
        Ok(())
    }

    /// Reads and validates a calibration file.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, CalibrationError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| CalibrationError::Io {
            path: path.to_owned(),
            source,
        })?;
        Self::from_json_str(&text).map_err(|e| match e {
            CalibrationError::Invalid { field, reason } => CalibrationError::InvalidFile {
                path: path.to_owned(),
                field,
                reason,
            },
            CalibrationError::Parse { source, .. } => CalibrationError::Parse {
                path: path.to_owned(),
                source,
            },
            other => other,
        })
    }

    /// Parses and validates a calibration from JSON text (errors carry an empty path).
    pub fn from_json_str(text: &str) -> Result<Self, CalibrationError> {
        let cal: Self = serde_json::from_str(text).map_err(|source| CalibrationError::Parse {
            path: PathBuf::new(),
            source,
        })?;
        cal.validate()?;
        Ok(cal)
    }

    /// The calibration as pretty-printed JSON.
    pub fn to_json_string(&self) -> String {
        // Serialising plain strings, integers and finite floats cannot fail.
        serde_json::to_string_pretty(self).expect("calibration serialises")
    }

    /// Validates and writes the calibration as pretty JSON; written to a temporary file
    /// beside `path` and renamed over it, so a reader never sees a partial file.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<(), CalibrationError> {
        self.validate()?;
        let path = path.as_ref();
        let mut tmp = path.as_os_str().to_owned();
        tmp.push(".tmp");
        let tmp = PathBuf::from(tmp);
        let io = |source| CalibrationError::Io {
            path: path.to_owned(),
            source,
        };
        let mut text = self.to_json_string();
        text.push('\n');
        std::fs::write(&tmp, text).map_err(io)?;
        std::fs::rename(&tmp, path).map_err(|source| {
            let _ = std::fs::remove_file(&tmp);
            io(source)
        })
    }

    /// The threshold at `percentile` (0..=100): the stored value at an integer percentile,
    /// linear interpolation between the two neighbouring integer percentiles otherwise.
    /// Out-of-range values are clamped to 0..=100; NaN gives NaN (callers validate first,
    /// as [`resolve_threshold`] does).
    pub fn threshold_at(&self, percentile: f32) -> f32 {
        if percentile.is_nan() {
            return f32::NAN;
        }
        let last = self.percentiles.len() - 1;
        let p = f64::from(percentile.clamp(0.0, last as f32));
        let lo = p.floor() as usize;
        if lo >= last {
            return self.percentiles[last];
        }
        let t = p - lo as f64;
        let (a, b) = (
            f64::from(self.percentiles[lo]),
            f64::from(self.percentiles[lo + 1]),
        );
        ((a + (b - a) * t).clamp(a, b)) as f32
    }
}

/// Why no clutch threshold could be resolved.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ThresholdError {
    /// `clutch.threshold` is NaN, infinite or negative.
    #[error("clutch.threshold {THRESHOLD_RULE}, got {value}")]
    InvalidThreshold {
        /// The rejected value.
        value: f32,
    },
    /// `clutch.percentile` is NaN or outside 0..100.
    #[error("clutch.percentile {PERCENTILE_RULE}, got {value}")]
    InvalidPercentile {
        /// The rejected value.
        value: f32,
    },
    /// `clutch.percentile` was sent but the server has no calibration.
    #[error(
        "clutch.percentile = {percentile} needs a calibration, but none is loaded: start the \
         server with `serve --calibration FILE` (a file written by `vla-attc calibrate`), or \
         send clutch.threshold instead"
    )]
    PercentileWithoutCalibration {
        /// The requested percentile.
        percentile: f32,
    },
    /// A configured server default is unusable.
    #[error("--default-{what} {rule}, got {value}")]
    InvalidServerDefault {
        /// `"percentile"` or `"threshold"`.
        what: &'static str,
        /// Its rule.
        rule: &'static str,
        /// The configured value.
        value: f32,
    },
    /// Mode AUTO with no threshold anywhere.
    #[error(
        "clutch mode AUTO needs an uncertainty threshold but none is available: load a \
         calibration with `serve --calibration FILE` (then clutch.percentile, or the default \
         80th percentile, applies), configure a server default threshold, or send \
         clutch.threshold"
    )]
    NoThreshold,
}

/// The threshold rule: finite and `>= 0` ([`THRESHOLD_RULE`] says it in words).
pub fn valid_threshold(t: f32) -> bool {
    t.is_finite() && t >= 0.0
}

/// The percentile rule: in `0..=100` ([`PERCENTILE_RULE`]).
pub fn valid_percentile(p: f32) -> bool {
    (0.0..=100.0).contains(&p)
}

/// [`valid_threshold`] in the words of an error message.
pub const THRESHOLD_RULE: &str = "must be finite and >= 0";
/// [`valid_percentile`] in the words of an error message.
pub const PERCENTILE_RULE: &str = "must be in 0..=100";

/// What AUTO falls back on when a request names no threshold or percentile (`serve
/// --default-percentile --default-threshold`), checked once, when it is made.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ClutchDefaults {
    percentile: Option<f32>,
    threshold: Option<f32>,
}

impl ClutchDefaults {
    /// `percentile` is looked up in the calibration (80 when `None`); `threshold` is used
    /// when there is no calibration.
    pub fn new(percentile: Option<f32>, threshold: Option<f32>) -> Result<Self, ThresholdError> {
        if let Some(value) = percentile.filter(|p| !valid_percentile(*p)) {
            let (what, rule) = ("percentile", PERCENTILE_RULE);
            return Err(ThresholdError::InvalidServerDefault { what, rule, value });
        }
        if let Some(value) = threshold.filter(|t| !valid_threshold(*t)) {
            let (what, rule) = ("threshold", THRESHOLD_RULE);
            return Err(ThresholdError::InvalidServerDefault { what, rule, value });
        }
        Ok(ClutchDefaults {
            percentile,
            threshold,
        })
    }

    /// The percentile looked up in a calibration.
    pub fn percentile(&self) -> f32 {
        self.percentile.unwrap_or(DEFAULT_PERCENTILE)
    }

    /// The threshold used without a calibration.
    pub fn threshold(&self) -> Option<f32> {
        self.threshold
    }
}

/// A request's own threshold and percentile, each by its rule (checked whatever the mode,
/// so a malformed field is always an error).
pub fn check_request(
    threshold: Option<f32>,
    percentile: Option<f32>,
) -> Result<(), ThresholdError> {
    if let Some(value) = threshold.filter(|t| !valid_threshold(*t)) {
        return Err(ThresholdError::InvalidThreshold { value });
    }
    if let Some(value) = percentile.filter(|p| !valid_percentile(*p)) {
        return Err(ThresholdError::InvalidPercentile { value });
    }
    Ok(())
}

/// Resolves the clutch threshold `tau` for mode AUTO, in the order of
/// `docs/CLUTCH.md#threshold-order`:
///
/// 1. the request's `threshold`;
/// 2. the request's `percentile`, looked up in `calibration` (error if none is loaded);
/// 3. the server's default percentile looked up in `calibration`, if one is loaded;
/// 4. the server's default threshold;
/// 5. otherwise [`ThresholdError::NoThreshold`].
///
/// The request's values are checked first ([`check_request`]); the defaults were checked
/// when they were made. The returned threshold is finite and `>= 0`.
pub fn resolve_threshold(
    threshold: Option<f32>,
    percentile: Option<f32>,
    calibration: Option<&Calibration>,
    defaults: ClutchDefaults,
) -> Result<f32, ThresholdError> {
    check_request(threshold, percentile)?;
    match (threshold, percentile, calibration, defaults.threshold) {
        (Some(t), _, _, _) => Ok(t),
        (None, Some(p), Some(cal), _) => Ok(cal.threshold_at(p)),
        (None, Some(percentile), None, _) => {
            Err(ThresholdError::PercentileWithoutCalibration { percentile })
        }
        (None, None, Some(cal), _) => Ok(cal.threshold_at(defaults.percentile())),
        (None, None, None, Some(t)) => Ok(t),
        (None, None, None, None) => Err(ThresholdError::NoThreshold),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::seq::SliceRandom;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn temp_path(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("vla_attc_calib_{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        dir.join(name)
    }

    /// Calibration whose k-th percentile is 2k (so threshold_at(p) = 2p).
    fn linear_cal() -> Calibration {
        let mut c = Calibration::from_samples(&[0.0, 200.0], 10, "m").unwrap();
        c.percentiles = (0..=100).map(|k| 2.0 * k as f32).collect();
        c
    }

    #[test]
    fn percentiles_of_integers_are_exact() {
        let mut v: Vec<f32> = (0..=100).map(|k| k as f32).collect();
        v.shuffle(&mut ChaCha8Rng::seed_from_u64(1));
        let c = Calibration::from_samples(&v, 10, "hash").unwrap();
        let want: Vec<f32> = (0..=100).map(|k| k as f32).collect();
        assert_eq!(c.percentiles, want);
        assert_eq!(c.num_observations, 101);
        assert_eq!(c.metric, "dtw");
        assert_eq!(c.action_space, "normalized");
        assert_eq!(c.steps, 10);
        assert_eq!(c.model, "hash");
    }

    #[test]
    fn percentiles_match_numpy_linear() {
        // np.percentile([1, 2, 3, 4], [0, 25, 50, 75, 100]) == [1, 1.75, 2.5, 3.25, 4]
        let c = Calibration::from_samples(&[4.0, 1.0, 3.0, 2.0], 5, "m").unwrap();
        assert_eq!(c.percentiles[0], 1.0);
        assert_eq!(c.percentiles[25], 1.75);
        assert_eq!(c.percentiles[50], 2.5);
        assert_eq!(c.percentiles[75], 3.25);
        assert_eq!(c.percentiles[100], 4.0);
        // np.percentile([0, 10], 37) == 3.7
        let c = Calibration::from_samples(&[10.0, 0.0], 5, "m").unwrap();
        assert!((c.percentiles[37] - 3.7).abs() < 1e-6);
        // A single sample: every percentile is that sample.
        let c = Calibration::from_samples(&[0.5], 5, "m").unwrap();
        assert!(c.percentiles.iter().all(|&v| v == 0.5));
    }

    #[test]
    fn from_samples_rejects_empty_and_bad_values() {
        assert!(matches!(
            Calibration::from_samples(&[], 10, "m"),
            Err(CalibrationError::NoSamples)
        ));
        for bad in [f32::NAN, f32::INFINITY, -1.0] {
            let e = Calibration::from_samples(&[1.0, bad], 10, "m").unwrap_err();
            assert!(
                matches!(e, CalibrationError::BadSample { index: 1, .. }),
                "{e}"
            );
        }
    }

    #[test]
    fn from_samples_is_non_decreasing_on_random_data() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        use rand::Rng;
        for n in [2usize, 3, 7, 100, 1000] {
            let v: Vec<f32> = (0..n).map(|_| rng.random_range(0.0f32..50.0)).collect();
            let c = Calibration::from_samples(&v, 10, "m").unwrap();
            assert!(c.percentiles.windows(2).all(|w| w[0] <= w[1]));
            let min = v.iter().cloned().fold(f32::INFINITY, f32::min);
            let max = v.iter().cloned().fold(0.0, f32::max);
            assert_eq!(c.percentiles[0], min);
            assert_eq!(c.percentiles[100], max);
        }
    }

    #[test]
    fn save_load_round_trip() {
        let v: Vec<f32> = (0..37)
            .map(|k| (k as f32 * 0.37).sin().abs() * 3.0)
            .collect();
        let c = Calibration::from_samples(&v, 10, "sha256:abc").unwrap();
        let path = temp_path("round_trip.json");
        c.save(&path).unwrap();
        let back = Calibration::load(&path).unwrap();
        assert_eq!(back, c);
        let text = std::fs::read_to_string(&path).unwrap();
        for key in [
            "metric",
            "action_space",
            "steps",
            "num_observations",
            "model",
            "percentiles",
        ] {
            assert!(
                text.contains(&format!("\"{key}\"")),
                "missing {key} in {text}"
            );
        }
        std::fs::remove_file(&path).unwrap();
    }

    fn load_text(name: &str, text: &str) -> CalibrationError {
        let path = temp_path(name);
        std::fs::write(&path, text).unwrap();
        let e = Calibration::load(&path).unwrap_err();
        std::fs::remove_file(&path).unwrap();
        e
    }

    fn json_with(percentiles: &str, metric: &str, steps: u32) -> String {
        format!(
            r#"{{"metric": "{metric}", "action_space": "normalized", "steps": {steps},
                "num_observations": 10, "model": "m", "percentiles": {percentiles}}}"#
        )
    }

    fn list(v: impl Iterator<Item = f32>) -> String {
        serde_json::to_string(&v.collect::<Vec<f32>>()).unwrap()
    }

    #[test]
    fn malformed_files_are_rejected_naming_the_field() {
        // Too few percentiles.
        let e = load_text(
            "short.json",
            &json_with(&list((0..100).map(|k| k as f32)), "dtw", 10),
        );
        assert_eq!(e.field(), Some("percentiles"));
        assert!(
            e.to_string().contains("`percentiles`") && e.to_string().contains("101"),
            "{e}"
        );
        assert!(e.to_string().contains("short.json"), "{e}");
        // Decreasing.
        let e = load_text(
            "decreasing.json",
            &json_with(
                &list((0..=100).map(|k| if k == 50 { 0.0 } else { k as f32 })),
                "dtw",
                10,
            ),
        );
        assert_eq!(e.field(), Some("percentiles"));
        assert!(e.to_string().contains("non-decreasing"), "{e}");
        // Negative.
        let e = load_text(
            "negative.json",
            &json_with(&list((0..=100).map(|k| k as f32 - 1.0)), "dtw", 10),
        );
        assert_eq!(e.field(), Some("percentiles"));
        // Wrong metric, zero steps.
        let good = list((0..=100).map(|k| k as f32));
        let e = load_text("metric.json", &json_with(&good, "mpd", 10));
        assert_eq!(e.field(), Some("metric"));
        assert!(e.to_string().contains("`metric`"), "{e}");
        let e = load_text("steps.json", &json_with(&good, "dtw", 0));
        assert_eq!(e.field(), Some("steps"));
        // Missing field and wrong type: serde names the field.
        let e = load_text(
            "missing.json",
            r#"{"metric": "dtw", "action_space": "normalized", "steps": 10, "num_observations": 1, "model": ""}"#,
        );
        assert!(matches!(e, CalibrationError::Parse { .. }));
        assert!(e.to_string().contains("percentiles"), "{e}");
        let e = load_text("typed.json", &json_with("\"many\"", "dtw", 10));
        assert!(matches!(e, CalibrationError::Parse { .. }), "{e}");
        // Non-numeric entry (JSON has no NaN).
        let e = load_text("nan.json", &json_with("[NaN]", "dtw", 10));
        assert!(matches!(e, CalibrationError::Parse { .. }), "{e}");
        // Not JSON at all; no file.
        assert!(matches!(
            load_text("garbage.json", "not json"),
            CalibrationError::Parse { .. }
        ));
        assert!(matches!(
            Calibration::load(temp_path("does_not_exist.json")),
            Err(CalibrationError::Io { .. })
        ));
    }

    #[test]
    fn validate_rejects_non_finite_in_memory() {
        let mut c = linear_cal();
        c.percentiles[100] = f32::INFINITY;
        let e = c.validate().unwrap_err();
        assert_eq!(e.field(), Some("percentiles"));
        assert!(c.save(temp_path("never_written.json")).is_err());
        assert!(!temp_path("never_written.json").exists());
    }

    #[test]
    fn threshold_at_interpolates() {
        let c = linear_cal();
        assert_eq!(c.threshold_at(0.0), 0.0);
        assert_eq!(c.threshold_at(80.0), 160.0);
        assert_eq!(c.threshold_at(100.0), 200.0);
        assert_eq!(c.threshold_at(37.5), 75.0);
        assert!((c.threshold_at(99.9) - 199.8).abs() < 1e-4);
        assert_eq!(c.threshold_at(-5.0), 0.0);
        assert_eq!(c.threshold_at(150.0), 200.0);
        assert!(c.threshold_at(f32::NAN).is_nan());
        let mut prev = 0.0;
        for i in 0..=1000 {
            let t = c.threshold_at(i as f32 / 10.0);
            assert!(t >= prev);
            prev = t;
        }
    }

    fn defaults(percentile: Option<f32>, threshold: Option<f32>) -> ClutchDefaults {
        ClutchDefaults::new(percentile, threshold).unwrap()
    }

    #[test]
    fn resolve_follows_the_threshold_order() {
        // threshold_at(p) = 2p: each source gives its own value.
        let c = linear_cal();
        let d = defaults(Some(90.0), Some(3.0));
        // 1. The request's threshold wins over everything (zero is a threshold).
        assert_eq!(
            resolve_threshold(Some(0.7), Some(50.0), Some(&c), d),
            Ok(0.7)
        );
        assert_eq!(resolve_threshold(Some(0.0), None, None, d), Ok(0.0));
        // 2. The request's percentile, in the calibration.
        assert_eq!(resolve_threshold(None, Some(50.0), Some(&c), d), Ok(100.0));
        // 3. The server's default percentile (80 unless configured) beats its threshold.
        assert_eq!(resolve_threshold(None, None, Some(&c), d), Ok(180.0));
        let unset = defaults(None, Some(3.0));
        assert_eq!(resolve_threshold(None, None, Some(&c), unset), Ok(160.0));
        // 4. The server's default threshold without a calibration.
        assert_eq!(resolve_threshold(None, None, None, d), Ok(3.0));
    }

    #[test]
    fn resolve_without_a_source_says_what_is_missing() {
        let d = defaults(Some(90.0), Some(3.0));
        assert_eq!(
            resolve_threshold(None, Some(50.0), None, d),
            Err(ThresholdError::PercentileWithoutCalibration { percentile: 50.0 })
        );
        let e = resolve_threshold(None, None, None, defaults(Some(80.0), None)).unwrap_err();
        assert_eq!(e, ThresholdError::NoThreshold);
        let msg = e.to_string();
        assert!(
            msg.contains("serve --calibration FILE") && msg.contains("clutch.threshold"),
            "{msg}"
        );
    }

    #[test]
    fn resolve_rejects_malformed_request_values() {
        let c = linear_cal();
        let d = ClutchDefaults::default();
        for bad in [f32::NAN, f32::INFINITY, -0.1] {
            let e = resolve_threshold(Some(bad), None, Some(&c), d).unwrap_err();
            assert!(matches!(e, ThresholdError::InvalidThreshold { .. }), "{e}");
        }
        for bad in [f32::NAN, -1.0, 100.5] {
            // Checked even when a request threshold would win.
            let e = resolve_threshold(Some(1.0), Some(bad), Some(&c), d).unwrap_err();
            assert!(matches!(e, ThresholdError::InvalidPercentile { .. }), "{e}");
        }
        // Percentile bounds are inclusive.
        assert!(resolve_threshold(None, Some(0.0), Some(&c), d).is_ok());
        assert!(resolve_threshold(None, Some(100.0), Some(&c), d).is_ok());
    }

    #[test]
    fn server_defaults_are_checked_when_made() {
        let e = ClutchDefaults::new(Some(101.0), None).unwrap_err();
        assert_eq!(
            e.to_string(),
            "--default-percentile must be in 0..=100, got 101"
        );
        let e = ClutchDefaults::new(None, Some(-1.0)).unwrap_err();
        assert_eq!(
            e.to_string(),
            "--default-threshold must be finite and >= 0, got -1"
        );
        assert!(ClutchDefaults::new(Some(100.0), Some(0.0)).is_ok());
    }
}
