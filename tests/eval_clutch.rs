//! `eval-clutch` on the tiny fixtures, end to end: the tables and the JSON with every
//! setting's numbers; the chunk of each setting is what the server's Act answers for that
//! setting and seed (checked against `Engine::act`); only the critic's held-out frames are
//! evaluated; progress lines on a non-terminal stderr; Ctrl-C keeps what is done.
//!
//! One evaluation serves every test ([`evaluated`]): it sets the progress environment and
//! the log capture before anything runs, and runs on a current-thread runtime, where the
//! critic tournament used to panic (it blocked on the runtime with `block_in_place`).

use std::path::PathBuf;
use std::sync::{Arc, Mutex, OnceLock};

use vla_attc::dataset::{Dataset, FeatureMap};
use vla_attc::engine::{
    ActRequest, Caller, ClutchMode, ClutchOptions, CriticSource, Engine, EngineConfig, NoiseSpec,
    PlainNames, Selector,
};
use vla_attc::jobs::calibrate::{self, CalibrateOptions};
use vla_attc::jobs::eval_clutch::{
    self, masked_mse, EvalClutchOptions, EvalClutchReport, EvalSelector,
};
use vla_attc::jobs::train::Split;
use vla_attc::jobs::Interrupt;
use vla_attc::method::calibration::Calibration;
use vla_attc::model::critic::Critic;
use vla_attc::model::processor::Normalizers;
use vla_attc::model::{LoadOptions, Policy};

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/lerobot")
        .join(name)
}

/// A tracing subscriber that keeps every line, for the progress lines.
#[derive(Clone, Default)]
struct Captured(Arc<Mutex<Vec<u8>>>);

