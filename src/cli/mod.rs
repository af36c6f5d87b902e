//! The `vla-attc` command line: one binary, one subcommand per job.
//!
//! Invariant: every flag has a `///` doc (its `--help` text) and reads the environment
//! variable `VLA_ATTC_<FLAG>` when not given; parsing here only turns flags into the
//! library's own config types, so `main.rs` stays a one-liner.

use anyhow::Context;
use clap::{Parser, Subcommand};

pub mod alloc;
mod config_file;
mod inspect;
mod jobs;
mod load;
mod logging;
mod memory;
mod placement;
pub mod serve;
mod serve_cmd;
pub mod threads;
mod tools;
pub use load::{DemoArgs, LoadtestArgs, ModeArg, SelectorArg, TrafficArgs};
pub use logging::LogFormat;
pub use placement::{demo_model, PlacementArgs};
pub use serve_cmd::ServeArgs;
pub use tools::{KindArg, MakeTinyArgs, ParityArgs, PresetArg};

/// gRPC inference server for PI0 / PI0.5 robot policies with adaptive test-time compute.
#[derive(Debug, Parser)]
#[command(name = "vla-attc", version, about)]
pub struct Cli {
    /// Log format: human-readable text or one JSON object per line.
    #[arg(long, value_enum, default_value_t = LogFormat::Text, env = "VLA_ATTC_LOG_FORMAT", global = true)]
    pub log_format: LogFormat,
    /// CPU threads of the model's matmuls and kernels (default: RAYON_NUM_THREADS if set,
    /// else the physical cores). Logged at start.
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u16).range(1..), env = "VLA_ATTC_THREADS", global = true)]
    pub threads: Option<u16>,
    #[command(subcommand)]
    pub command: Command,
}

// Parsed once per process: the size of `ServeArgs` does not matter.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Serve a policy over gRPC (with no --model: an embedded demo model with random weights).
    Serve(ServeArgs),
    /// Write a random checkpoint in the LeRobot layout (with --critic: a random critic for
    /// the checkpoint in --model).
    MakeTiny(MakeTinyArgs),
    /// Simulated robots (Control streams) against a server: control frequency, latency
    /// percentiles, deliberation rate, superseded observations, errors and reconnects.
    Loadtest(load::LoadtestArgs),
    /// Measure the clutch's uncertainty (DTW of two samples) on dataset frames and write
    /// the calibration file `serve --calibration` loads (101 percentiles).
    Calibrate(jobs::CalibrateArgs),
    /// Make preference pairs from a dataset: expert vs few-step and many-step vs few-step
    /// chunks (and mirrored), as safetensors shards with a manifest.
    Curate(jobs::CurateArgs),
    /// Train the Relative Action Critic on curated pairs (base model frozen): focal loss,
    /// AdamW, checkpoints, --resume, held-out pairwise accuracy.
    TrainCritic(jobs::TrainCriticArgs),
    /// Score a critic on curated pairs (pairwise accuracy by pair type) and in tournaments.
    EvalCritic(jobs::EvalCriticArgs),
    /// The clutch offline on held-out dataset frames: per percentile, candidate count and
    /// selector, the chosen chunk's error against the expert's, the deliberation rate and
    /// the ms per step (the paper's tables).
    EvalClutch(jobs::EvalClutchArgs),
    /// Run a checkpoint's LeRobot golden cases (golden_io.safetensors beside the weights) on
    /// --device / --dtype and report max and mean |ours - LeRobot|; exits 1 over budget.
    Parity(ParityArgs),
    /// What a checkpoint is, what a robot must send, what comes back, what is missing, and
    /// a ten-line Python client for it.
    Inspect(inspect::InspectArgs),
    /// The embedded demo server and simulated robots in one process, for a fixed time:
    /// prints the live and the final control-frequency / deliberation table.
    Demo(load::DemoArgs),
}

/// Runs a parsed command line.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    // Before any thread: it sets the environment rayon and candle read.
    let threads = threads::configure(cli.threads.map(usize::from));
    logging::init_logging(cli.log_format);
    if !matches!(cli.command, Command::Inspect(_) | Command::MakeTiny(_)) {
        threads.log();
        #[cfg(feature = "openblas")]
        threads::open_blas()?;
    }
    match cli.command {
        Command::Serve(args) => {
            alloc::one_arena();
            runtime()?.block_on(serve_cmd::serve(args))
        }
        Command::Loadtest(args) => runtime()?.block_on(load::loadtest(args)),
        Command::Calibrate(args) => runtime()?.block_on(jobs::calibrate(args)),
        Command::Curate(args) => runtime()?.block_on(jobs::curate(args)),
        Command::TrainCritic(args) => runtime()?.block_on(jobs::train_critic(args)),
        Command::EvalCritic(args) => runtime()?.block_on(jobs::eval_critic(args)),
        Command::EvalClutch(args) => runtime()?.block_on(jobs::eval_clutch(args)),
        Command::Demo(args) => runtime()?.block_on(load::demo(args)),
        Command::Parity(args) => tools::parity(args),
        Command::Inspect(args) => inspect::inspect(args),
        Command::MakeTiny(args) => tools::make_tiny(args),
    }
}

fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name("vla-attc-io")
        .build()
        .context("cannot start the async runtime")
}

#[cfg(test)]
mod tests {
    use std::path::PathBuf;

    use clap::CommandFactory;

    use super::*;
    use crate::model::{PolicyKind, Precision};

    #[test]
    fn the_command_line_is_well_formed() {
        Cli::command().debug_assert();
    }

    /// One name, one meaning: every flag reads `VLA_ATTC_<FLAG>`, and flags of different
    /// subcommands that read the same variable are the same flag (same name, same kind of
    /// value), so a variable set for one job cannot mean something else to another.
    #[test]
    fn no_env_name_means_two_things() {
        use std::collections::HashMap;
        let cli = Cli::command();
        let mut seen: HashMap<String, (String, String, String)> = HashMap::new();
        let mut count = 0;
        for sub in cli.get_subcommands() {
            for arg in sub.get_arguments() {
                let Some(env) = arg.get_env() else { continue };
                let env = env.to_string_lossy().into_owned();
                let long = arg.get_long().unwrap_or_default().to_string();
                assert_eq!(
                    env,
                    format!("VLA_ATTC_{}", long.replace('-', "_").to_uppercase()),
                    "{} --{long}",
                    sub.get_name()
                );
                // A path is a path, whether the flag names a file or a directory; a count
                // is a count, whatever its letter.
                let value = arg
                    .get_value_names()
                    .map(|v| {
                        v.iter()
                            .map(|s| match s.as_str() {
                                "DIR" | "FILE" | "PATH" => "PATH".to_string(),
                                // One-letter placeholders (N, S, K, ...) are all counts.
                                n if n.len() == 1 => "N".to_string(),
                                other => other.to_string(),
                            })
                            .collect::<Vec<_>>()
                            .join(" ")
                    })
                    .unwrap_or_default();
                let kind = format!("{:?}", arg.get_action());
                let here = (format!("{} --{long}", sub.get_name()), value, kind);
                count += 1;
                if let Some(first) = seen.get(&env) {
                    assert_eq!(
                        (&first.1, &first.2),
                        (&here.1, &here.2),
                        "{env} is read by `{}` and by `{}` with different values",
                        first.0,
                        here.0
                    );
                } else {
                    seen.insert(env, here);
                }
            }
        }
        assert!(count > 50, "only {count} flags seen");
        // The two names that once meant two things.
        assert!(!seen.contains_key("VLA_ATTC_CRITIC") || seen["VLA_ATTC_CRITIC"].1 == "PATH");
        assert_eq!(
            seen["VLA_ATTC_RANDOM_CRITIC"].0,
            "make-tiny --random-critic"
        );
    }

    #[test]
    fn serve_defaults() {
        let cli = Cli::try_parse_from(["vla-attc", "serve"]).unwrap();
        let Command::Serve(s) = cli.command else {
            panic!()
        };
        assert_eq!(s.listen, "0.0.0.0:50051");
        assert_eq!(s.metrics_listen, "127.0.0.1:9090");
        assert_eq!(s.openpi_max_connections, 256);
        assert_eq!(s.metrics_max_connections, 16);
        assert_eq!((s.http_header_timeout, s.http_idle_timeout), (10.0, 30.0));
        assert_eq!(s.queue_capacity, 64);
        assert_eq!(s.context_ttl_ms, 30_000);
        assert_eq!(s.max_message_bytes, 16 << 20);
        assert!(s.model.is_none());
        assert!(s.calibration.is_none());
        assert_eq!(s.default_percentile, 80.0);
        assert!(s.default_threshold.is_none());
        assert!(s.critic.is_none());
        assert!(s.openpi_listen.is_none());
        assert_eq!(s.openpi_preset, crate::openpi::Preset::Libero);
        // One observation per prefill on CPU, 4096 tokens on CUDA; a given value on both.
        let budget = |flag, cpu| serve_cmd::prefill_token_budget(flag, cpu);
        assert_eq!(
            (
                budget(s.max_batch_prefill_tokens, true),
                budget(None, false)
            ),
            (1, 4096)
        );
        assert_eq!(budget(Some(512), true), 512);
    }

