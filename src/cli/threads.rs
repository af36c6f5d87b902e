//! How many CPU threads the model computes on (`--threads`), set once at process start.
//!
//! candle and our kernels run on rayon; candle sizes its matmuls by `RAYON_NUM_THREADS`
//! and, when that is unset, counts the physical cores by reading `/proc/cpuinfo` on every
//! matmul (candle-core 0.11 `utils::get_num_threads`: a few percent of the tiny model's
//! step under perf). So the count is decided here, before any other thread exists, and
//! written to `RAYON_NUM_THREADS` / `CANDLE_NUM_THREADS`, which rayon's global pool and
//! candle then read.
//!
//! The default is like candle's (the physical cores, at most the CPUs this process may run
//! on): the matmuls of one iteration use every core, which is what a CPU prefill needs.
//! tokio's workers (one per CPU) mostly wait on sockets; the large-image decodes run at the
//! lowest priority (`engine::service`), so neither takes the model's cores while it works.
//! Threads are not pinned: on shared machines the kernel's placement does better than a
//! fixed mask (candle's `CANDLE_CPU_AFFINITY=1` pins them for a dedicated box).
//!
//! candle's own pool (its element-wise and copy ops) spins after each op before parking;
//! `CANDLE_BARRIER_POOL_SPIN_LIMIT` is left to the operator: less spinning made the bench
//! preset's prefill faster and the tiny model's latency under a flood slower (measured in
//! docs/MODEL.md, the threads paragraph of "Performance arithmetic").

/// What was decided, for the start-up log line.
#[derive(Debug, Clone, Copy)]
pub struct Threads {
    /// Threads of the model's matmuls and kernels.
    pub model: usize,
    /// CPUs this process may run on.
    pub cpus: usize,
    /// Where `model` came from.
    pub source: &'static str,
}

/// Decides and publishes the model's thread count: `--threads` if given, else
/// `RAYON_NUM_THREADS` if set, else the physical cores (at most the usable CPUs). Call
/// before any thread is started (it sets environment variables): `cli::run` does, and so
/// do the benches, which measure what the subcommands run.
pub fn configure(requested: Option<usize>) -> Threads {
    let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
    let from_env = std::env::var("RAYON_NUM_THREADS").ok();
    let t = decide(
        requested,
        from_env.as_deref(),
        num_cpus::get_physical(),
        cpus,
    );
    let value = t.model.to_string();
    std::env::set_var("RAYON_NUM_THREADS", &value);
    std::env::set_var("CANDLE_NUM_THREADS", &value);
    t
}

fn decide(requested: Option<usize>, env: Option<&str>, physical: usize, cpus: usize) -> Threads {
    let from_env = env
        .and_then(|s| s.trim().parse::<usize>().ok())
        .filter(|&n| n > 0);
    let (model, source) = match (requested, from_env) {
        (Some(n), _) => (n, "--threads"),
        (None, Some(n)) => (n, "RAYON_NUM_THREADS"),
        (None, None) => (physical.clamp(1, cpus.max(1)), "physical cores"),
    };
    Threads {
        model,
        cpus,
        source,
    }
}

/// Opens OpenBLAS for the linear layers (`--features openblas`, `model::blas`) on the
/// thread count [`configure`] published and logs what it loaded; a build with the feature
/// but no library fails here, at start. Warns when `OPENBLAS_CORETYPE` keeps an AVX-512 CPU on AVX2
/// kernels (some images set it for numpy; measured 1.8x slower, docs/MODEL.md).
#[cfg(feature = "openblas")]
pub fn open_blas() -> anyhow::Result<()> {
    let info = crate::model::blas::init().map_err(anyhow::Error::msg)?;
    tracing::info!(
        library = %info.path,
        config = %info.config,
        kernels = %info.core,
        threads = info.threads,
        "matmuls: the linear layers on OpenBLAS ({} kernels, {} threads)",
        info.core,
        info.threads
    );
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f")
        && !["SkylakeX", "Cooperlake", "SapphireRapids"].contains(&info.core.as_str())
    {
        tracing::warn!(
            kernels = %info.core,
            coretype = ?std::env::var("OPENBLAS_CORETYPE").ok(),
            "OpenBLAS runs {} kernels on a CPU with AVX-512; unset OPENBLAS_CORETYPE (or set \
             it to SkylakeX) for its AVX-512 kernels",
            info.core
        );
    }
    Ok(())
}

impl Threads {
    pub fn log(&self) {
        tracing::info!(
            model_threads = self.model,
            cpus = self.cpus,
            from = self.source,
            "CPU threads: the model's matmuls and kernels use {} of {} CPUs",
            self.model,
            self.cpus
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_flag_then_the_environment_then_the_physical_cores() {
        let t = decide(Some(3), Some("5"), 8, 16);
        assert_eq!((t.model, t.source), (3, "--threads"));
        let t = decide(None, Some("5"), 8, 16);
        assert_eq!((t.model, t.source), (5, "RAYON_NUM_THREADS"));
        // An unusable variable is ignored, as rayon ignores it.
        let t = decide(None, Some("0"), 8, 16);
        assert_eq!((t.model, t.source), (8, "physical cores"));
        // A process allowed fewer CPUs than the machine's cores uses what it may.
        assert_eq!(decide(None, None, 8, 2).model, 2);
    }
}
