//! OpenBLAS under the linear layers' f32 CPU matmuls (`--features openblas`, issue 28).
//!
//! Only [`super::layers::Linear`] calls it (the projections and MLPs: most of the FLOPs);
//! attention products, other dtypes and devices stay on candle's matmul. Measured against
//! candle's `gemm` in docs/MODEL.md ("A BLAS under the matmuls").
//!
//! The library is opened at run time (`libloading`), not linked: the feature builds on any
//! machine without OpenBLAS or its headers, and one loader takes both builds users have,
//! a system `libopenblas.so.0` and the self-contained `scipy-openblas32` wheel from PyPI
//! that `scripts/openblas.sh` unpacks without root (its symbols carry a `scipy_` prefix).
//! Which file: `VLA_ATTC_OPENBLAS` if set, else the script's
//! `~/.local/share/vla-attc/openblas/libscipy_openblas.so`, else `libopenblas.so.0` on the
//! loader's path. OpenBLAS picks its kernels for the CPU when it is loaded
//! (`OPENBLAS_CORETYPE` overrides that; `cli::threads` warns when it forces AVX2 kernels
//! on an AVX-512 CPU).

use std::ffi::{c_char, c_float, c_int, CStr};
use std::sync::OnceLock;

use candle_core::{CpuStorage, CustomOp2, Layout, Shape};

use super::kernels::contiguous;

/// Where `scripts/openblas.sh` puts the wheel's library, under `$HOME`.
pub const USER_LIBRARY: &str = ".local/share/vla-attc/openblas/libscipy_openblas.so";

/// The symbol prefixes of the builds the loader takes: OpenBLAS's own, the PyPI wheel's.
const PREFIXES: [&str; 2] = ["", "scipy_"];

const CBLAS_ROW_MAJOR: c_int = 101;
const CBLAS_NO_TRANS: c_int = 111;

type Sgemm = unsafe extern "C" fn(
    c_int,
    c_int,
    c_int,
    c_int,
    c_int,
    c_int,
    c_float,
    *const c_float,
    c_int,
    *const c_float,
    c_int,
    c_float,
    *mut c_float,
    c_int,
);

/// What was loaded, for the start-up log line.
#[derive(Debug)]
pub struct Info {
    /// `openblas_get_config()`: version and build options.
    pub config: String,
    pub path: String,
    /// The kernels it picked for this CPU (`openblas_get_corename()`).
    pub core: String,
    pub threads: usize,
}

struct OpenBlas {
    sgemm: Sgemm,
    info: Info,
    // Keeps the library mapped for as long as `sgemm` may be called (the process).
    _lib: libloading::Library,
}

static LIB: OnceLock<Result<OpenBlas, String>> = OnceLock::new();

/// Opens OpenBLAS (once) and says what was loaded, or why it could not be (no library
/// found, a symbol missing). `cli::threads::open_blas` calls it at start so a missing
/// library fails there; a model used without it (tests, benches) opens it at its first
/// matmul. Its threads: `RAYON_NUM_THREADS`, which `cli::threads::configure` publishes as
/// the model's thread count (else the physical cores).
pub fn init() -> Result<&'static Info, String> {
    get().map(|lib| &lib.info)
}

fn get() -> Result<&'static OpenBlas, String> {
    let lib = LIB.get_or_init(|| {
        let threads = std::env::var("RAYON_NUM_THREADS")
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or_else(num_cpus::get_physical);
        open(threads)
    });
    lib.as_ref().map_err(Clone::clone)
}

fn open(threads: usize) -> Result<OpenBlas, String> {
    if std::env::var_os("OPENBLAS_THREAD_TIMEOUT").is_none() {
        // OpenBLAS's idle workers spin for 2^n cycles before they sleep, n = 28 by default
        // (~0.1 s): between two products they would hold the cores candle's pools need for
        // the norms, softmax and attention. 2^4 cycles, its minimum: they sleep at once
        // (bench preset, 3 interleaved rounds: the NEVER step 1.2-1.6x faster than with
        // the default). Read when the library loads, hence set here, before it is opened
        // (in the subcommands at start, before any other thread exists).
        std::env::set_var("OPENBLAS_THREAD_TIMEOUT", "4");
    }
    let mut tried = Vec::new();
    let candidates: Vec<std::path::PathBuf> = match std::env::var_os("VLA_ATTC_OPENBLAS") {
        Some(p) => vec![p.into()],
        None => {
            let mut c = Vec::new();
            if let Some(home) = std::env::var_os("HOME") {
                c.push(std::path::Path::new(&home).join(USER_LIBRARY));
            }
            c.push("libopenblas.so.0".into());
            c
        }
    };
    for path in candidates {
        // SAFETY: loading OpenBLAS runs its initialisers, which only read the environment
        // and start its thread pool.
        match unsafe { libloading::Library::new(&path) } {
            Ok(lib) => return bind(lib, threads, &path.display().to_string()),
            Err(e) => {
                // libloading's Display is "dlopen failed"; dlerror's text is its source.
                let why = std::error::Error::source(&e).map_or(e.to_string(), |s| s.to_string());
                tried.push(why)
            }
        }
    }
    Err(format!(
        "built with --features openblas but OpenBLAS could not be opened ({}); run \
         scripts/openblas.sh or set VLA_ATTC_OPENBLAS to the library's path",
        tried.join("; ")
    ))
}

