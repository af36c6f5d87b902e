//! glibc's malloc and the model's activations.
//!
//! glibc serves every block above its mmap threshold (dynamic, at most 32 MiB) with a fresh
//! `mmap` and unmaps it on `free`, and a thread other than the main one allocates from an
//! arena whose heaps are at most 64 MiB, so anything larger is mmapped whatever the
//! threshold. The model thread's activations are exactly such blocks (SmolVLA's vision tower
//! at 512 px: `[3072, 3072]` f32 is 38 MB, its attention scores 151 MB), so every layer
//! page-faults them in again: under perf, a quarter of the full-size SmolVLA prefill was the
//! kernel zeroing pages. The server therefore runs on one arena (the main one, which grows
//! by `brk` without that bound) and, once the model is loaded (so that what loading freed is
//! returned first), keeps freed memory for reuse: no block is mmapped below 1 GiB and the
//! heap is not trimmed. Resident memory then stays at the peak the model reached instead of
//! falling back between requests; the peak itself is what it was.
//!
//! Measured on the full SmolVLA preset, 2-core AMD EPYC, f32: prefill 9.1 / 9.1 s without,
//! 5.1 / 5.4 s with (`benches/checkpoint.rs`, interleaved); `serve` answering one NEVER
//! robot: 12.3 s per step without, 7.4 s with (prefill 10.3 -> 6.1 s), peak RSS 2.13 vs
//! 2.17 GB; `tests/abuse.rs` (5 s per attack) passes with its worst peak at the baseline
//! +89 MB (the last run before, with 10 s per attack, had +193 MB).
//! `serve` and `benches/checkpoint.rs` use it; the jobs and `demo` keep glibc's defaults.

/// At process start, before the runtime's threads: every thread allocates from the main
/// arena.
pub fn one_arena() {
    #[cfg(all(target_os = "linux", target_env = "gnu", not(feature = "mimalloc")))]
    // SAFETY: mallopt only sets glibc's allocator parameters.
    unsafe {
        libc::mallopt(libc::M_ARENA_MAX, 1);
    }
}

/// After the model is loaded: freed blocks are kept for reuse.
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu", not(feature = "mimalloc")))]
    // SAFETY: as above.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 1 << 30);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
    }
}