impl std::io::Write for Captured {
    fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
        self.0.lock().unwrap().extend_from_slice(b);
        Ok(b.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

/// What the tests read: the evaluation's options and report, its calibration and critic,
/// the frames the critic did not train on, and the log lines of the run.
struct Evaluated {
    options: EvalClutchOptions,
    report: EvalClutchReport,
    heldout: Vec<usize>,
    logs: Captured,
}

/// The tiny PI0 calibrated on 20 frames with 3 steps, a random critic whose split holds out
/// frames 10..20, and eval-clutch on 3 of those frames; made once, by the first test that
/// asks, on a current-thread runtime of its own (a thread of its own too).
fn evaluated() -> &'static Evaluated {
    static EVALUATED: OnceLock<Evaluated> = OnceLock::new();
    EVALUATED.get_or_init(|| {
        // Progress as lines, every update (stderr of a test is not a terminal anyway).
        std::env::set_var("VLA_ATTC_PROGRESS", "lines");
        std::env::set_var("VLA_ATTC_PROGRESS_EVERY", "0");
        let logs = Captured::default();
        let writer = logs.clone();
        tracing_subscriber::fmt()
            .with_writer(move || writer.clone())
            .with_ansi(false)
            .init();
        // On a thread of its own: the test asking may be inside a runtime already.
        let (options, report, heldout) = std::thread::spawn(|| {
            let runtime = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .unwrap();
            runtime.block_on(evaluate())
        })
        .join()
        .expect("the evaluation");
        Evaluated {
            options,
            report,
            heldout,
            logs,
        }
    })
}

async fn evaluate() -> (EvalClutchOptions, EvalClutchReport, Vec<usize>) {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("eval_clutch");
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let model = fixture("tiny_pi0");
    let dataset = fixture("tiny_dataset");
    let cal = dir.join("cal.json");
    calibrate::run(
        &CalibrateOptions {
            model: model.clone(),
            tokenizer: None,
            placement: Default::default(),
            dataset: dataset.clone(),
            renames: vec![],
            out: cal.clone(),
            frames: Some(20),
            steps: Some(3),
            seed: 0,
        },
        &Interrupt::default(),
    )
    .await
    .unwrap();
    // A random critic, with a split saying it trained on every frame but 10..20.
    let critic = dir.join("critic");
    let policy = Policy::load(&model, &LoadOptions::default()).unwrap();
    Critic::write_random(&policy, 32, 3, &critic).unwrap();
    let heldout: Vec<usize> = (10..20).collect();
    Split {
        pairs: dir.join("pairs"),
        dataset: dataset.clone(),
        base_model_hash: vla_attc::jobs::model_hash(&model).unwrap(),
        holdout: 0.1,
        seed: 0,
        train_frames: (0..135).filter(|f| !heldout.contains(f)).collect(),
        heldout_frames: heldout.clone(),
    }
    .save(&critic)
    .unwrap();

    let o = EvalClutchOptions {
        frames: Some(3),
        percentiles: vec![0.0, 50.0, 95.0],
        candidates: vec![2, 3, 5],
        at_candidates: Some(5),
        at_percentile: Some(50.0),
        seed: 4,
        ..EvalClutchOptions::new(model, Some(critic), cal, dataset)
    };
    let t = std::time::Instant::now();
    let report = eval_clutch::run(&o, &Interrupt::default()).await.unwrap();
    eprintln!("eval-clutch on 3 frames: {:?}", t.elapsed());
    (o, report, heldout)
}

#[test]
fn only_the_critics_heldout_frames_are_evaluated_with_the_calibrations_steps() {
    let Evaluated {
        report, heldout, ..
    } = evaluated();
    assert_eq!((report.frames, report.frame_pool), (3, "heldout"));
    assert!(!report.interrupted);
    assert_eq!(report.steps, 3, "the calibration's steps");
    for f in &report.per_frame {
        assert!(
            heldout.contains(&f.frame),
            "frame {} was trained on",
            f.frame
        );
    }
}

#[test]
fn the_tables_and_the_json_give_every_settings_numbers() {
    let report = &evaluated().report;
    let tables = report.tables();
    eprintln!("{tables}");
    // 3 selectors x (3 percentiles at N = 5, plus N = 2 and 3 at p50).
    assert_eq!(report.settings.len(), 3 * 5);
    assert!(
        tables.contains("percentile sweep (N = 5)") && tables.contains("candidate sweep (p50)")
    );
    assert!(tables.contains("NEVER") && tables.contains("random"));

    // --json: every setting has its numbers.
    let json = serde_json::to_value(report).unwrap();
    for s in json["settings"].as_array().unwrap() {
        for key in ["mse", "dtw", "deliberation_rate", "ms_per_step", "improved"] {
            assert!(!s[key].is_null(), "{key} missing in {s}");
        }
        assert!(s["mse"]["mean"].as_f64().unwrap() >= 0.0);
        assert!(s["ms_per_step"]["mean"].as_f64().unwrap() > 0.0);
        let rate = s["deliberation_rate"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&rate));
    }
    // p0 deliberates on every frame whose U is above the calibration's minimum; p95
    // less often or as often.
    let rate = |sel: EvalSelector, p: f32, n: usize| {
        report
            .settings
            .iter()
            .find(|r| {
                r.setting.selector == sel && r.setting.percentile == p && r.setting.candidates == n
            })
            .unwrap()
            .deliberation_rate
    };
    assert!(rate(EvalSelector::Critic, 0.0, 5) >= rate(EvalSelector::Critic, 95.0, 5));
}