fn bind(lib: libloading::Library, threads: usize, path: &str) -> Result<OpenBlas, String> {
    // SAFETY: the signatures are OpenBLAS's (cblas.h, openblas_config.h); the pointers stay
    // valid while `lib` lives, and it lives in the static with them.
    unsafe {
        let prefix = PREFIXES
            .into_iter()
            .find(|p| {
                lib.get::<Sgemm>(format!("{p}cblas_sgemm").as_bytes())
                    .is_ok()
            })
            .ok_or_else(|| format!("{path}: no `cblas_sgemm` (is it OpenBLAS?)"))?;
        fn sym<T: Copy>(lib: &libloading::Library, path: &str, name: String) -> Result<T, String> {
            // SAFETY: as above; T is the symbol's function type.
            unsafe { lib.get::<T>(name.as_bytes()) }
                .map(|s| *s)
                .map_err(|e| format!("{path}: no `{name}` ({e})"))
        }
        type Text = unsafe extern "C" fn() -> *const c_char;
        let sgemm: Sgemm = sym(&lib, path, format!("{prefix}cblas_sgemm"))?;
        let set_threads: unsafe extern "C" fn(c_int) =
            sym(&lib, path, format!("{prefix}openblas_set_num_threads"))?;
        let config: Text = sym(&lib, path, format!("{prefix}openblas_get_config"))?;
        let corename: Text = sym(&lib, path, format!("{prefix}openblas_get_corename"))?;
        set_threads(threads.max(1) as c_int);
        let text = |p: *const c_char| {
            if p.is_null() {
                String::new()
            } else {
                CStr::from_ptr(p).to_string_lossy().trim().to_string()
            }
        };
        let info = Info {
            config: text(config()),
            path: path.to_string(),
            core: text(corename()),
            threads,
        };
        Ok(OpenBlas {
            sgemm,
            info,
            _lib: lib,
        })
    }
}

/// `x [m, k] @ w [k, n]` for contiguous f32 CPU tensors, through `cblas_sgemm`.
pub(super) struct Matmul;

impl CustomOp2 for Matmul {
    fn name(&self) -> &'static str {
        "vla-openblas-sgemm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let bad = |what: &str| candle_core::Error::Msg(format!("openblas matmul: {what}"));
        let (m, k) = l1.shape().dims2()?;
        let (k2, n) = l2.shape().dims2()?;
        if k != k2 {
            return Err(bad(&format!("inner dims {k} and {k2}")));
        }
        let (Some(x), Some(w)) = (contiguous(s1, l1), contiguous(s2, l2)) else {
            return Err(bad("contiguous f32 operands only"));
        };
        if m == 0 || n == 0 || k == 0 {
            // BLAS refuses a zero leading dimension; the product is all zeros (or empty).
            return Ok((CpuStorage::F32(vec![0.0; m * n]), Shape::from((m, n))));
        }
        let lib = get().map_err(candle_core::Error::Msg)?;
        let mut out: Vec<f32> = Vec::with_capacity(m * n);
        let dim = |v: usize| c_int::try_from(v).map_err(|_| bad("a dimension past i32"));
        let (mi, ki, ni) = (dim(m)?, dim(k)?, dim(n)?);
        // SAFETY: x holds m * k, w k * n, out's capacity m * n floats, all row-major with
        // leading dimensions k, n, n; with beta = 0 sgemm writes every element of out and
        // reads none (BLAS: C need not be set when beta is zero), so the length can be set
        // after it.
        unsafe {
            (lib.sgemm)(
                CBLAS_ROW_MAJOR,
                CBLAS_NO_TRANS,
                CBLAS_NO_TRANS,
                mi,
                ni,
                ki,
                1.0,
                x.as_ptr(),
                ki,
                w.as_ptr(),
                ni,
                0.0,
                out.as_mut_ptr(),
                ni,
            );
            out.set_len(m * n);
        }
        Ok((CpuStorage::F32(out), Shape::from((m, n))))
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Tensor};

    use crate::model::layers::Linear;

    /// The linear layer on OpenBLAS against candle's own matmul: odd shapes, a strided
    /// input (made contiguous first) and zero rows, which BLAS itself refuses.
    #[test]
    fn linear_on_openblas_equals_candle() {
        for (m, k, n) in [(3, 5, 7), (50, 64, 33), (0, 4, 3)] {
            let x = Tensor::randn(0f32, 1.0, (k, m), &Device::Cpu)
                .unwrap()
                .t()
                .unwrap();
            let w = Tensor::randn(0f32, 1.0, (n, k), &Device::Cpu).unwrap();
            let ours = Linear::new(&w, None).unwrap().forward(&x).unwrap();
            let want = x.matmul(&w.t().unwrap()).unwrap();
            assert_eq!(ours.dims(), want.dims());
            let d = (ours - want).unwrap().abs().unwrap().flatten_all().unwrap();
            let max = if d.elem_count() == 0 {
                0.0
            } else {
                d.max(0).unwrap().to_scalar::<f32>().unwrap()
            };
            assert!(max < 1e-4, "{m}x{k}x{n}: max |d| {max}");
        }
    }
}