    #[test]
    fn serve_openpi_flags() {
        let cli = Cli::try_parse_from([
            "vla-attc",
            "serve",
            "--openpi-listen",
            "127.0.0.1:0",
            "--openpi-preset",
            "aloha",
            "--openpi-camera",
            "images/top=base_0_rgb,wrist=left_wrist_0_rgb",
            "--openpi-state",
            "qpos",
        ])
        .unwrap();
        let Command::Serve(s) = cli.command else {
            panic!()
        };
        assert_eq!(s.openpi_listen.as_deref(), Some("127.0.0.1:0"));
        assert_eq!(s.openpi_preset, crate::openpi::Preset::Aloha);
        assert_eq!(s.openpi_camera.len(), 2);
        assert_eq!(s.openpi_state, vec!["qpos".to_string()]);
        assert!(Cli::try_parse_from(["vla-attc", "serve", "--openpi-preset", "x"]).is_err());
    }

    #[test]
    fn a_config_file_fills_what_flags_and_env_leave_unset() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("serve.toml");
        std::fs::write(
            &file,
            "queue-capacity = 8\nlisten = \"127.0.0.1:7000\"\ncontext_ttl_ms = 1234\n\
             default-percentile = 90.5\n",
        )
        .unwrap();
        let args = |extra: &[&str]| {
            let mut v: Vec<std::ffi::OsString> = ["vla-attc", "serve", "--config"]
                .iter()
                .map(Into::into)
                .collect();
            v.push(file.clone().into());
            v.extend(extra.iter().map(Into::into));
            v
        };
        let Command::Serve(s) = Cli::try_parse_with_config(args(&["--listen", "0.0.0.0:1"]))
            .unwrap()
            .command
        else {
            panic!()
        };
        assert_eq!(s.queue_capacity, 8);
        assert_eq!(s.context_ttl_ms, 1234);
        assert_eq!(s.default_percentile, 90.5);
        assert_eq!(s.listen, "0.0.0.0:1", "the command line wins over the file");