#[tokio::test]
async fn every_chunk_is_what_act_answers_for_that_setting_and_seed() {
    let Evaluated {
        options: o, report, ..
    } = evaluated();
    assert!(
        report
            .per_frame
            .iter()
            .any(|f| f.settings.iter().any(|s| s.triggered)),
        "nothing deliberated: the equality check below would be vacuous"
    );
    let (model, dataset) = (o.model.clone(), o.dataset.clone());
    let engine = Engine::start(
        EngineConfig {
            calibration: Some(Calibration::load(&o.calibration).unwrap()),
            critic: o.critic.clone().map(CriticSource::Dir),
            ..EngineConfig::default()
        },
        move || Policy::load(&model, &LoadOptions::default()),
    )
    .await
    .unwrap();
    let ds = Dataset::open_with(&dataset, FeatureMap::default()).unwrap();
    let cameras = ds
        .feature_map()
        .resolve_cameras(&engine.info().policy.cameras, &ds.image_features())
        .unwrap();
    let info = engine.info().policy.clone();
    let norms = Normalizers::load(&o.model, info.state_dim, info.action_dim).unwrap();
    let mut checked = 0;
    for f in &report.per_frame {
        let (raw, pad) = ds.action_chunk(f.frame, info.horizon).unwrap();
        let expert = norms.action.normalize(&raw);
        for (k, r) in report.settings.iter().enumerate() {
            let selector = match r.setting.selector {
                EvalSelector::Critic => Selector::Critic,
                EvalSelector::Medoid => Selector::Medoid,
                EvalSelector::Random => continue,
            };
            let clutch = ClutchOptions {
                percentile: Some(r.setting.percentile),
                num_candidates: r.setting.candidates,
                selector,
                num_steps: report.steps,
                ..ClutchOptions::mode(ClutchMode::Auto)
            };
            let req = ActRequest::new(
                ds.observation(f.frame, &cameras).unwrap(),
                clutch,
                NoiseSpec::Seed(f.seed),
                false,
                &engine,
                &PlainNames,
            )
            .unwrap();
            let acted = engine.act(req, &Caller::default()).await.unwrap();
            let mine = &f.settings[k];
            let d = &acted.deliberation;
            assert_eq!(d.uncertainty, f.uncertainty, "frame {}", f.frame);
            assert_eq!(d.threshold, r.setting.threshold);
            assert_eq!(
                d.triggered, mine.triggered,
                "frame {} {:?}",
                f.frame, r.setting
            );
            assert_eq!(d.winner, mine.winner, "frame {} {:?}", f.frame, r.setting);
            let mse = masked_mse(
                &norms.action.normalize(&acted.chunk.values),
                &expert,
                &pad,
                info.action_dim,
            );
            assert!(
                (mse - mine.mse).abs() <= 1e-5 * mine.mse.max(1e-3),
                "frame {} {:?}: Act's chunk has MSE {mse}, eval-clutch says {}",
                f.frame,
                r.setting,
                mine.mse
            );
            checked += mine.triggered as usize;
        }
        // NEVER: Act with mode NEVER and the same seed.
        let clutch = ClutchOptions {
            num_steps: report.steps,
            ..ClutchOptions::mode(ClutchMode::Never)
        };
        let req = ActRequest::new(
            ds.observation(f.frame, &cameras).unwrap(),
            clutch,
            NoiseSpec::Seed(f.seed),
            false,
            &engine,
            &PlainNames,
        )
        .unwrap();
        let never = engine.act(req, &Caller::default()).await.unwrap();
        let mse = masked_mse(
            &norms.action.normalize(&never.chunk.values),
            &expert,
            &pad,
            info.action_dim,
        );
        assert!((mse - f.never_mse).abs() <= 1e-5 * f.never_mse.max(1e-3));
    }
    assert!(checked > 0, "no deliberating setting was compared with Act");
}

#[test]
fn progress_lines_go_to_a_non_terminal_stderr() {
    let text = String::from_utf8(evaluated().logs.0.lock().unwrap().clone()).unwrap();
    for k in 1..=3 {
        assert!(
            text.contains(&format!("eval-clutch: {k}/3 (")),
            "no progress line for frame {k}:\n{text}"
        );
    }
}

#[tokio::test]
async fn an_interrupt_before_the_first_frame_gives_an_empty_report_that_says_so() {
    let stop = Interrupt::default();
    stop.trigger();
    let r = eval_clutch::run(&evaluated().options, &stop).await.unwrap();
    assert!(r.interrupted && r.frames == 0 && r.frames_planned == 3);
}

#[tokio::test]
async fn the_critic_selector_without_a_critic_is_refused_naming_the_flag() {
    let mut no_critic = evaluated().options.clone();
    no_critic.critic = None;
    let e = eval_clutch::run(&no_critic, &Interrupt::default())
        .await
        .unwrap_err();
    assert!(format!("{e:#}").contains("--critic"), "{e:#}");
}
