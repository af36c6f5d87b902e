//! Before `serve` loads a checkpoint on CPU: how much memory its weights will take, said in
//! the log, and a clear refusal when the machine does not have it (instead of the kernel's
//! OOM killer partway through loading).
//!
//! The count is the weights as the CPU holds them, f32 whatever the file stores
//! (`model::Weights::stored`, read from the safetensors header without loading a tensor);
//! serving adds the activations of the iterations (docs/MODEL.md, "Performance
//! arithmetic"), so the refusal is for a model that cannot even be loaded. What the
//! machine has is `MemAvailable` of `/proc/meminfo` (Linux; elsewhere nothing is checked).

use std::path::Path;

use crate::model::weights::Weights;

/// Checks the f32 weights of `dir/model.safetensors` against the memory available; logs
/// both. Errors name the file, the sizes and what to do.
pub fn preflight(dir: &Path) -> anyhow::Result<()> {
    let path = dir.join("model.safetensors");
    // A file that cannot be read is the loader's to report, with its own message.
    let Some(values) = stored_values(&path) else {
        return Ok(());
    };
    let need = cpu_bytes(values);
    let available = std::fs::read_to_string("/proc/meminfo")
        .ok()
        .and_then(|s| mem_available(&s));
    tracing::info!(
        weights_bytes = need,
        available_bytes = available,
        "the model's weights will take {} in memory (f32 on CPU, {:.1} M values){}",
        size(need),
        values as f64 / 1e6,
        available.map_or(String::new(), |a| format!("; {} available", size(a)))
    );
    check(need, available, &path)
}

/// Values stored in a safetensors file, from its header.
fn stored_values(path: &Path) -> Option<usize> {
    Some(Weights::load(path).ok()?.value_count())
}

/// Bytes `values` weights take on CPU: f32 each, whatever the file stores.
pub(super) fn cpu_bytes(values: usize) -> u64 {
    values as u64 * 4
}

fn check(need: u64, available: Option<u64>, path: &Path) -> anyhow::Result<()> {
    match available {
        Some(a) if need > a => anyhow::bail!(
            "--model: the weights of {} take {} in memory as f32 on CPU, and this \
             machine has {} available (MemAvailable in /proc/meminfo); free memory, \
             use a smaller checkpoint, or serve it on a GPU (--device cuda --dtype bf16)",
            path.display(),
            size(need),
            size(a)
        ),
        _ => Ok(()),
    }
}

/// `MemAvailable` in bytes.
fn mem_available(meminfo: &str) -> Option<u64> {
    let kb: u64 = meminfo
        .lines()
        .find_map(|l| l.strip_prefix("MemAvailable:"))?
        .trim()
        .strip_suffix("kB")?
        .trim()
        .parse()
        .ok()?;
    Some(kb * 1024)
}

fn size(bytes: u64) -> String {
    if bytes >= 1_000_000_000 {
        format!("{:.2} GB", bytes as f64 / 1e9)
    } else {
        format!("{:.0} MB", bytes as f64 / 1e6)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_model_larger_than_the_memory_available_is_refused_with_both_sizes() {
        let meminfo =
            "MemTotal:       24683716 kB\nMemFree:        1000 kB\nMemAvailable:    6000000 kB\n";
        let available = mem_available(meminfo);
        assert_eq!(available, Some(6_144_000_000));
        let path = Path::new("full/model.safetensors");
        let err = check(8_000_000_000, available, path)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("8.00 GB") && err.contains("6.14 GB") && err.contains("full/model"),
            "{err}"
        );
        assert!(check(1_000_000_000, available, path).is_ok());
        // Where the machine does not say, nothing is refused.
        assert!(check(u64::MAX, mem_available("MemTotal: 1 kB\n"), path).is_ok());
    }

    #[test]
    fn the_count_is_every_value_in_the_files_header() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/lerobot");
        // tiny_pi0 stores 475,776 f32 values (`vla-attc inspect`).
        assert_eq!(
            stored_values(&dir.join("tiny_pi0/model.safetensors")),
            Some(475_776)
        );
        assert_eq!(stored_values(&dir.join("no_such/model.safetensors")), None);
    }
}