        std::fs::write(&file, "queue-capacity = 8\nno-such-flag = 1\n").unwrap();
        let e = Cli::try_parse_with_config(args(&[])).unwrap_err();
        assert!(
            format!("{e:#}").contains("unknown key `no-such-flag`"),
            "{e:#}"
        );
        std::fs::write(&file, "queue-capacity = 0\n").unwrap();
        let e = Cli::try_parse_with_config(args(&[])).unwrap_err();
        assert!(format!("{e:#}").contains("queue-capacity"), "{e:#}");
        std::fs::write(&file, "queue-capacity = [1]\n").unwrap();
        let e = Cli::try_parse_with_config(args(&[])).unwrap_err();
        assert!(
            format!("{e:#}").contains("`queue-capacity` must be"),
            "{e:#}"
        );
    }

    #[test]
    fn critic_flags() {
        let cli = Cli::try_parse_from(["vla-attc", "serve", "--critic", "/tmp/c"]).unwrap();
        let Command::Serve(s) = cli.command else {
            panic!()
        };
        assert_eq!(s.critic, Some(PathBuf::from("/tmp/c")));
        let cli = Cli::try_parse_from([
            "vla-attc",
            "make-tiny",
            "--critic",
            "--model",
            "/tmp/m",
            "--out",
            "/tmp/c",
            "--d-model",
            "32",
        ])
        .unwrap();
        let Command::MakeTiny(m) = cli.command else {
            panic!()
        };
        assert!(m.critic);
        assert_eq!(m.model, Some(PathBuf::from("/tmp/m")));
        assert_eq!(m.d_model, 32);
    }

    #[test]
    fn device_and_dtype_resolve_once_with_errors_naming_the_flag() {
        let placement = |extra: &[&str]| {
            let mut argv = vec!["vla-attc", "serve"];
            argv.extend_from_slice(extra);
            let Command::Serve(s) = Cli::try_parse_from(argv).unwrap().command else {
                panic!()
            };
            s.placement.resolve()
        };
        let p = placement(&[]).unwrap();
        assert!(p.device.is_cpu());
        assert_eq!(p.precision, Precision::F32);
        let e = placement(&["--dtype", "bf16"]).unwrap_err().to_string();
        assert!(e.contains("--dtype bf16") && e.contains("f32"), "{e}");
        let e = placement(&["--dtype", "f16"]).unwrap_err().to_string();
        assert!(e.contains("--dtype") && e.contains("f32, bf16"), "{e}");
        let e = placement(&["--device", "tpu"]).unwrap_err().to_string();
        assert!(e.contains("--device") && e.contains("cuda:N"), "{e}");
        if !candle_core::utils::cuda_is_available() {
            let e = placement(&["--device", "cuda:0"]).unwrap_err().to_string();
            assert!(e.contains("--features cuda"), "{e}");
        }
        // The jobs take the same flags.
        let cli = Cli::try_parse_from([
            "vla-attc",
            "calibrate",
            "--model",
            "/m",
            "--dataset",
            "/d",
            "--out",
            "/o",
            "--device",
            "cuda:1",
            "--dtype",
            "bf16",
        ])
        .unwrap();
        let Command::Calibrate(c) = cli.command else {
            panic!()
        };
        assert_eq!(c.input.placement.device, "cuda:1");
        assert_eq!(c.input.placement.dtype, "bf16");
    }

    #[test]
    fn serve_clutch_flags() {
        let cli = Cli::try_parse_from([
            "vla-attc",
            "serve",
            "--calibration",
            "/tmp/cal.json",
            "--default-percentile",
            "90",
            "--default-threshold",
            "0.5",
        ])
        .unwrap();
        let Command::Serve(s) = cli.command else {
            panic!()
        };
        assert_eq!(s.calibration, Some(PathBuf::from("/tmp/cal.json")));
        assert_eq!(s.default_percentile, 90.0);
        assert_eq!(s.default_threshold, Some(0.5));
    }

    #[test]
    fn serve_security_flags() {
        let cli = Cli::try_parse_from([
            "vla-attc",
            "serve",
            "--tls-cert",
            "/tmp/c.pem",
            "--tls-key",
            "/tmp/k.pem",
            "--tls-client-ca",
            "/tmp/ca.pem",
            "--auth-token-file",
            "/tmp/tokens",
        ])
        .unwrap();
        let Command::Serve(s) = cli.command else {
            panic!()
        };
        assert_eq!(s.tls_cert, Some(PathBuf::from("/tmp/c.pem")));
        assert_eq!(s.tls_key, Some(PathBuf::from("/tmp/k.pem")));
        assert_eq!(s.tls_client_ca, Some(PathBuf::from("/tmp/ca.pem")));
        assert_eq!(s.auth_token_file, Some(PathBuf::from("/tmp/tokens")));
        for args in [
            &["--tls-cert", "/tmp/c.pem"][..],
            &["--tls-key", "/tmp/k.pem"],
            &["--tls-client-ca", "/tmp/ca.pem"],
            &["--tls-client-ca", "/tmp/ca.pem", "--tls-key", "/tmp/k.pem"],
        ] {
            let argv = ["vla-attc", "serve"].iter().chain(args);
            assert!(Cli::try_parse_from(argv).is_err(), "{args:?} was accepted");
        }
    }

    #[test]
    fn make_tiny_flags() {
        let cli = Cli::try_parse_from([
            "vla-attc",
            "make-tiny",
            "--kind",
            "pi05",
            "--preset",
            "bench",
            "--seed",
            "3",
            "--out",
            "/tmp/x",
        ])
        .unwrap();
        let Command::MakeTiny(m) = cli.command else {
            panic!()
        };
        assert_eq!(m.kind, KindArg::Pi05);
        assert_eq!(m.preset, PresetArg::Bench);
        assert_eq!(m.seed, 3);
        assert_eq!(m.out, PathBuf::from("/tmp/x"));
    }

    #[test]
    fn smolvla_is_a_kind_of_make_tiny_and_demo() {
        let cli = Cli::try_parse_from(["vla-attc", "make-tiny", "--kind", "smolvla", "--out", "x"])
            .unwrap();
        let Command::MakeTiny(m) = cli.command else {
            panic!()
        };
        assert_eq!(PolicyKind::from(m.kind), PolicyKind::SmolVla);
        let Command::Demo(d) = Cli::try_parse_from(["vla-attc", "demo"]).unwrap().command else {
            panic!()
        };
        assert_eq!(d.kind, KindArg::Pi0);
        let cli = Cli::try_parse_from(["vla-attc", "demo", "--kind", "smolvla"]).unwrap();
        let Command::Demo(d) = cli.command else {
            panic!()
        };
        assert_eq!(d.kind, KindArg::SmolVla);
    }
}
